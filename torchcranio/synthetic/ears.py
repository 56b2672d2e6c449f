"""Synthetic ears: a parametric pinna, its population, and 2D landmark sets under scaled
orthographic cameras (the data of the ear-model pipeline, thesis ch. 6).

The pinna is a height field over a fixed triangulated ellipse in normalised ear coordinates
(a: up, b: backwards, both in [-1, 1] at the outline): a helix rim, the helix root (crus), a
forked antihelix, a deep concha, a tragus, an antitragus and a lobe, rising from a skirt of
scalp. Every ear of a population uses the same normalised grid, so vertices (and the 55
landmarks) correspond exactly across ears.

Ear frame, millimetres: x backwards (towards the back of the head), y up, z out of the head
(towards a camera looking at the left ear). The 55 landmarks follow the structure of the ibug
in-the-wild ear annotation (Zhou & Zafeiriou 2017: helix, lobule, antitragus, tragus, crus
helicis, antihelix, concha); their names and order are this library's own, given in
:data:`EAR_LANDMARK_NAMES`.

Scaled orthographic projection (thesis eq. 6.3): ``SOP(X) = s · P_o · R X + t`` with
``P_o = [[1, 0, 0], [0, 1, 0]]``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from torchcranio.errors import ParameterError
from torchcranio.structures import Mesh

__all__ = [
    "EAR_LANDMARK_NAMES",
    "EAR_PARAMETERS",
    "EarTemplate",
    "ear_template",
    "EarPopulation",
    "ear_population",
    "EarLandmarks2D",
    "ear_landmarks_2d",
    "scaled_orthographic",
]


def _group(name: str, n: int) -> list[str]:
    return [f"{name}_{i:02d}" for i in range(n)]


EAR_LANDMARK_NAMES: tuple[str, ...] = tuple(
    _group("helix", 20)
    + _group("lobule", 7)
    + _group("antitragus", 3)
    + _group("tragus", 4)
    + _group("crus_helicis", 4)
    + _group("antihelix", 10)
    + _group("concha", 7)
)

# Generating parameters: (name, mean, relative or absolute SD, kind).
EAR_PARAMETERS: tuple[tuple[str, float, float], ...] = (
    ("half_length_mm", 31.0, 0.07),
    ("half_breadth_mm", 17.0, 0.07),
    ("helix_mm", 4.5, 0.2),
    ("antihelix_mm", 2.8, 0.25),
    ("concha_depth_mm", 9.0, 0.15),
    ("lobe_mm", 2.0, 0.4),
    ("tragus_mm", 4.0, 0.2),
    ("tilt_deg", 15.0, 5.0),
    ("protrusion_deg", 20.0, 7.0),
)
_ABSOLUTE_SD = {"tilt_deg", "protrusion_deg"}


def _sig(t: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-t))


def _ridge(s: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-(((s - centre) / width) ** 2))


def _crus_t(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # Parameter of the nearest point on the crus segment (0.55, -0.75) → (0.10, -0.15).
    da, db = -0.45, 0.6
    return np.clip(((a - 0.55) * da + (b + 0.75) * db) / (da * da + db * db), 0.0, 1.0)


def _height(a: np.ndarray, b: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Height (mm) of the pinna above the scalp at normalised ear coordinates (a, b)."""
    s = np.sqrt(a * a + b * b)
    helix_on = _sig((a + 0.55 * np.minimum(b, 0.0) + 0.15) / 0.08) * _sig((a + 0.75) / 0.05)
    h = 1.5 + p["helix_mm"] * _ridge(s, 0.86, 0.09) * helix_on
    t = _crus_t(a, b)
    crus = np.sqrt((a - 0.55 + 0.45 * t) ** 2 + (b + 0.75 - 0.6 * t) ** 2)
    h = h + 0.55 * p["helix_mm"] * np.exp(-((crus / 0.08) ** 2))
    anti = _ridge(s, 0.56, 0.08) * _sig((b + 0.25) / 0.05) * _sig((a + 0.55) / 0.05)
    fork = np.exp(-(((a - 0.45) / 0.09) ** 2)) * _sig((b + 0.45) / 0.05) * _sig((0.4 - b) / 0.05)
    h = h + p["antihelix_mm"] * np.maximum(anti, 0.8 * fork)
    concha = ((a + 0.12) / 0.33) ** 2 + ((b + 0.2) / 0.42) ** 2
    h = h - p["concha_depth_mm"] * np.exp(-(concha**2))
    tragus = ((a + 0.18) / 0.18) ** 2 + ((b + 1.0) / 0.22) ** 2
    h = h + p["tragus_mm"] * np.exp(-tragus)
    antitragus = ((a + 0.45) / 0.12) ** 2 + ((b - 0.05) / 0.14) ** 2
    h = h + 0.5 * p["tragus_mm"] * np.exp(-antitragus)
    h = h + p["lobe_mm"] * np.clip(-(a + 0.55) / 0.35, 0.0, 1.0)
    # The pinna rises from the scalp at the outline.
    return h * _sig((1.0 - s) / 0.03)


