"""Synthetic ears in the head frame.

A parametric pinna, its population, the thesis' ear collection (20 meshes of 10 subjects and 600 2D
landmark sets under scaled orthographic cameras, ch. 6) with the true 3D ear and camera behind every
set.

The pinna is a height field over a fixed triangulated ellipse in normalised ear coordinates,
built in :mod:`torchcranio.synthetic.pinna` (its names are importable from here too). Every ear
uses the same normalised grid, so vertices (and the 55 landmarks) correspond exactly across ears.

Frames. The height field is built in a local ear frame (x backwards, y up, z out of the head)
and placed on the head (``docs/CONVENTIONS.md``: x to the subject's left, y up, z forward,
millimetres) by :data:`EAR_TO_HEAD`, which puts a left ear on the left side of the synthetic
head. A right ear is the mirror image of a left one under the head's reflection x → −x (with the
triangle winding reversed). As in the thesis (§6, left ears reflected to match right ones), the
*canonical* ear is the right one: :func:`to_canonical_right` maps either side to it and
:func:`from_canonical_right` back.

The 55 landmarks follow the order of the ibug in-the-wild ear annotation (Zhou & Zafeiriou
2017; thesis §2.3, Fig. 2.2): helix, lobule, antitragus, tragus, crus helicis, antihelix,
concha; the names are this library's own (:data:`EAR_LANDMARK_NAMES`).

2D sets use :func:`torchcranio.camera.scaled_orthographic_projection` (thesis eq. 6.3):
``x = s · (X @ R.T)[..., :2] + t``, pixels with y up.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from torchcranio.camera.estimation import ScaledOrthographic
from torchcranio.camera.projection import scaled_orthographic_projection
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.structures import Mesh
from torchcranio.synthetic.pinna import (
    _ABSOLUTE_SD,
    EAR_LANDMARK_NAMES,
    EAR_PARAMETERS,
    N_DETAIL,
    _detail,
    _ear_vertices,
    _grid,
    _landmark_ab,
    _params,
)

__all__ = [
    "EAR_LANDMARK_NAMES",
    "EAR_PARAMETERS",
    "EAR_TO_HEAD",
    "EarTemplate",
    "ear_template",
    "EarPopulation",
    "ear_population",
    "EarLandmarks2D",
    "ear_landmarks_2d",
    "EarCollection",
    "ear_collection",
    "mirror_ear",
    "to_canonical_right",
    "from_canonical_right",
]


def _ear_to_head() -> tuple[np.ndarray, np.ndarray]:
    # The head's ear plane leans back by 15° (synthetic/_field.py); out of the head is +x.
    tilt = np.deg2rad(15.0)
    back = np.array([0.0, -math.sin(tilt), -math.cos(tilt)])
    up = np.array([0.0, math.cos(tilt), -math.sin(tilt)])
    out = np.cross(back, up)
    return np.stack([back, up, out], axis=1), np.array([64.0, 4.0, -16.0])


EAR_TO_HEAD: tuple[np.ndarray, np.ndarray] = _ear_to_head()
"""``(R, o)``: a left ear's local-frame point ``e`` lies at ``R @ e + o`` in the head frame
(``R`` a rotation: backwards, up, out of the head as columns; ``o`` on the scalp at the left
ear, millimetres)."""

_SIDES = ("left", "right")


def _side(side: str) -> str:
    if side not in _SIDES:
        raise ParameterError(f"side: expected 'left' or 'right', got {side!r}")
    return side


def mirror_ear(points: torch.Tensor) -> torch.Tensor:
    """The head's reflection x → −x of (..., N, 3) points: a left ear becomes a right ear and back.

    Triangles of a mirrored mesh need their winding reversed (``triangles[:, [0, 2, 1]]``) to keep
    their normals outwards.
    """
    if points.shape[-1] != 3:
        raise ShapeError(f"points: expected (..., N, 3), got {tuple(points.shape)}")
    return points * points.new_tensor([-1.0, 1.0, 1.0])


def to_canonical_right(points: torch.Tensor, side: str) -> torch.Tensor:
    """(..., N, 3) ear vertices of ``side`` ("left" / "right") as a canonical right ear."""
    return mirror_ear(points) if _side(side) == "left" else points


def from_canonical_right(points: torch.Tensor, side: str) -> torch.Tensor:
    """Inverse of :func:`to_canonical_right`: (..., N, 3) canonical right ears put on ``side``."""
    return mirror_ear(points) if _side(side) == "left" else points


def _place(local: np.ndarray, side: str) -> np.ndarray:
    R, o = EAR_TO_HEAD
    left = local @ R.T + o
    return left if side == "left" else left * [-1.0, 1.0, 1.0]


@dataclass
class EarTemplate(Mesh):
    """The synthetic ear template (a :class:`torchcranio.Mesh` in the head frame).

    Open: its boundary is the scalp skirt. ``landmarks`` maps the 55 :data:`EAR_LANDMARK_NAMES` to
    vertex indices; ``coordinates`` (V, 2) holds each vertex's normalised (a, b) ear coordinates;
    ``side`` is "right" (canonical) or "left".
    """

    coordinates: torch.Tensor | None = None
    side: str = "right"

    def landmark_indices(self) -> torch.Tensor:
        """(55,) vertex indices in :data:`EAR_LANDMARK_NAMES` order."""
        return torch.tensor([self.landmarks[n] for n in EAR_LANDMARK_NAMES], dtype=torch.long)


def _triangles_for(tri: np.ndarray, side: str) -> np.ndarray:
    # The grid's winding faces +z of the local frame, i.e. out of the head for a left ear.
    return tri if side == "left" else tri[:, [0, 2, 1]]


@functools.lru_cache(maxsize=4)
def _ear_template(spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    ab, tri = _grid(spacing)
    local = _ear_vertices(ab, _params())
    targets = _landmark_ab()
    d = ((ab[None, :, :] - targets[:, None, :]) * [31.0, 17.0]) ** 2
    idx = d.sum(-1).argmin(1)
    if len(set(idx.tolist())) != len(idx):
        raise ParameterError(f"spacing: {spacing} mm is too coarse, two ear landmarks collide")
    return ab, tri, local, idx


def _check_spacing(spacing: float) -> float:
    if not 0.4 <= float(spacing) <= 2.0:
        raise ParameterError(f"spacing: expected a value in [0.4, 2] mm, got {spacing!r}")
    return float(spacing)


def ear_template(spacing: float = 0.55, side: str = "right") -> EarTemplate:
    """The synthetic ear template in the head frame.

    Args:
        spacing: grid spacing in millimetres, in [0.4, 2]; the default 0.55 gives 7 055
            vertices, near the thesis' 7 111 (§6); 1.2 gives 1 531 for quick tests (a
            grid coarser than about 1.4 mm makes two landmarks collide: ParameterError).
        side: "right" (the canonical ear) or "left" (its mirror image).

    Returns:
        :class:`EarTemplate` (a fresh copy), millimetres, triangles counter-clockwise seen
        from outside the head.
    """
    ab, tri, local, idx = _ear_template(_check_spacing(spacing))
    side = _side(side)
    return EarTemplate(
        vertices=torch.from_numpy(_place(local, side)),
        triangles=torch.from_numpy(_triangles_for(tri, side).copy()),
        landmarks={n: int(i) for n, i in zip(EAR_LANDMARK_NAMES, idx)},
        regions={},
        sym=None,
        coordinates=torch.from_numpy(ab.copy()),
        side=side,
    )


@dataclass
class EarPopulation:
    """Synthetic ears in correspondence with :func:`ear_template` (head frame).

    Attributes:
        vertices: (n, V, 3) float tensor, millimetres.
        triangles: (F, 3) int64.
        coeffs: (n, P + 27) generating coefficients in SD units: the P named ones, in the
            order of :data:`EAR_PARAMETERS`, then 27 smooth detail modes.
        parameters: (n, P) the resulting parameter values (millimetres, degrees).
        landmarks: (n, 55, 3) landmark positions.
        template: the :class:`EarTemplate`.
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    coeffs: torch.Tensor
    parameters: torch.Tensor
    landmarks: torch.Tensor
    template: EarTemplate


