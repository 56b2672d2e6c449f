"""Closed 2D outlines of a 3D head seen from the side, the top and the front (thesis §3.1.1).

A pose-normalised head (x left, y up, z forward, millimetres) is projected orthographically onto
the three canonical planes; each view's outline is the outer boundary of the projected surface.
Two ways of finding that boundary are provided:

- ``"raster"`` (the default): the projected triangles are filled into a binary image with OpenCV
  (``cv2.fillConvexPoly``, sub-pixel vertex positions) and the outer contour is traced with
  ``cv2.findContours``. On analytic solids its error is a small fraction of the pixel size.
- ``"sweep"``: the min/max sweep of §3.1.1 -- the vertical axis is traversed in steps and the
  extreme vertex coordinates of each step are the outline. It only sees vertices, so its error
  grows where the mesh is coarse compared with the step (measured in ``benchmarks/profiles.py``
  and ``tests/profiles/test_extraction.py``).

Before projection the neck is cut by a sloping plane placed from the facial landmarks (§3.1.1
cropping) and the ears are removed from the top and front views, where they would otherwise
bulge out of the cranial outline.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np
import torch
import trimesh.intersections
from scipy.ndimage import gaussian_filter1d

from torchcranio._checks import as_tensor, check_finite, check_triangles
from torchcranio.errors import DegenerateInputError, MeshError, ParameterError, ShapeError

__all__ = [
    "VIEWS",
    "view_coordinates",
    "landmark_positions",
    "neck_plane",
    "flatten_ears",
    "extract_profiles",
]

# Columns of (x, y, z) that make each view's 2D coordinates, and the axis each view looks along.
VIEWS: dict[str, tuple[int, int]] = {"side": (2, 1), "top": (0, 2), "front": (0, 1)}

# Landmark names that mark the ears: they are not facial (face size) and they place the ear boxes.
_EAR_WORDS = ("tragion", "otobasion", "superaurale", "subaurale", "postaurale", "ear")


def view_coordinates(points: Any, view: str) -> torch.Tensor:
    """The 2D coordinates of 3D points in one view: side (z, y), top (x, z), front (x, y).

    Args:
        points: (..., 3) float tensor, millimetres, in the head frame.
        view: ``"side"``, ``"top"`` or ``"front"``.

    Returns:
        (..., 2) tensor, millimetres.

    Example:
        >>> view_coordinates(torch.tensor([1.0, 2.0, 3.0]), "side")
        tensor([3., 2.])
    """
    _check_view(view)
    p = as_tensor(points, "points")
    if p.shape[-1] != 3:
        raise ShapeError(f"points: expected shape (..., 3), got {tuple(p.shape)}")
    return p[..., list(VIEWS[view])]


def landmark_positions(landmarks: Mapping[str, Any] | None, vertices: Any) -> dict[str, np.ndarray]:
    """Landmark positions as float64 (3,) arrays from name → vertex index or name → (3,) point.

    Args:
        landmarks: name → vertex index (int) or name → (3,) position in millimetres; None → {}.
        vertices: (V, 3) vertices the indices refer to.

    Returns:
        name → (3,) float64 numpy array.
    """
    if not landmarks:
        return {}
    v = np.asarray(vertices, dtype=np.float64)
    out: dict[str, np.ndarray] = {}
    for name, value in landmarks.items():
        t = as_tensor(value, f"landmarks[{name!r}]")
        if t.numel() == 1 and not t.is_floating_point():
            i = int(t)
            if not 0 <= i < len(v):
                raise ParameterError(f"landmarks[{name!r}]: vertex index {i} outside [0, {len(v)})")
            out[name] = v[i].copy()
        elif t.numel() == 3:
            p = t.reshape(3).double().numpy()
            if not np.isfinite(p).all():
                raise ParameterError(f"landmarks[{name!r}]: position is not finite, got {p}")
            out[name] = p
        else:
            raise ShapeError(
                f"landmarks[{name!r}]: expected a vertex index or a (3,) position, got shape "
                f"{tuple(t.shape)}"
            )
    return out


def _is_ear(name: str) -> bool:
    return any(w in name.lower() for w in _EAR_WORDS)


def neck_plane(
    landmarks: Mapping[str, np.ndarray], drop: float = 0.5, slope: float = 15.0
) -> tuple[np.ndarray, np.ndarray]:
    """The sloping plane that cuts the neck, placed from the facial landmarks (§3.1.1 cropping).

    The face size is the mean distance of the facial landmarks from their centroid. The plane
    passes ``drop`` face sizes below the lowest facial landmark and rises towards the back of the
    head at ``slope`` degrees, so that the chin is kept while the cut stays close to the base of
    the skull behind.

    Args:
        landmarks: name → (3,) position, millimetres (ear landmarks are ignored).
        drop: distance below the lowest facial landmark, in face sizes.
        slope: rise of the plane towards the back, degrees in [0, 80].

    Returns:
        (origin (3,), normal (3,)): points p with ``(p - origin) @ normal > 0`` are kept.
    """
    face = np.stack([p for n, p in landmarks.items() if not _is_ear(n)]) if landmarks else None
    if face is None or len(face) < 3:
        raise DegenerateInputError(
            "neck_plane: need at least 3 facial landmarks to place the neck cut, got "
            f"{0 if face is None else len(face)}"
        )
    if not 0.0 <= slope <= 80.0:
        raise ParameterError(f"slope: expected degrees in [0, 80], got {slope}")
    size = float(np.linalg.norm(face - face.mean(0), axis=1).mean())
    low = face[np.argmin(face[:, 1])]
    origin = np.array([0.0, low[1] - drop * size, low[2]])
    phi = np.deg2rad(slope)
    # Tilted forward: the kept half-space's boundary is higher where z is smaller (the back).
    normal = np.array([0.0, np.cos(phi), np.sin(phi)])
    return origin, normal


def flatten_ears(
    vertices: np.ndarray, landmarks: Mapping[str, np.ndarray], tolerance: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Press both ears onto the scalp, so that they leave the top and front outlines (§3.1.1).

    For each side with ear landmarks (tragion, otobasion, superaurale, subaurale, ...), a box
    around the landmarks holds the pinna. A quadratic ``|x| = q(y, z)`` is fitted by least squares
    to the scalp in a ring around that box, and every box vertex standing more than ``tolerance``
    outside it is moved onto it. Moving (rather than deleting) the ear keeps the mesh closed, so
    the silhouette shows the scalp where the ear was instead of a notch.

    Args:
        vertices: (V, 3) float64 array, millimetres, head frame.
        landmarks: name → (3,) position; ear landmarks are chosen by name, the side by the sign
            of x.
        tolerance: millimetres above the fitted scalp before a vertex counts as ear.

    Returns:
        (flattened vertices (V, 3), indices (E,) of the moved vertices). Unchanged vertices and an
        empty index array when no ear landmark is given.
    """
    out = vertices.copy()
    moved = []
    x, y, z = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    for side in (1.0, -1.0):
        pts = [p for n, p in landmarks.items() if _is_ear(n) and np.sign(p[0]) == side]
        if not pts:
            continue
        pts_a = np.stack(pts)
        # The pinna spans roughly 60 mm up-down and reaches 40 mm behind the tragion.
        y_lo, y_hi = (
            min(pts_a[:, 1].min() - 12.0, pts_a[:, 1].mean() - 36.0),
            max(pts_a[:, 1].max() + 12.0, pts_a[:, 1].mean() + 36.0),
        )
        z_lo, z_hi = pts_a[:, 2].min() - 40.0, pts_a[:, 2].max() + 12.0
        root = np.abs(pts_a[:, 0]).min() - 15.0
        lateral = side * x > root
        box = lateral & (y > y_lo) & (y < y_hi) & (z > z_lo) & (z < z_hi)
        margin = 15.0
        ring = (
            lateral
            & (y > y_lo - margin)
            & (y < y_hi + margin)
            & (z > z_lo - margin)
            & (z < z_hi + margin)
            & ~box
        )
        if ring.sum() < 12 or not box.any():
            continue

        def features(yy: np.ndarray, zz: np.ndarray) -> np.ndarray:
            return np.stack([np.ones_like(yy), yy, zz, yy * yy, yy * zz, zz * zz], axis=1)

        coef, *_ = np.linalg.lstsq(features(y[ring], z[ring]), side * x[ring], rcond=None)
        scalp = features(y[box], z[box]) @ coef
        ear = np.flatnonzero(box)[side * x[box] > scalp + tolerance]
        out[ear, 0] = side * (features(y[ear], z[ear]) @ coef)
        moved.append(ear)
    idx = np.concatenate(moved) if moved else np.zeros(0, dtype=np.int64)
    return out, idx