def _landmark_ab() -> np.ndarray:
    """(55, 2) normalised (a, b) positions of the landmarks on the template."""
    pts: list[tuple[float, float]] = []
    for phi in np.linspace(-0.9, 2.3, 20):  # helix crest, front-top over the top to the back
        pts.append((0.86 * math.cos(phi), 0.86 * math.sin(phi)))
    for phi in np.linspace(2.45, 3.6, 7):  # around the lobe
        pts.append((0.93 * math.cos(phi), 0.93 * math.sin(phi)))
    for ang in np.linspace(-0.8, 0.8, 3):  # antitragus
        pts.append((-0.45 + 0.1 * math.cos(ang + math.pi), 0.05 + 0.12 * math.sin(ang + math.pi)))
    pts += [(-0.05, -0.95), (-0.15, -1.0), (-0.26, -0.98), (-0.34, -0.9)]  # tragus
    for t in (0.1, 0.35, 0.6, 0.85):  # crus helicis
        pts.append((0.55 - 0.45 * t, -0.75 + 0.6 * t))
    for phi in np.linspace(2.2, 0.3, 7):  # antihelix body
        pts.append((0.56 * math.cos(phi), 0.56 * math.sin(phi)))
    for b in (-0.4, -0.1, 0.2):  # antihelix fork (superior crus)
        pts.append((0.45, b))
    for ang in np.linspace(0.0, 2 * math.pi, 7, endpoint=False):  # concha rim
        pts.append((-0.12 + 0.3 * math.cos(ang), -0.2 + 0.38 * math.sin(ang)))
    return np.array(pts)