def _values(coeffs: np.ndarray) -> np.ndarray:
    out = np.empty_like(coeffs)
    for j, (name, mean, sd) in enumerate(EAR_PARAMETERS):
        step = sd if name in _ABSOLUTE_SD else sd * mean
        # Sizes stay positive: clip the draw at 3.5 SD.
        out[:, j] = mean + step * np.clip(coeffs[:, j], -3.5, 3.5)
    return out


def _ears(coeffs: np.ndarray, spacing: float, side: str, dtype: torch.dtype) -> EarPopulation:
    t = ear_template(spacing, side)
    ab = t.coordinates.numpy()
    p = len(EAR_PARAMETERS)
    values = _values(coeffs[:, :p])
    names = [q[0] for q in EAR_PARAMETERS]
    verts = [
        _place(_ear_vertices(ab, dict(zip(names, row))) + _detail(ab, c[p:]), side)
        for row, c in zip(values, coeffs)
    ]
    v = torch.from_numpy(np.stack(verts)).to(dtype)
    return EarPopulation(
        vertices=v,
        triangles=t.triangles.clone(),
        coeffs=torch.from_numpy(coeffs).to(dtype),
        parameters=torch.from_numpy(values).to(dtype),
        landmarks=v[:, t.landmark_indices()],
        template=t,
    )


