"""Simulated 3D scans of synthetic heads, with the ground truth a real scanner never gives.

A scan re-meshes a population member (a mesh on the template's topology) with a different,
randomly rotated geodesic triangulation of the template's sphere parameter: every scan vertex is
a point of the source surface, recorded as (source triangle, barycentric coordinates), so the true
correspondence of every scan vertex is known. The scan then gets a random rigid pose and,
optionally, Gaussian noise, holes (top of the head, under the chin, behind the ears), outlier
points and a half-head partial view, as a structured-light or stereo camera would give.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from torchcranio._checks import as_tensor, check_finite
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.structures import Mesh
from torchcranio.synthetic._atlas import capture_atlas, default_views
from torchcranio.synthetic._sphere import geodesic_sphere
from torchcranio.synthetic.albedo import albedo_fields
from torchcranio.synthetic.template import HeadTemplate, head_template

__all__ = ["Scan", "scan", "HOLE_NAMES"]

HOLE_NAMES = ("top", "chin", "ears")


@dataclass
class Scan(Mesh):
    """A simulated scan (a :class:`torchcranio.Mesh` without correspondence to the template).

    Attributes:
        vertices: (M, 3) float tensor, millimetres, scanner frame (noise and outliers included).
        triangles: (F', 3) int64; outlier vertices belong to no triangle.
        landmarks: name → (3,) true landmark position in the scanner frame.
        rotation: (3, 3), translation: (3,): scanner = source @ rotation.T + translation.
        source_triangle: (M,) int64 index into the source (template) triangles; -1 for outliers.
        source_barycentric: (M, 3) barycentric coordinates in that triangle; NaN for outliers.
        true_vertices: (M, 3) noise-free positions in the scanner frame; NaN for outliers.
        is_outlier: (M,) bool.
        colors: (M, 3) the true albedo at each vertex, RGB in [0, 1] (random for outliers).
        atlas: the scanner's :class:`~torchcranio.TextureAtlas`: one image per camera view
            (true albedo times the view's illumination gain, ``atlas.gains``) and each
            triangle's corner UVs in the view that textures it; None when ``atlas_size=0``.
    """

    rotation: torch.Tensor | None = None
    translation: torch.Tensor | None = None
    source_triangle: torch.Tensor | None = None
    source_barycentric: torch.Tensor | None = None
    true_vertices: torch.Tensor | None = None
    is_outlier: torch.Tensor | None = None


def _template_for(n_vertices: int, resolution: int | None) -> HeadTemplate:
    if resolution is not None:
        t = head_template(resolution)
        if t.n_vertices != n_vertices:
            raise ShapeError(
                f"vertices: template resolution {resolution} has {t.n_vertices} vertices, "
                f"got {n_vertices}"
            )
        return t
    guess = int(round(math.sqrt(n_vertices / 9.8)))
    for res in sorted(
        range(max(6, guess - 3), min(80, guess + 3) + 1), key=lambda r: abs(r - guess)
    ):
        t = head_template(res)
        if t.n_vertices == n_vertices:
            return t
    raise ShapeError(
        f"vertices: {n_vertices} vertices match no template resolution; pass template= or "
        "resolution= for meshes on the head template's topology"
    )


def _locate(points: np.ndarray, dirs: np.ndarray, faces: np.ndarray, k: int = 16):
    """Containing triangle and barycentric coordinates of unit ``points`` on the sphere mesh.

    The spherical triangulation is (dirs, faces); triangle -1 where none contains the point.
    """
    cent = dirs[faces].mean(1)
    cent /= np.linalg.norm(cent, axis=1, keepdims=True)
    _, cand = cKDTree(cent).query(points, k=k)
    corners = dirs[faces[cand]]  # (M, k, 3 corners, 3 coords)
    mats = np.swapaxes(corners, -1, -2)  # columns are the corners
    rhs = np.broadcast_to(points[:, None, :], cand.shape + (3,))
    lam = np.linalg.solve(mats, rhs[..., None])[..., 0]
    lam = lam / lam.sum(-1, keepdims=True)
    score = lam.min(-1)
    # Rays through the cone of a triangle: positive weights and in front (sum > 0 above).
    best = np.argmax(score, axis=1)
    rows = np.arange(len(points))
    tri = cand[rows, best]
    bary = lam[rows, best]
    ok = score[rows, best] >= -1e-9
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    return np.where(ok, tri, -1), bary


def _clean_faces(f: np.ndarray, n: int) -> np.ndarray:
    """Drop faces that would leave bow-tie vertices or dangling ears at a cut."""
    keep = np.ones(len(f), bool)
    for _ in range(10):
        ff = f[keep]
        edges = np.sort(ff[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, inv, count = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
        open_edges = (count[inv.reshape(-1, 3)] == 1).sum(1)
        bad = np.flatnonzero(keep)[open_edges >= 3]
        if len(bad) == 0:
            break
        keep[bad] = False
    return f[keep]


def _hole_mask(
    src: np.ndarray, normals: np.ndarray, holes: Sequence[Any], top_y: float
) -> np.ndarray:
    """Points of the source frame (head frame, with unit normals) inside the requested holes."""
    x, y, z = src[:, 0], src[:, 1], src[:, 2]
    mask = np.zeros(len(src), bool)
    for h in holes:
        if isinstance(h, str):
            if h == "top":
                mask |= y > top_y - 28.0
            elif h == "chin":
                mask |= (y < -80.0) & (y > -125.0) & (z > -10.0) & (np.abs(x) < 45.0)
            elif h == "ears":
                # The back of the pinna and the scalp behind it, hidden from a frontal camera.
                behind = (np.abs(x) > 58.0) & (z < 0.0) & (z > -55.0) & (np.abs(y + 2.0) < 34.0)
                mask |= behind & (normals[:, 2] < -0.25)
            else:
                raise ParameterError(
                    f"holes: expected names in {HOLE_NAMES} or (centre, radius) pairs, got {h!r}"
                )
        else:
            try:
                centre, radius = h
                centre = np.asarray(centre, float).reshape(3)
                radius = float(radius)
            except Exception as exc:
                raise ParameterError(
                    f"holes: expected names in {HOLE_NAMES} or (centre, radius) pairs, got {h!r}"
                ) from exc
            mask |= np.linalg.norm(src - centre, axis=1) < radius
    return mask


def _face_mask(
    surf: np.ndarray, normals: np.ndarray, src: np.ndarray, landmarks: dict[str, int]
) -> np.ndarray:
    """Points (head frame, with unit normals) a frontal face scanner sees.

    The face from forehead to chin and between the ears, without cranium, ears or neck.

    The cut follows the subject's own landmarks, so children and adults are cut alike: the
    hairline lies 0.5 nasion-gnathion face heights above nasion (about 60 mm on an adult), the
    side cut 15 % of the same height in front of the tragia, the lower cut just under gnathion.
    Only surface turned towards the camera (normal within about 75° of +z) is kept.
    """
    lm = {name: src[i] for name, i in landmarks.items()}
    height = float(np.linalg.norm(lm["nasion"] - lm["gnathion"]))
    top = lm["nasion"][1] + 0.5 * height
    bottom = lm["gnathion"][1] - 0.04 * height
    front = 0.5 * (lm["tragion_l"][2] + lm["tragion_r"][2]) + 0.15 * height
    y, z = surf[:, 1], surf[:, 2]
    return (y < top) & (y > bottom) & (z > front) & (normals[:, 2] > 0.25)


def _view_direction(partial: Any) -> np.ndarray | None:
    named = {
        "left": (1.0, 0.0, 0.0),
        "right": (-1.0, 0.0, 0.0),
        "front": (0.0, 0.0, 1.0),
        "back": (0.0, 0.0, -1.0),
    }
    if partial is None or (isinstance(partial, str) and partial == "face"):
        return None
    if isinstance(partial, str):
        if partial not in named:
            raise ParameterError(
                f"partial: expected None, 'face', one of {sorted(named)} or a (3,) direction, "
                f"got {partial!r}"
            )
        return np.array(named[partial])
    d = np.asarray(partial, float).reshape(-1)
    if d.shape != (3,) or not np.isfinite(d).all() or np.linalg.norm(d) == 0:
        raise ParameterError(f"partial: expected a non-zero (3,) direction, got {partial!r}")
    return d / np.linalg.norm(d)


def _check_scan_arguments(
    vertices: Any, noise: float, outliers: float, atlas_size: Any
) -> torch.Tensor:
    """The (V, 3) floating vertices of :func:`scan`, its noise, outlier and atlas arguments."""
    x = as_tensor(vertices, "vertices")
    if x.dim() != 2 or x.shape[1] != 3:
        raise ShapeError(f"vertices: expected shape (V, 3), got {tuple(x.shape)}")
    if not x.is_floating_point():
        x = x.double()
    check_finite(x, "vertices")
    for name, val in (("noise", noise), ("outliers", outliers)):
        if not (math.isfinite(float(val)) and float(val) >= 0):
            raise ParameterError(f"{name}: expected a finite value >= 0, got {val!r}")
    if isinstance(atlas_size, bool) or not isinstance(atlas_size, (int, np.integer)):
        raise ParameterError(f"atlas_size: expected an integer, got {atlas_size!r}")
    if atlas_size != 0 and not 8 <= atlas_size <= 8192:
        raise ParameterError(f"atlas_size: expected 0 or an integer in [8, 8192], got {atlas_size}")
    return x


def scan(
    vertices: Any,
    seed: int = 0,
    noise: float = 0.0,
    holes: Sequence[Any] = (),
    outliers: float = 0.0,
    partial: Any = None,
    resolution: int | None = None,
    density: int | None = None,
    max_rotation_deg: float = 30.0,
    max_translation_mm: float = 100.0,
    template: HeadTemplate | None = None,
    albedo: Any = None,
    views: Sequence[Any] | None = None,
    atlas_size: int = 256,
) -> Scan:
    """Simulate a 3D scan of a head given on the template's topology.

    Args:
        vertices: (V, 3) float, millimetres, a head in correspondence with :func:`head_template`
            (e.g. ``population(...).vertices[i]``).
        seed: random seed for the triangulation's rotation, pose, noise, outliers.
        noise: standard deviation of Gaussian noise per coordinate, millimetres.
        holes: names among ``"top"``, ``"chin"``, ``"ears"`` (behind the ears) and/or
            ``(centre (3,), radius)`` pairs in the head frame (millimetres).
        outliers: number of outlier points as a fraction of the scan's surface vertices, drawn
            uniformly in the scan's bounding box enlarged by 10 %.
        partial: None (whole head), ``"left"``, ``"right"``, ``"front"``, ``"back"`` or a (3,)
            head-frame direction: keep only the half seen from that side; ``"face"``: what a
            frontal face scanner sees, the face regions from near the hairline to the chin and in
            front of the ears (no cranium, ears or neck).
        resolution: the template resolution of ``vertices`` (inferred from V when None).
        density: geodesic frequency of the scan's triangulation (default: the template's plus 7,
            so that vertex counts always differ).
        max_rotation_deg: the pose's rotation angle is uniform in [0, this], about a random axis.
        max_translation_mm: the pose's translation is uniform in a ball of this radius.
        template: the template of ``vertices`` (overrides ``resolution``).
        albedo: the head's colour: an :class:`~torchcranio.synthetic.albedo.AlbedoField`
            (``population(...).albedo_fields[i]``, detail finer than the vertices), a (V, 3)
            per-vertex albedo on the template (``population(...).albedo[i]``, interpolated), or
            None for a default subject's albedo.
        views: the scanner's camera views (names or (azimuth, elevation) pairs in degrees of
            :func:`torchcranio.render`, scanner frame); default five around the head and one
            from above, or three around the face for ``partial="face"``.
        atlas_size: side of each view's image in pixels; 0 gives no atlas.

    Returns:
        :class:`Scan`; ``scan.vertices ≈ source @ R.T + t`` on the true surface plus noise.

    Example:
        >>> from torchcranio.synthetic import population
        >>> s = scan(population(1, resolution=12).vertices[0], seed=1)
        >>> s.vertices.shape[0] != 1 and s.source_barycentric.shape[1]
        3
    """
    x = _check_scan_arguments(vertices, noise, outliers, atlas_size)
    if isinstance(holes, str):
        holes = (holes,)
    view = _view_direction(partial)
    t = template if template is not None else _template_for(int(x.shape[0]), resolution)
    if t.n_vertices != x.shape[0]:
        raise ShapeError(f"vertices: template has {t.n_vertices} vertices, got {x.shape[0]}")
    src = x.detach().cpu().double().numpy()
    dirs = t.directions.numpy()
    tf = t.triangles.numpy()
    rng = np.random.default_rng(seed)
    freq = int(density) if density is not None else t.resolution + 7
    if not 4 <= freq <= 120:
        raise ParameterError(f"density: expected an integer in [4, 120], got {density!r}")
    sphere, sf = geodesic_sphere(freq)
    sphere = sphere @ Rotation.random(random_state=rng).as_matrix().T

    tri, bary = _locate(sphere, dirs, tf)
    found = tri >= 0
    surf = (src[tf[np.maximum(tri, 0)]] * bary[:, :, None]).sum(1)
    # Holes and partial views remove surface points (in the head frame, before the pose).
    fn = np.cross(src[tf[:, 1]] - src[tf[:, 0]], src[tf[:, 2]] - src[tf[:, 0]])
    vn = np.zeros_like(src)
    for k in range(3):
        np.add.at(vn, tf[:, k], fn)
    nrm = (vn[tf[np.maximum(tri, 0)]] * bary[:, :, None]).sum(1)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    keep = found & ~_hole_mask(surf, nrm, holes, float(src[:, 1].max()))
    if isinstance(partial, str) and partial == "face":
        keep &= _face_mask(surf, nrm, src, t.landmarks)
    faces = sf[keep[sf].all(1)]
    if view is not None:
        fn = np.cross(surf[faces[:, 1]] - surf[faces[:, 0]], surf[faces[:, 2]] - surf[faces[:, 0]])
        faces = faces[fn @ view > 0]
    # Faces collapsed by the mapping (a sample pair inside one source triangle edge) are dropped.
    area = 0.5 * np.linalg.norm(
        np.cross(surf[faces[:, 1]] - surf[faces[:, 0]], surf[faces[:, 2]] - surf[faces[:, 0]]),
        axis=1,
    )
    faces = _clean_faces(faces[area > 1e-8], len(surf))
    used = np.zeros(len(surf), bool)
    used[faces.ravel()] = True
    new = -np.ones(len(surf), np.int64)
    new[used] = np.arange(int(used.sum()))
    faces = new[faces]
    surf, tri, bary = surf[used], tri[used], bary[used]
    if len(surf) == 0:
        raise ParameterError("holes/partial: nothing of the surface is left in the scan")

    colour_at, colors = _colour_source(albedo, t, tri, bary, faces)

    # Random rigid pose.
    angle = np.deg2rad(float(max_rotation_deg)) * rng.random()
    axis = rng.standard_normal(3)
    rot = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    direction = rng.standard_normal(3)
    trans = (
        direction / np.linalg.norm(direction) * float(max_translation_mm) * rng.random() ** (1 / 3)
    )
    true = surf @ rot.T + trans
    pts = true + rng.normal(0.0, float(noise), true.shape) if noise > 0 else true.copy()
    atlas = None
    if int(atlas_size) > 0:
        # A stream of its own, so that geometry stays what it was without colour.
        atlas = capture_atlas(
            true,
            faces.astype(np.int64),
            colour_at,
            default_views(partial) if views is None else views,
            int(atlas_size),
            np.random.default_rng([int(seed), 5]),
        )
    n_out = int(round(float(outliers) * len(pts)))
    if n_out:
        lo, hi = true.min(0), true.max(0)
        pad = 0.1 * (hi - lo)
        extra = rng.uniform(lo - pad, hi + pad, (n_out, 3))
        pts = np.concatenate([pts, extra])
        true = np.concatenate([true, np.full((n_out, 3), np.nan)])
        tri = np.concatenate([tri, -np.ones(n_out, np.int64)])
        bary = np.concatenate([bary, np.full((n_out, 3), np.nan)])
        junk = np.random.default_rng([int(seed), 6]).random((n_out, 3))
        colors = np.concatenate([colors, junk])
    is_out = np.zeros(len(pts), bool)
    is_out[len(pts) - n_out :] = n_out > 0
    landmarks = {
        name: torch.from_numpy(src[i] @ rot.T + trans).to(x.dtype)
        for name, i in t.landmarks.items()
    }
    return Scan(
        vertices=torch.from_numpy(pts).to(x.dtype),
        triangles=torch.from_numpy(faces.astype(np.int64)),
        landmarks=landmarks,
        regions={},
        sym=None,
        rotation=torch.from_numpy(rot).to(x.dtype),
        translation=torch.from_numpy(trans).to(x.dtype),
        source_triangle=torch.from_numpy(tri.astype(np.int64)),
        source_barycentric=torch.from_numpy(bary).to(x.dtype),
        true_vertices=torch.from_numpy(true).to(x.dtype),
        is_outlier=torch.from_numpy(is_out),
        colors=torch.from_numpy(colors).to(x.dtype),
        atlas=atlas,
    )


def _colour_source(albedo: Any, t: HeadTemplate, tri: np.ndarray, bary: np.ndarray, faces):
    """The true albedo of the scan.

    At its vertices (M, 3), and a function of (scan triangle, barycentric) for the camera images.
    """
    tf = t.triangles.numpy()
    if albedo is not None and not callable(albedo):
        per_vertex = as_tensor(albedo, "albedo").detach().cpu().double()
        if per_vertex.shape != (t.n_vertices, 3):
            raise ShapeError(
                f"albedo: expected an AlbedoField or ({t.n_vertices}, 3) colours, got "
                f"{tuple(per_vertex.shape)}"
            )
        check_finite(per_vertex, "albedo")
        vertex_colours = (per_vertex.numpy()[tf[tri]] * bary[:, :, None]).sum(1)

        def colour_at(ids: np.ndarray, w: np.ndarray) -> np.ndarray:
            return (vertex_colours[faces[ids]] * w[:, :, None]).sum(1)

        return colour_at, np.clip(vertex_colours, 0.0, 1.0)
    field = albedo if albedo is not None else albedo_fields(t, 1, seed=0)[0]
    # Rest positions on the template: where the albedo of each scan vertex is defined.
    rest = (t.vertices.numpy()[tf[tri]] * bary[:, :, None]).sum(1)

    def colour_at(ids: np.ndarray, w: np.ndarray) -> np.ndarray:
        return field((rest[faces[ids]] * w[:, :, None]).sum(1))

    return colour_at, field(rest)
