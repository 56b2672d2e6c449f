"""Quality measures of a dense correspondence: how well a registered template sits on its scan.

Thesis §4.6 and §5.3.1 measure registrations with the nearest-point error (NPE: the distance from
each deformed-template vertex to the scan, averaged over vertices), the landmark error and the
symmetry contour error (SCE: how far the template's sagittal contour has slid off the scan's). On
synthetic data the true correspondence is known, so the error itself can be measured: every scan
point was sampled from triangle ``source_triangle`` at barycentric coordinates
``source_barycentric`` of the subject mesh, which shares the template's topology. The registered
template evaluated at those same surface coordinates should land on that scan point; the distance
between the two is the true correspondence error, and its component in the surface's tangent
plane is the tangential sliding the thesis' SA-CPD sets out to remove.

All distances are in the units of the inputs (millimetres).
"""

from __future__ import annotations

from typing import Any

import torch

from torchcranio._checks import (
    as_tensor,
    check_indices,
    check_point_set,
    check_points,
    check_shape,
    check_triangles,
)
from torchcranio.errors import ParameterError, ShapeError

__all__ = [
    "nearest_point_error",
    "landmark_error",
    "symmetry_contour",
    "symmetry_contour_error",
    "surface_points",
    "true_correspondence_error",
    "tangential_error",
]

_REDUCTIONS = ("none", "mean", "median")