def _count(n: object, name: str, low: int = 1) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < low:
        raise ParameterError(f"{name}: expected an integer >= {low}, got {n!r}")
    return int(n)


def ear_population(
    n: int,
    seed: int = 0,
    spacing: float = 0.55,
    side: str = "right",
    dtype: torch.dtype = torch.float64,
) -> EarPopulation:
    """``n`` random ears on ``side``.

    Size, aspect, helix, antihelix, concha depth, lobe, tragus, tilt and protrusion drawn
    independently (Gaussian, SDs in :data:`EAR_PARAMETERS`).
    """
    n = _count(n, "n")
    rng = np.random.default_rng(seed)
    coeffs = rng.standard_normal((n, len(EAR_PARAMETERS) + N_DETAIL))
    return _ears(coeffs, _check_spacing(spacing), _side(side), dtype)


def _cameras(
    rng: np.random.Generator,
    n: int,
    angles_deg: tuple[float, float, float],
    dtype: torch.dtype,
) -> torch.Tensor:
    """(n, 3, 3) rotations of cameras looking at a right ear from outside the head.

    The base camera has image x along the face's forward direction (+z), image y up and looks
    along +x (its z axis, towards the viewer, is −x); yaw (about the image y axis), pitch
    (image x) and roll (viewing axis) are uniform in ±``angles_deg``.
    """
    base = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    yaw, pitch, roll = (np.deg2rad(a) * rng.uniform(-1.0, 1.0, n) for a in angles_deg)
    turn = Rotation.from_euler("ZXY", np.c_[roll, pitch, yaw]).as_matrix()  # roll·pitch·yaw
    return torch.from_numpy(turn @ base).to(dtype)


def _view(
    points: torch.Tensor,
    rng: np.random.Generator,
    angles_deg: tuple[float, float, float],
    scale_range: tuple[float, float],
    image_size: int,
) -> tuple[torch.Tensor, ScaledOrthographic]:
    """Clean (n, L, 2) projections of (n, L, 3) points by random cameras inside the image."""
    n, dtype = points.shape[0], points.dtype
    rot = _cameras(rng, n, angles_deg, dtype)
    scale = torch.from_numpy(rng.uniform(scale_range[0], scale_range[1], n)).to(dtype)
    at_origin = scaled_orthographic_projection(points, rot, scale, torch.zeros(n, 2, dtype=dtype))
    # Place each ear uniformly where its landmarks fit in the image (centred if they cannot).
    low, high = at_origin.min(1).values.numpy(), at_origin.max(1).values.numpy()
    t_lo, t_hi = -low, image_size - high
    u = rng.random((n, 2))
    shift = np.where(t_hi >= t_lo, t_lo + u * (t_hi - t_lo), 0.5 * (t_lo + t_hi))
    t = torch.from_numpy(shift).to(dtype)
    return at_origin + t[:, None, :], ScaledOrthographic(rot, scale, t)


def _check_views(
    angles_deg: tuple[float, float, float], scale_range: tuple[float, float]
) -> tuple[tuple[float, float, float], tuple[float, float]]:
    a = tuple(float(x) for x in angles_deg)
    if len(a) != 3 or not all(math.isfinite(x) and 0 <= x <= 90 for x in a):
        raise ParameterError(
            f"angles_deg: expected (yaw, pitch, roll) in [0, 90], got {angles_deg!r}"
        )
    lo, hi = (float(x) for x in scale_range)
    if not 0 < lo <= hi:
        raise ParameterError(f"scale_range: expected 0 < low <= high, got {scale_range!r}")
    return a, (lo, hi)  # type: ignore[return-value]