def _check_view(view: str) -> None:
    if view not in VIEWS:
        raise ParameterError(f"view: expected one of {tuple(VIEWS)}, got {view!r}")


def _keep_faces(triangles: np.ndarray, dropped: np.ndarray, n_vertices: int) -> np.ndarray:
    if dropped.size == 0:
        return triangles
    mask = np.zeros(n_vertices, dtype=bool)
    mask[dropped] = True
    return triangles[~mask[triangles].any(axis=1)]


def _raster_outline(points: np.ndarray, triangles: np.ndarray, resolution: float) -> np.ndarray:
    """Outer contour of the union of 2D triangles, traced on a binary image; (P, 2) float64."""
    pad = 3.0 * resolution
    corners = points[triangles.reshape(-1)]
    lo = corners.min(0) - pad
    hi = corners.max(0) + pad
    width, height = (np.ceil((hi - lo) / resolution).astype(int) + 1).tolist()
    if width * height > 64_000_000:
        raise ParameterError(
            f"resolution: {resolution} mm gives a {width}x{height} image; use a coarser resolution"
        )
    image = np.zeros((height, width), dtype=np.uint8)
    # Pixel centres sit at integer coordinates; shift=4 keeps 1/16-pixel vertex positions.
    pix = np.round((points - lo) / resolution * 16.0).astype(np.int32)
    tri = pix[triangles]  # (F, 3, 2)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    cross = e1[:, 0].astype(np.int64) * e2[:, 1] - e1[:, 1].astype(np.int64) * e2[:, 0]
    # First the triangles of one facing: on a closed surface they alone cover the silhouette.
    # Then only those of the other facing that reach outside it (a corner within a pixel of its
    # edge or beyond), which keeps holes and open boundaries covered at about half the cost.
    first = cross > 0
    for t in tri[first]:
        cv2.fillConvexPoly(image, t, 255, cv2.LINE_8, 4)
    rest = tri[~first]
    inner = cv2.erode(image, np.ones((3, 3), np.uint8))
    corner = (rest + 8) >> 4  # nearest pixel of each corner
    inside = inner[corner[..., 1], corner[..., 0]].all(axis=1)
    for t in rest[~inside]:
        cv2.fillConvexPoly(image, t, 255, cv2.LINE_8, 4)
    contours, _ = cv2.findContours(image, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise DegenerateInputError("the projected mesh covers no pixel; is it empty or flat?")
    contour = max(contours, key=cv2.contourArea)[:, 0, :].astype(np.float64)
    if len(contour) < 8:
        raise DegenerateInputError(
            f"the traced outline has {len(contour)} pixels; use a finer resolution"
        )
    # A light smoothing along the contour removes the pixel staircase.
    contour = gaussian_filter1d(contour, 1.0, axis=0, mode="wrap")
    return contour * resolution + lo


def _sweep_outline(points: np.ndarray, step: float) -> np.ndarray:
    """§3.1.1 min/max sweep: extreme first coordinates per step of the second; (P, 2)."""
    u, v = points[:, 0], points[:, 1]
    bins = np.floor((v - v.min()) / step).astype(np.int64)
    nb = int(bins.max()) + 1
    lo = np.full(nb, np.inf)
    hi = np.full(nb, -np.inf)
    np.minimum.at(lo, bins, u)
    np.maximum.at(hi, bins, u)
    ok = np.isfinite(lo)
    centre = v.min() + (np.arange(nb) + 0.5) * step
    right = np.stack([hi[ok], centre[ok]], 1)
    left = np.stack([lo[ok], centre[ok]], 1)[::-1]
    return np.concatenate([right, left])


def _canonical_order(outline: np.ndarray) -> np.ndarray:
    """Counter-clockwise in the view's coordinates, starting at the highest point."""
    x, y = outline[:, 0], outline[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    if area < 0:
        outline = outline[::-1]
    return np.roll(outline, -int(np.argmax(outline[:, 1])), axis=0)


def _even_spacing(outline: np.ndarray, spacing: float) -> np.ndarray:
    """Linear resampling of a closed polyline at (nearly) equal arc-length steps."""
    closed = np.concatenate([outline, outline[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(round(s[-1] / spacing)), 8)
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], 1)


def extract_profiles(
    vertices: Any,
    triangles: Any,
    landmarks: Mapping[str, Any] | None = None,
    views: Sequence[str] = ("side", "top", "front"),
    crop: bool | tuple[Any, Any] = True,
    *,
    method: str = "raster",
    resolution: float = 0.25,
    spacing: float | None = 0.5,
    remove_ears: bool = True,
    exclude: Any = None,
    crop_drop: float = 0.5,
    crop_slope: float = 15.0,
) -> dict[str, torch.Tensor] | list[dict[str, torch.Tensor]]:
    """Closed outlines of a pose-normalised head in the side, top and front views (§3.1.1).

    Args:
        vertices: (V, 3) float tensor, millimetres, head frame (x left, y up, z forward); or
            (B, V, 3) for several heads sharing ``triangles``.
        triangles: (F, 3) int64 vertex indices.
        landmarks: name → vertex index or name → (3,) position (one mapping, or a list of B
            mappings for batched input). Facial landmarks place the neck cut; ear landmarks
            (tragion, otobasion, ...) place the ear removal.
        views: which of ``"side"``, ``"top"``, ``"front"`` to extract.
        crop: True cuts the neck by the plane of :func:`neck_plane` when landmarks are given (no
            cut without landmarks); False keeps the whole mesh; an ``(origin (3,), normal (3,))``
            pair cuts by that plane, keeping the side the normal points to.
        method: ``"raster"`` (OpenCV fill and contour trace) or ``"sweep"`` (min/max sweep).
        resolution: pixel size (raster) or sweep step, millimetres.
        spacing: arc-length spacing of the returned points in millimetres (raster only; None keeps
            one point per contour pixel).
        remove_ears: press the ears onto the scalp (:func:`flatten_ears`, from ear landmarks)
            in the top and front views.
        exclude: optional vertex indices (or a boolean (V,) mask) left out of every view, e.g. a
            template's ear regions.
        crop_drop: the neck plane's drop (face sizes).
        crop_slope: the neck plane's slope (degrees).

    Returns:
        view → (P, 2) closed outline in the view's coordinates -- side (z, y), top (x, z), front
        (x, y) -- in millimetres in the head's own frame (not re-centred), counter-clockwise,
        starting at the point with the largest second coordinate, without repeating it at the end.
        A list of such dicts for batched input. Same dtype as ``vertices``.

    Example:
        >>> import trimesh
        >>> s = trimesh.creation.icosphere(subdivisions=4, radius=100.0)
        >>> out = extract_profiles(s.vertices, s.faces, views=("side",))
        >>> out["side"].shape[1]
        2
    """
    v = as_tensor(vertices, "vertices")
    if not v.is_floating_point():
        v = v.to(torch.get_default_dtype())
    if v.dim() not in (2, 3) or v.shape[-1] != 3:
        raise ShapeError(f"vertices: expected (V, 3) or (B, V, 3), got {tuple(v.shape)}")
    check_finite(v, "vertices")
    n_vertices = v.shape[-2]
    f_np = check_triangles(triangles, n_vertices, device="cpu").numpy()
    if len(f_np) == 0:
        raise MeshError("triangles: the mesh has no triangles")
    for view in views:
        _check_view(view)
    if method not in ("raster", "sweep"):
        raise ParameterError(f"method: expected 'raster' or 'sweep', got {method!r}")
    if not resolution > 0:
        raise ParameterError(f"resolution: expected a positive size in mm, got {resolution}")
    if spacing is not None and not spacing > 0:
        raise ParameterError(f"spacing: expected a positive length in mm or None, got {spacing}")
    excluded = np.zeros(0, dtype=np.int64)
    if exclude is not None:
        e = as_tensor(exclude, "exclude")
        if e.dtype == torch.bool:
            if e.shape != (n_vertices,):
                raise ShapeError(f"exclude: boolean mask must have shape ({n_vertices},)")
            e = torch.nonzero(e).reshape(-1)
        excluded = e.long().reshape(-1).numpy()

    batched = v.dim() == 3
    vb = v if batched else v.unsqueeze(0)
    if batched and landmarks is not None and not isinstance(landmarks, Mapping):
        marks_list = list(landmarks)
        if len(marks_list) != vb.shape[0]:
            raise ShapeError(
                f"landmarks: expected {vb.shape[0]} mappings for {vb.shape[0]} heads, got "
                f"{len(marks_list)}"
            )
    else:
        marks_list = [landmarks] * vb.shape[0]
    results = []
    for verts, marks in zip(vb, marks_list):
        results.append(
            _extract_one(
                verts.detach().cpu().double().numpy(),
                f_np,
                marks,
                tuple(views),
                crop,
                method,
                float(resolution),
                spacing,
                remove_ears,
                excluded,
                crop_drop,
                crop_slope,
                v.dtype,
            )
        )
    return results if batched else results[0]


def _extract_one(
    verts: np.ndarray,
    faces: np.ndarray,
    landmarks: Mapping[str, Any] | None,
    views: tuple[str, ...],
    crop: bool | tuple[Any, Any],
    method: str,
    resolution: float,
    spacing: float | None,
    remove_ears: bool,
    excluded: np.ndarray,
    crop_drop: float,
    crop_slope: float,
    dtype: torch.dtype,
) -> dict[str, torch.Tensor]:
    marks = landmark_positions(landmarks, verts)
    faces = _keep_faces(faces, excluded, len(verts))
    verts_no_ears = flatten_ears(verts, marks)[0] if remove_ears else verts

    plane = None
    if isinstance(crop, tuple):
        origin = as_tensor(crop[0], "crop[0]").double().reshape(-1).numpy()
        normal = as_tensor(crop[1], "crop[1]").double().reshape(-1).numpy()
        if origin.shape != (3,) or normal.shape != (3,) or not np.linalg.norm(normal) > 0:
            raise ShapeError("crop: expected (origin (3,), normal (3,)) with a non-zero normal")
        plane = (origin, normal / np.linalg.norm(normal))
    elif crop and any(not _is_ear(n) for n in marks):
        plane = neck_plane(marks, crop_drop, crop_slope)

    out: dict[str, torch.Tensor] = {}
    for view in views:
        vv = verts_no_ears if view in ("top", "front") else verts
        fv = faces
        if plane is not None:
            vv, fv = trimesh.intersections.slice_faces_plane(vv, fv, plane[1], plane[0])[:2]
        if len(fv) == 0:
            raise DegenerateInputError(f"{view} view: no triangle is left after cropping")
        pts = vv[:, list(VIEWS[view])]
        if method == "raster":
            outline = _raster_outline(pts, fv, resolution)
            if spacing is not None:
                outline = _even_spacing(outline, spacing)
        else:
            used = np.zeros(len(pts), dtype=bool)
            used[fv.reshape(-1)] = True
            outline = _sweep_outline(pts[used], resolution)
        out[view] = torch.from_numpy(np.ascontiguousarray(_canonical_order(outline))).to(dtype)
    return out