def _reduce(d: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return d
    if d.shape[-1] == 0:
        return d.new_full(d.shape[:-1], float("nan"))
    if reduction == "mean":
        return d.mean(-1)
    return d.median(-1).values


def _check_reduction(reduction: str) -> None:
    if reduction not in _REDUCTIONS:
        raise ParameterError(f"reduction: expected one of {_REDUCTIONS}, got {reduction!r}")


def nearest_point_error(
    vertices: Any,
    target: Any,
    target_triangles: Any = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Nearest-point error (NPE) from a registered template to its scan (thesis §4.6.3, §5.3.1).

    Each vertex's distance to the scan: to the nearest point of the scan's surface when
    ``target_triangles`` is given, otherwise to the nearest scan point.

    Args:
        vertices: (V, 3) or (B, V, 3) float tensor, millimetres, the registered template.
        target: (N, 3) or (B, N, 3) float tensor, millimetres, the scan (same batch as vertices).
        target_triangles: optional (F, 3) int64 triangles of the scan (shared by the batch).
        reduction: "mean" (the thesis' NPE), "median" or "none" (per-vertex distances).

    Returns:
        () or (B,) for "mean"/"median"; (V,) or (B, V) for "none".

    Example:
        >>> npe = nearest_point_error(pop.vertices[0], scan.vertices, scan.triangles)
    """
    from torchcranio.geometry import nearest_neighbours, point_to_surface

    _check_reduction(reduction)
    v, batched = check_points(vertices, "vertices", dims=(3,))
    x, _ = check_points(target, "target", dims=(3,), dtype=v.dtype)
    if x.shape[0] not in (1, v.shape[0]):
        raise ShapeError(
            f"target: expected a batch of 1 or {v.shape[0]} scans, got shape {tuple(x.shape)}"
        )
    rows = []
    for b in range(v.shape[0]):
        xb = x[b if x.shape[0] > 1 else 0]
        if target_triangles is None:
            dist = nearest_neighbours(v[b], xb)[0]
        else:
            f = check_triangles(target_triangles, xb.shape[0], "target_triangles", device=xb.device)
            dist = point_to_surface(v[b], xb, f)[0]
        rows.append(dist)
    out = _reduce(torch.stack(rows), reduction)
    return out if batched else out[0]


def landmark_error(
    vertices: Any,
    landmark_ids: Any,
    landmarks: Any,
    reduction: str = "none",
) -> torch.Tensor:
    """Distance from the template's landmark vertices to the scan's landmark positions.

    Args:
        vertices: (V, 3) or (B, V, 3) float tensor, millimetres, the registered template.
        landmark_ids: (L,) int64 template vertex indices of the landmarks.
        landmarks: (L, 3) or (B, L, 3) float tensor, millimetres, the same landmarks on the scan,
            matched by order.
        reduction: "none" (per landmark), "mean" or "median".

    Returns:
        (L,) or (B, L) for "none"; () or (B,) otherwise.
    """
    _check_reduction(reduction)
    v, batched = check_points(vertices, "vertices", dims=(3,))
    ids = check_indices(landmark_ids, v.shape[1], "landmark_ids")
    lm, _ = check_points(landmarks, "landmarks", dims=(3,), dtype=v.dtype)
    if lm.shape[1] != ids.numel() or lm.shape[0] not in (1, v.shape[0]):
        raise ShapeError(
            f"landmarks: expected ({ids.numel()}, 3) or ({v.shape[0]}, {ids.numel()}, 3), "
            f"got {tuple(lm.shape)}"
        )
    out = _reduce((v[:, ids] - lm).norm(dim=-1), reduction)
    return out if batched else out[0]


def symmetry_contour(
    vertices: Any, triangles: Any, reference: Any = None, samples_per_segment: int = 8
) -> torch.Tensor:
    """Points densely sampled along a mesh's sagittal symmetry contour.

    The contour is the section of the ``reference`` mesh (symmetric about x = 0, e.g. the
    template) by the plane x = 0: in every triangle it crosses, a segment sampled at
    ``samples_per_segment`` points (end points included). The samples are then placed on
    ``vertices``, a mesh of the same topology, at the same triangle and barycentric
    coordinates: for a synthetic subject this is where the template's contour truly lies on it.
    A nearest-point distance to the result measures how far a point lies *off* the contour, not
    how far it has moved along it.

    Args:
        vertices: (V, 3) float tensor, millimetres, the mesh to sample on.
        triangles: (F, 3) int64 triangles.
        reference: optional (V, 3) mesh whose x = 0 section defines the contour; default
            ``vertices``.
        samples_per_segment: points per crossed triangle, at least 2.

    Returns:
        (K, 3) tensor of contour points.
    """
    v = check_point_set(vertices, "vertices", dims=(3,))
    ref = v
    if reference is not None:
        ref, rb = check_points(reference, "reference", dims=(3,), dtype=v.dtype)
        if rb or ref.shape[1] != v.shape[0]:
            raise ShapeError(f"reference: expected ({v.shape[0]}, 3), got {tuple(ref.shape)}")
        ref = ref[0]
    f = check_triangles(triangles, v.shape[0], device=v.device)
    if samples_per_segment < 2:
        raise ParameterError(f"samples_per_segment: expected at least 2, got {samples_per_segment}")
    x = ref[:, 0][f]  # (F, 3) signed distance of each corner to the plane
    crossing = (x.amin(1) <= 0) & (x.amax(1) >= 0) & (x.abs().amax(1) > 0)
    f_ids = crossing.nonzero()[:, 0]
    x = x[f_ids]
    eye = torch.eye(3, dtype=v.dtype)
    ends = []  # per edge (a, b): barycentric point where x = 0, or NaN when the edge misses it
    for a, b in ((0, 1), (1, 2), (2, 0)):
        xa, xb = x[:, a], x[:, b]
        hits = (xa * xb <= 0) & (xa != xb)
        t = torch.where(hits, xa / torch.where(hits, xa - xb, torch.ones_like(xa)), 0.0)
        p = (1 - t)[:, None] * eye[a] + t[:, None] * eye[b]
        ends.append(torch.where(hits[:, None], p, torch.full_like(p, float("nan"))))
    ends_t = torch.stack(ends, 1)  # (F', 3 edges, 3 barycentric)
    # The section's end points are the two hits furthest apart (a corner on the plane is hit
    # twice, by both of its edges).
    gap = (ends_t[:, :, None] - ends_t[:, None]).norm(dim=-1).nan_to_num(-1.0)
    best = gap.flatten(1).argmax(1)
    keep = gap.flatten(1).amax(1) > 1e-12
    i, j = best // 3, best % 3
    rows = torch.arange(ends_t.shape[0])
    b0, b1 = ends_t[rows, i][keep], ends_t[rows, j][keep]
    s = torch.linspace(0.0, 1.0, samples_per_segment, dtype=v.dtype).view(1, -1, 1)
    bary = (b0[:, None] + s * (b1 - b0)[:, None]).reshape(-1, 3)
    tri = f_ids[keep].repeat_interleave(samples_per_segment)
    corners = v[f[tri]]
    return (bary.unsqueeze(-1) * corners).sum(1)


def symmetry_contour_error(
    vertices: Any,
    contour_ids: Any,
    contour: Any,
    reduction: str = "mean",
) -> torch.Tensor:
    """Symmetry contour error (SCE, thesis §5.3.1): how far the template's contour slid off.

    The distance from each of the registered template's contour vertices to the nearest point
    of the reference contour on the scan. The thesis takes that reference from a piecewise
    registration of the scan to its reflection; on synthetic data it is the subject's own
    contour (see :func:`symmetry_contour`).

    Args:
        vertices: (V, 3) float tensor, millimetres, the registered template.
        contour_ids: (C,) int64 indices of the template's self-symmetric vertices.
        contour: (K, 3) float tensor, millimetres, points on the reference contour.
        reduction: "mean", "median" or "none" (per contour vertex).

    Returns:
        () for "mean"/"median", (C,) for "none".
    """
    from torchcranio.geometry import nearest_neighbours

    _check_reduction(reduction)
    v = check_point_set(vertices, "vertices", dims=(3,))
    ids = check_indices(contour_ids, v.shape[0], "contour_ids")
    c, _ = check_points(contour, "contour", dims=(3,), dtype=v.dtype)
    dist = nearest_neighbours(v[ids], c[0])[0]
    return _reduce(dist, reduction)


def _surface_ground_truth(
    n_vertices: int, n_triangles: int, n_points: int, source_triangle: Any, source_barycentric: Any
) -> tuple[torch.Tensor, torch.Tensor]:
    tri = as_tensor(source_triangle, "source_triangle")
    bary = as_tensor(source_barycentric, "source_barycentric")
    if tri.is_floating_point() or tri.shape != (n_points,):
        raise ShapeError(
            f"source_triangle: expected ({n_points},) integer triangle indices (-1 for points "
            f"with no source), got {tuple(tri.shape)} {tri.dtype}"
        )
    check_shape(bary, "source_barycentric", ["P", 3], dims={"P": n_points})
    tri = tri.long()
    if tri.numel() and int(tri.max()) >= n_triangles:
        raise ParameterError(
            f"source_triangle: indices must be below the template's {n_triangles} triangles, "
            f"got {int(tri.max())}"
        )
    return tri, bary


def surface_points(
    vertices: Any, triangles: Any, source_triangle: Any, source_barycentric: Any
) -> torch.Tensor:
    """Points of a mesh given by triangle index and barycentric coordinates.

    Args:
        vertices: (V, 3) float tensor, millimetres.
        triangles: (F, 3) int64 triangles.
        source_triangle: (P,) int64 triangle indices (entries < 0 give NaN rows).
        source_barycentric: (P, 3) float barycentric coordinates.

    Returns:
        (P, 3) tensor.
    """
    v = check_point_set(vertices, "vertices", dims=(3,))
    f = check_triangles(triangles, v.shape[0], device=v.device)
    tri, bary = _surface_ground_truth(
        v.shape[0],
        f.shape[0],
        int(as_tensor(source_triangle, "source_triangle").numel()),
        source_triangle,
        source_barycentric,
    )
    ok = tri >= 0
    corners = v[f[tri.clamp_min(0)]]  # (P, 3 corners, 3)
    pts = (bary.to(v.dtype).unsqueeze(-1) * corners).sum(1)
    return torch.where(ok.unsqueeze(-1), pts, torch.full_like(pts, float("nan")))


def _correspondence_vectors(
    vertices: Any, triangles: Any, scan_points: Any, source_triangle: Any, source_barycentric: Any
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Error vectors (P', 3) at the scan points that have a source, their triangles and the mesh."""
    v = check_point_set(vertices, "vertices", dims=(3,))
    x, _ = check_points(scan_points, "scan_points", dims=(3,), dtype=v.dtype)
    x = x[0]
    pts = surface_points(v, triangles, source_triangle, source_barycentric)
    tri = as_tensor(source_triangle, "source_triangle").long()
    if pts.shape[0] != x.shape[0]:
        raise ShapeError(
            f"source_triangle: expected one entry per scan point ({x.shape[0]}), got {pts.shape[0]}"
        )
    ok = tri >= 0
    return pts[ok] - x[ok], tri[ok], v


def true_correspondence_error(
    vertices: Any,
    triangles: Any,
    scan_points: Any,
    source_triangle: Any,
    source_barycentric: Any,
    reduction: str = "none",
) -> torch.Tensor:
    """True correspondence error of a registration to a synthetic scan.

    For every scan point with a known source (``source_triangle >= 0``; outliers carry -1), the
    registered template is evaluated at the same surface coordinates and compared with the scan
    point. Noise on the scan points is part of the measured error.

    Args:
        vertices: (V, 3) float tensor, millimetres, the registered template (scan frame).
        triangles: (F, 3) int64 triangles of the template.
        scan_points: (P, 3) float tensor, millimetres, the scan's points.
        source_triangle: (P,) int64 template triangle each scan point was sampled from, or -1.
        source_barycentric: (P, 3) barycentric coordinates in that triangle.
        reduction: "none" (per scan point with a source), "mean" or "median".

    Returns:
        (P',) distances over the P' scan points with a source, or their mean / median.

    Example:
        >>> err = true_correspondence_error(pop.vertices[0], tpl.triangles, scan.vertices,
        ...                                 scan.source_triangle, scan.source_barycentric)
    """
    _check_reduction(reduction)
    e, _, _ = _correspondence_vectors(
        vertices, triangles, scan_points, source_triangle, source_barycentric
    )
    return _reduce(e.norm(dim=-1), reduction)


def tangential_error(
    vertices: Any,
    triangles: Any,
    scan_points: Any,
    source_triangle: Any,
    source_barycentric: Any,
    normals: Any = None,
    reduction: str = "none",
) -> torch.Tensor:
    """Tangential part (sliding) of the true correspondence error.

    The error vector of :func:`true_correspondence_error` with its component along the surface
    normal removed: what is left is the motion *along* the surface that shape-only measures such
    as the nearest-point error cannot see (thesis §5.3.1).

    Args:
        vertices: as in :func:`true_correspondence_error`.
        triangles: as in :func:`true_correspondence_error`.
        scan_points: as in :func:`true_correspondence_error`.
        source_triangle: as in :func:`true_correspondence_error`.
        source_barycentric: as in :func:`true_correspondence_error`.
        normals: optional (P, 3) unit normals at the scan points (e.g. the scan's vertex
            normals); by default the normals of the registered template's source triangles.
        reduction: "none", "mean" or "median".

    Returns:
        (P',) tangential distances, or their mean / median.
    """
    _check_reduction(reduction)
    e, tri, v = _correspondence_vectors(
        vertices, triangles, scan_points, source_triangle, source_barycentric
    )
    if normals is None:
        f = as_tensor(triangles, "triangles").long()[tri]
        n = torch.linalg.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]], dim=-1)
    else:
        n_all = as_tensor(normals, "normals", dtype=e.dtype)
        ok = as_tensor(source_triangle, "source_triangle").long() >= 0
        check_shape(n_all, "normals", ["P", 3], dims={"P": ok.numel()})
        n = n_all[ok]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(n.dtype).tiny)
    tangential = e - (e * n).sum(-1, keepdim=True) * n
    return _reduce(tangential.norm(dim=-1), reduction)