@dataclass
class EarLandmarks2D:
    """2D ear landmark sets with their generating ears and cameras.

    Attributes:
        points: (n, 55, 2) noisy image landmarks (pixels, y up).
        clean: (n, 55, 2) noise-free projections.
        ears: :class:`EarPopulation` (the 3D ears projected, canonical right ears).
        rotation: (n, 3, 3), scale: (n,), translation: (n, 2): the cameras (eq. 6.3).
        noise: the noise SD in pixels.
    """

    points: torch.Tensor
    clean: torch.Tensor
    ears: EarPopulation
    rotation: torch.Tensor
    scale: torch.Tensor
    translation: torch.Tensor
    noise: float


def ear_landmarks_2d(
    n: int,
    seed: int = 0,
    noise: float = 1.0,
    angles_deg: tuple[float, float, float] = (30.0, 20.0, 15.0),
    scale_range: tuple[float, float] = (1.5, 3.5),
    image_size: int = 256,
    spacing: float = 0.55,
    dtype: torch.dtype = torch.float64,
) -> EarLandmarks2D:
    """Random right ears seen by random scaled orthographic cameras, with Gaussian noise.

    Each camera looks at the ear from outside the head, turned by yaw, pitch and roll uniform
    in ± ``angles_deg``; the scale (pixels per millimetre) is uniform in ``scale_range``; the
    ear lands uniformly where all its landmarks fit in an image of ``image_size`` pixels.
    """
    if not (math.isfinite(float(noise)) and float(noise) >= 0):
        raise ParameterError(f"noise: expected a finite value >= 0, got {noise!r}")
    angles, scales = _check_views(angles_deg, scale_range)
    ears = ear_population(n, seed=seed, spacing=spacing, dtype=dtype)
    rng = np.random.default_rng([seed, 3])
    clean, cam = _view(ears.landmarks, rng, angles, scales, image_size)
    noisy = clean + torch.from_numpy(rng.normal(0.0, float(noise), clean.shape)).to(dtype)
    return EarLandmarks2D(noisy, clean, ears, cam.R, cam.s, cam.t, float(noise))


@dataclass
class EarCollection:
    """The synthetic counterpart of the thesis' ear data (§6, §6.3), with ground truth.

    Attributes:
        meshes: (2·n_subjects, V, 3) high-quality ears of ``n_subjects`` subjects, both sides,
            as canonical right ears (left ones mirrored), head frame, millimetres.
        subjects: (2·n_subjects,) int64 subject of each mesh. sides: the side each mesh was
            captured on ("left" / "right").
        triangles: (F, 3) triangles of the canonical (right) ear. landmark_ids: (55,) vertex of
            each landmark, :data:`EAR_LANDMARK_NAMES` order. template: the :class:`EarTemplate`.
        train_landmarks_2d: (n_train, 55, 2), test_landmarks_2d: (n_test, 55, 2) noisy image
            landmarks (pixels, y up) of other people's ears.
        test_pairs: (n_pairs, 2) int64 indices of test sets that show the same ear.
        train_ears, test_ears: (n, V, 3) the true 3D ear (canonical right) behind every set.
        train_cameras, test_cameras: :class:`~torchcranio.camera.ScaledOrthographic` behind
            every set. train_noise, test_noise: (n,) landmark noise SD of each set (pixels).
    """

    meshes: torch.Tensor
    subjects: torch.Tensor
    sides: tuple[str, ...]
    triangles: torch.Tensor
    landmark_ids: torch.Tensor
    template: EarTemplate
    train_landmarks_2d: torch.Tensor
    test_landmarks_2d: torch.Tensor
    test_pairs: torch.Tensor
    train_ears: torch.Tensor
    test_ears: torch.Tensor
    train_cameras: ScaledOrthographic
    test_cameras: ScaledOrthographic
    train_noise: torch.Tensor
    test_noise: torch.Tensor