@functools.lru_cache(maxsize=4)
def _grid(spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (a, b) grid points inside the skirt ellipse and their Delaunay triangles."""
    half_len, half_br = 31.0, 17.0
    reach = 1.12
    # Spacing in millimetres on the template, converted to normalised units per axis.
    da, db = spacing / half_len, spacing / half_br
    aa, bb = np.meshgrid(np.arange(-reach, reach + da, da), np.arange(-reach, reach + db, db))
    ab = np.c_[aa.ravel(), bb.ravel()]
    s = np.linalg.norm(ab, axis=1)
    inner = ab[s < reach - 0.6 * min(da, db)]
    perimeter = 2 * math.pi * reach * math.sqrt((half_len**2 + half_br**2) / 2)
    ang = np.linspace(0.0, 2 * math.pi, int(perimeter / spacing), endpoint=False)
    ring = reach * np.c_[np.cos(ang), np.sin(ang)]
    ab = np.concatenate([inner, ring])
    # Triangulate in millimetres so that the triangles are well shaped.
    mm = ab * [half_len, half_br]
    tri = Delaunay(mm).simplices
    e1, e2 = mm[tri[:, 1]] - mm[tri[:, 0]], mm[tri[:, 2]] - mm[tri[:, 0]]
    # Orientation: counter-clockwise in (b, a) = (x back, y up), i.e. normals towards +z.
    cross = e1[:, 1] * e2[:, 0] - e1[:, 0] * e2[:, 1]
    tri[cross < 0] = tri[cross < 0][:, [0, 2, 1]]
    area = 0.5 * np.abs(cross)
    return ab, tri[area > 1e-6 * spacing**2].astype(np.int64)


def _params(values: dict[str, float] | None = None) -> dict[str, float]:
    p = {name: mean for name, mean, _ in EAR_PARAMETERS}
    if values:
        p.update(values)
    return p


def _ear_vertices(ab: np.ndarray, p: dict[str, float]) -> np.ndarray:
    a, b = ab[:, 0], ab[:, 1]
    h = _height(a, b, p)
    x = b * p["half_breadth_mm"]  # backwards
    y = a * p["half_length_mm"]  # up
    # Protrusion: the pinna swings out about its front attachment, behind the tragus line.
    front = -0.9 * p["half_breadth_mm"]
    lever = np.clip(x - front, 0.0, None) * _sig((1.05 - np.sqrt(a * a + b * b)) / 0.03)
    z = h + np.tan(np.deg2rad(p["protrusion_deg"] - 20.0)) * lever
    # Tilt: the long axis leans backwards by tilt_deg (rotation in the ear plane).
    t = np.deg2rad(p["tilt_deg"] - 15.0)
    xr = math.cos(t) * x + math.sin(t) * y
    yr = -math.sin(t) * x + math.cos(t) * y
    return np.c_[xr, yr, z]


@dataclass
class EarTemplate(Mesh):
    """The synthetic ear template (a :class:`torchcranio.Mesh`, open: its boundary is the scalp
    skirt). ``landmarks`` maps the 55 :data:`EAR_LANDMARK_NAMES` to vertex indices;
    ``coordinates`` (V, 2) holds each vertex's normalised (a, b) ear coordinates."""

    coordinates: torch.Tensor | None = None

    def landmark_indices(self) -> torch.Tensor:
        """(55,) vertex indices in :data:`EAR_LANDMARK_NAMES` order."""
        return torch.tensor([self.landmarks[n] for n in EAR_LANDMARK_NAMES], dtype=torch.long)


@functools.lru_cache(maxsize=4)
def _ear_template(spacing: float) -> EarTemplate:
    ab, tri = _grid(spacing)
    v = _ear_vertices(ab, _params())
    targets = _landmark_ab()
    d = ((ab[None, :, :] - targets[:, None, :]) * [31.0, 17.0]) ** 2
    idx = d.sum(-1).argmin(1)
    if len(set(idx.tolist())) != len(idx):
        raise RuntimeError("ear landmarks collide at this spacing")  # pragma: no cover
    return EarTemplate(
        vertices=torch.from_numpy(v),
        triangles=torch.from_numpy(tri),
        landmarks={n: int(i) for n, i in zip(EAR_LANDMARK_NAMES, idx)},
        regions={},
        sym=None,
        coordinates=torch.from_numpy(ab),
    )


def ear_template(spacing: float = 0.9) -> EarTemplate:
    """The synthetic ear template.

    Args:
        spacing: grid spacing in millimetres (0.9 gives about 2 900 vertices); in [0.4, 3].

    Returns:
        :class:`EarTemplate` (a fresh copy), ear frame in millimetres.
    """
    if not 0.4 <= float(spacing) <= 3.0:
        raise ParameterError(f"spacing: expected a value in [0.4, 3] mm, got {spacing!r}")
    t = _ear_template(float(spacing))
    return EarTemplate(
        vertices=t.vertices.clone(),
        triangles=t.triangles.clone(),
        landmarks=dict(t.landmarks),
        regions={},
        sym=None,
        coordinates=t.coordinates.clone(),
    )


@dataclass
class EarPopulation:
    """Synthetic ears in correspondence with :func:`ear_template`.

    Attributes:
        vertices: (n, V, 3) float tensor, millimetres, ear frame.
        triangles: (F, 3) int64.
        coeffs: (n, P) generating coefficients in SD units, order of :data:`EAR_PARAMETERS`.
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


def ear_population(
    n: int, seed: int = 0, spacing: float = 0.9, dtype: torch.dtype = torch.float64
) -> EarPopulation:
    """``n`` random ears: size, aspect, helix, antihelix, concha depth, lobe, tragus, tilt and
    protrusion drawn independently (Gaussian, SDs in :data:`EAR_PARAMETERS`)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ParameterError(f"n: expected a positive integer, got {n!r}")
    t = ear_template(spacing)
    ab = t.coordinates.numpy()
    rng = np.random.default_rng(seed)
    coeffs = rng.standard_normal((n, len(EAR_PARAMETERS)))
    values = np.empty_like(coeffs)
    verts = []
    for i in range(n):
        p = {}
        for j, (name, mean, sd) in enumerate(EAR_PARAMETERS):
            step = sd if name in _ABSOLUTE_SD else sd * mean
            # Sizes stay positive: clip the draw at 3.5 SD.
            p[name] = mean + step * float(np.clip(coeffs[i, j], -3.5, 3.5))
            values[i, j] = p[name]
        verts.append(_ear_vertices(ab, p))
    v = torch.from_numpy(np.stack(verts)).to(dtype)
    idx = t.landmark_indices()
    return EarPopulation(
        vertices=v,
        triangles=t.triangles.clone(),
        coeffs=torch.from_numpy(coeffs).to(dtype),
        parameters=torch.from_numpy(values).to(dtype),
        landmarks=v[:, idx],
        template=t,
    )


def scaled_orthographic(
    points: torch.Tensor, rotation: torch.Tensor, scale: torch.Tensor, translation: torch.Tensor
) -> torch.Tensor:
    """Scaled orthographic projection, thesis eq. 6.3: ``s · P_o · R X + t``.

    Args:
        points: (B, N, 3) millimetres. rotation: (B, 3, 3). scale: (B,) pixels per millimetre.
        translation: (B, 2) pixels.

    Returns:
        (B, N, 2) image points (pixels; x right, y up as in the camera frame).
    """
    cam = points @ rotation.transpose(-1, -2)
    return scale[:, None, None] * cam[..., :2] + translation[:, None, :]


@dataclass
class EarLandmarks2D:
    """2D ear landmark sets with their generating ears and cameras.

    Attributes:
        points: (n, 55, 2) noisy image landmarks (pixels, y up).
        clean: (n, 55, 2) noise-free projections.
        ears: :class:`EarPopulation` (the 3D ears projected).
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
    max_angle_deg: float = 25.0,
    scale_range: tuple[float, float] = (1.5, 3.5),
    image_size: int = 256,
    spacing: float = 0.9,
    dtype: torch.dtype = torch.float64,
) -> EarLandmarks2D:
    """Random ears seen by random scaled orthographic cameras, with Gaussian landmark noise.

    Each camera looks at the ear from its outer side, turned by a random rotation of angle
    uniform in [0, ``max_angle_deg``]; the scale (pixels per millimetre) is uniform in
    ``scale_range``; the ear lands uniformly where all its landmarks fit in an image of
    ``image_size`` pixels.
    """
    if not (math.isfinite(float(noise)) and float(noise) >= 0):
        raise ParameterError(f"noise: expected a finite value >= 0, got {noise!r}")
    lo, hi = (float(x) for x in scale_range)
    if not 0 < lo <= hi:
        raise ParameterError(f"scale_range: expected 0 < low <= high, got {scale_range!r}")
    ears = ear_population(n, seed=seed, spacing=spacing, dtype=dtype)
    rng = np.random.default_rng([seed, 3])
    axes = rng.standard_normal((n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.deg2rad(float(max_angle_deg)) * rng.random(n)
    rot = torch.from_numpy(Rotation.from_rotvec(axes * angles[:, None]).as_matrix()).to(dtype)
    scale = torch.from_numpy(rng.uniform(lo, hi, n)).to(dtype)
    at_origin = scaled_orthographic(ears.landmarks, rot, scale, torch.zeros(n, 2, dtype=dtype))
    # Place each ear uniformly where its landmarks fit in the image (centred if they cannot).
    low, high = at_origin.min(1).values.numpy(), at_origin.max(1).values.numpy()
    t_lo, t_hi = -low, image_size - high
    u = rng.random((n, 2))
    shift = np.where(t_hi >= t_lo, t_lo + u * (t_hi - t_lo), 0.5 * (t_lo + t_hi))
    centre = torch.from_numpy(shift).to(dtype)
    clean = at_origin + centre[:, None, :]
    noisy = clean + torch.from_numpy(rng.normal(0.0, float(noise), clean.shape)).to(dtype)
    return EarLandmarks2D(noisy, clean, ears, rot, scale, centre, float(noise))
