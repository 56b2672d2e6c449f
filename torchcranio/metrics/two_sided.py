"""Two-sided accuracy of a registration: template → scan and scan → template.

The nearest-point error (thesis §4.6.3) measures the template → scan direction only: it is small
for a template that lies on the scan while stopping short of the nose tip or sliding off a rim,
because every template vertex still finds scan surface nearby. The other direction, each scan
point to the registered surface, exposes what the template failed to reach. Scan points that the
template was never meant to cover are left out: those whose closest point on the registered
surface lies on the surface's boundary (the scan extends beyond the template, e.g. shoulders
under a neck cut) or on a part of the template that the scan does not support (``observed``).

Distances are found with :func:`torchcranio.geometry.point_to_surface`, which works through a
KD-tree (or libigl's AABB tree) in bounded chunks: no scan × template matrix is formed.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_points, check_shape, check_triangles
from torchcranio.errors import ShapeError

__all__ = [
    "ScanToSurfaceError",
    "scan_to_surface_error",
    "two_sided_error",
    "boundary_vertices",
    "boundary_edges",
]

# A barycentric coordinate below this puts the closest point on the opposite edge (or corner).
_ON_EDGE = 1e-9


class ScanToSurfaceError(NamedTuple):
    """Result of :func:`scan_to_surface_error`.

    Attributes:
        distance: (N,) distance of each scan point to the registered surface, millimetres.
        counted: (N,) bool, the points whose closest point lies inside the observed surface
            (False: on the boundary or on an unobserved part, left out of any summary).
        triangle: (N,) int64, the registered triangle holding the closest point.
        barycentric: (N, 3) its barycentric coordinates.
    """

    distance: torch.Tensor
    counted: torch.Tensor
    triangle: torch.Tensor
    barycentric: torch.Tensor


def _check_triangles(triangles: Any, n: int, name: str) -> torch.Tensor:
    f = check_triangles(triangles, n, name)
    if f.shape[0] == 0:  # a surface is needed to measure distances to
        raise ShapeError(f"{name}: expected at least one triangle")
    return f


def boundary_edges(triangles: torch.Tensor) -> torch.Tensor:
    """(F, 3) bool: edge k of triangle f (the edge opposite corner k) has no other triangle."""
    f = triangles.long()
    # Edge opposite corner k joins corners k+1 and k+2.
    a = torch.stack([f[:, 1], f[:, 2], f[:, 0]], 1)
    b = torch.stack([f[:, 2], f[:, 0], f[:, 1]], 1)
    lo, hi = torch.minimum(a, b).reshape(-1), torch.maximum(a, b).reshape(-1)
    key = lo * (int(f.max()) + 1) + hi
    _, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    return (counts[inverse] == 1).reshape(-1, 3)


def boundary_vertices(triangles: torch.Tensor, n_vertices: int) -> torch.Tensor:
    """(V,) bool: the vertices on a boundary edge."""
    f = triangles.long()
    edge = boundary_edges(f)
    out = torch.zeros(n_vertices, dtype=torch.bool)
    for k in range(3):  # the edge opposite corner k holds corners k+1 and k+2
        out[f[edge[:, k], (k + 1) % 3]] = True
        out[f[edge[:, k], (k + 2) % 3]] = True
    return out


def scan_to_surface_error(
    scan_points: Any,
    vertices: Any,
    triangles: Any,
    observed: Any = None,
    ignore_boundary: bool = True,
) -> ScanToSurfaceError:
    """Distance of each scan point to a registered template surface.

    Args:
        scan_points: (N, 3) float tensor, millimetres, the scan.
        vertices: (V, 3) float tensor, millimetres, the registered template.
        triangles: (F, 3) int64 template triangles.
        observed: optional (V,) bool, the template vertices the scan supports; a scan point
            whose closest point lies on a triangle with an unobserved corner is not counted.
        ignore_boundary: leave out scan points whose closest point lies on a boundary edge or
            boundary vertex of the template (the scan goes on where the template stops).

    Returns:
        :class:`ScanToSurfaceError` ``(distance, counted, triangle, barycentric)``.

    Example:
        >>> err = scan_to_surface_error(scan.vertices, v, f)  # the scan against the template
        >>> err.distance.shape, bool(err.counted.any())
        (torch.Size([3403]), True)
        >>> round(float(err.distance[err.counted].quantile(0.95)), 1)
        7.0
    """
    from torchcranio.geometry import point_to_surface

    x, xb = check_points(scan_points, "scan_points", dims=(3,))
    v, vb = check_points(vertices, "vertices", dims=(3,))
    if xb or vb:
        raise ShapeError("scan_to_surface_error: expected one scan (N, 3) and one mesh (V, 3)")
    x, v = x[0], v[0]
    f = _check_triangles(triangles, v.shape[0], "triangles")
    proj = point_to_surface(x, v.to(x.dtype), f)
    tri, bary = proj.triangle, proj.barycentric
    counted = torch.ones(x.shape[0], dtype=torch.bool)
    if ignore_boundary:
        on_edge = bary < _ON_EDGE  # (N, 3): on the edge opposite corner k
        counted &= ~(on_edge & boundary_edges(f)[tri]).any(1)
        # On a corner (two zero coordinates): that corner's boundary status decides.
        corner = on_edge.sum(1) >= 2
        if bool(corner.any()):
            bv = boundary_vertices(f, v.shape[0])
            which = f[tri[corner], bary[corner].argmax(1)]
            counted[corner] &= ~bv[which]
    if observed is not None:
        obs = as_tensor(observed, "observed")
        if obs.dtype != torch.bool or obs.shape != (v.shape[0],):
            raise ShapeError(
                f"observed: expected a ({v.shape[0]},) bool mask, got {tuple(obs.shape)} "
                f"{obs.dtype}"
            )
        counted &= obs[f[tri]].all(1)
    return ScanToSurfaceError(proj.distance.detach(), counted, tri, bary)


def _summary(d: torch.Tensor) -> dict[str, float]:
    d = d.detach().double()
    if d.numel() == 0:
        nan = float("nan")
        return {"mean": nan, "median": nan, "p95": nan, "count": 0.0}
    return {
        "mean": float(d.mean()),
        "median": float(d.median()),
        "p95": float(torch.quantile(d, 0.95)),
        "count": float(d.numel()),
    }


def two_sided_error(
    scan_points: Any,
    vertices: Any,
    triangles: Any,
    scan_triangles: Any = None,
    observed: Any = None,
    regions: Mapping[str, Any] | None = None,
    template_to_scan: Any = None,
) -> dict[str, Any]:
    """Both directions of the surface error of a registration, summarised.

    Args:
        scan_points: (N, 3) float tensor, millimetres, the scan.
        vertices: (V, 3) float tensor, millimetres, the registered template.
        triangles: (F, 3) int64 template triangles.
        scan_triangles: optional (F', 3) int64 scan triangles (template → scan then measures to
            the scan's surface, else to its points).
        observed: optional (V,) bool, the supported template vertices; unsupported vertices are
            left out of template → scan, and scan points that fall on them out of scan →
            template.
        regions: optional template region name → (R,) vertex ids; each scan point belongs to
            the region of the template vertex nearest to its closest point (largest
            barycentric coordinate).
        template_to_scan: optional (V,) distances of the vertices to the scan, when the caller
            has them already (:func:`~torchcranio.metrics.correspondence.nearest_point_error`
            with ``reduction="none"``); None measures them.

    Returns:
        ``{"template_to_scan": s, "scan_to_template": s, "regions": {name: {"template_to_scan":
        s, "scan_to_template": s}}}`` where each ``s`` is ``{"mean", "median", "p95", "count"}``
        (millimetres; NaN when nothing is counted). ``"regions"`` is empty without regions.

    Example:
        >>> e = two_sided_error(scan.vertices, v, f, scan.triangles)
        >>> sorted(e), round(e["scan_to_template"]["p95"], 1)
        (['regions', 'scan_to_template', 'template_to_scan'], 7.0)
    """
    from torchcranio.metrics.correspondence import nearest_point_error

    s2t = scan_to_surface_error(scan_points, vertices, triangles, observed)
    v = as_tensor(vertices, "vertices")
    f = as_tensor(triangles, "triangles").long()
    x = as_tensor(scan_points, "scan_points")
    if template_to_scan is None:
        t2s = nearest_point_error(v.to(x.dtype), x, scan_triangles, reduction="none")
    else:
        t2s = as_tensor(template_to_scan, "template_to_scan")
        check_shape(t2s, "template_to_scan", ["V"], dims={"V": v.shape[0]})
    keep = torch.ones(v.shape[0], dtype=torch.bool)
    if observed is not None:
        keep = as_tensor(observed, "observed").bool()
    out: dict[str, Any] = {
        "template_to_scan": _summary(t2s[keep]),
        "scan_to_template": _summary(s2t.distance[s2t.counted]),
        "regions": {},
    }
    if regions:
        nearest = f[s2t.triangle, s2t.barycentric.argmax(1)]  # (N,) template vertex
        for name, ids in regions.items():
            member = torch.zeros(v.shape[0], dtype=torch.bool)
            member[as_tensor(ids, f"regions[{name!r}]").long()] = True
            out["regions"][name] = {
                "template_to_scan": _summary(t2s[member & keep]),
                "scan_to_template": _summary(s2t.distance[s2t.counted & member[nearest]]),
            }
    return out