def ear_collection(
    seed: int = 0,
    n_subjects: int = 10,
    n_train: int = 500,
    n_test: int = 100,
    n_pairs: int = 20,
    spacing: float = 0.55,
    noise: tuple[float, float] = (1.0, 2.0),
    angles_deg: tuple[float, float, float] = (30.0, 20.0, 15.0),
    scale_range: tuple[float, float] = (1.5, 3.5),
    image_size: int = 256,
    asymmetry: float = 0.15,
    dtype: torch.dtype = torch.float64,
) -> EarCollection:
    """An ear collection like the thesis': few meshes, many 2D landmark sets.

    The mesh subjects' two ears share their generating coefficients up to a per-side Gaussian
    perturbation of ``asymmetry`` SD. The 2D sets show ears of other people (fresh draws):
    ``n_pairs`` of the test ears are seen twice, by two independent cameras (sets ``i`` and
    ``n_pairs + i``, listed in ``test_pairs``); every set's noise SD is uniform in ``noise``.
    Cameras: yaw, pitch and roll uniform in ± ``angles_deg`` (default ±30°, ±20°, ±15°), scale
    uniform in ``scale_range`` pixels per millimetre.
    """
    n_subjects = _count(n_subjects, "n_subjects")
    n_train, n_test = _count(n_train, "n_train"), _count(n_test, "n_test")
    n_pairs = _count(n_pairs, "n_pairs", 0)
    if 2 * n_pairs > n_test:
        raise ParameterError(f"n_pairs: at most n_test / 2 = {n_test // 2}, got {n_pairs}")
    lo, hi = (float(x) for x in noise)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
        raise ParameterError(f"noise: expected 0 <= low <= high, got {noise!r}")
    angles, scales = _check_views(angles_deg, scale_range)
    spacing = _check_spacing(spacing)
    rng = np.random.default_rng([seed, 12])
    p = len(EAR_PARAMETERS) + N_DETAIL
    base = rng.standard_normal((n_subjects, p))
    meshes, sides, subjects = [], [], []
    for side in _SIDES:
        c = base + float(asymmetry) * rng.standard_normal((n_subjects, p))
        captured = _ears(c, spacing, side, dtype).vertices
        meshes.append(to_canonical_right(captured, side))
        sides += [side] * n_subjects
        subjects.append(torch.arange(n_subjects))
    order = torch.stack(subjects, 1).reshape(-1)  # subject-major: (s0 left, s0 right, ...)
    perm = torch.stack([torch.arange(n_subjects), torch.arange(n_subjects) + n_subjects], 1)
    perm = perm.reshape(-1)
    all_meshes = torch.cat(meshes)[perm]
    all_sides = tuple(sides[i] for i in perm.tolist())
    # Other people's ears behind the 2D sets: n_test - n_pairs distinct test ears.
    n_test_ears = n_test - n_pairs
    coeffs = rng.standard_normal((n_train + n_test_ears, p))
    pop = _ears(coeffs, spacing, "right", dtype)
    ears = pop.vertices
    test_index = torch.cat([torch.arange(n_test_ears), torch.arange(n_pairs)]) + n_train
    train_ears, test_ears = ears[:n_train], ears[test_index]
    ids = pop.template.landmark_indices()
    out = {}
    for name, e in (("train", train_ears), ("test", test_ears)):
        clean, cam = _view(e[:, ids], rng, angles, scales, image_size)
        sd = torch.from_numpy(rng.uniform(lo, hi, e.shape[0])).to(dtype)
        noisy = clean + sd[:, None, None] * torch.from_numpy(rng.standard_normal(clean.shape))
        out[name] = (noisy.to(dtype), cam, sd)
    pairs = torch.stack([torch.arange(n_pairs), torch.arange(n_pairs) + n_test_ears], 1)
    return EarCollection(
        meshes=all_meshes,
        subjects=order,
        sides=all_sides,
        triangles=pop.triangles.clone(),
        landmark_ids=ids,
        template=pop.template,
        train_landmarks_2d=out["train"][0],
        test_landmarks_2d=out["test"][0],
        test_pairs=pairs.long(),
        train_ears=train_ears,
        test_ears=test_ears,
        train_cameras=out["train"][1],
        test_cameras=out["test"][1],
        train_noise=out["train"][2],
        test_noise=out["test"][2],
    )
