"""Point-to-surface distance: the closest point on a triangle mesh to each query point.

Exact, not approximate. Per query point a KD-tree gives candidate triangles (the ``k`` whose
centroids are nearest); the answer is certified when even the nearest centroid left out could not
hold a closer point (``d_k − r_max > best`` with ``r_max`` the largest centroid-to-corner radius),
and the few uncertified points (outliers far from the surface, very uneven triangles) search a ball
of radius ``best + r_max`` instead, in chunks of bounded memory. Such far points cost the most
(about 1 ms each for a 20k-triangle head-sized mesh 1 m away, on one core). Point-triangle
distances are computed in torch with the Voronoi-region classification of Ericson, *Real-Time
Collision Detection* (2005) §5.1.5, so the distance and closest point are differentiable in both
the points and the vertices.

When libigl is installed (the ``test`` extra; ``pip install libigl``), ``method="auto"`` lets its
C++ AABB tree (``igl.point_mesh_squared_distance``) pick the triangles instead: it agrees with
the KD-tree search to ~1e-13 mm and is several times faster on the CPU (``benchmarks/geometry.py``).
Barycentrics, points and distances are then computed in torch as above, so the result and its
gradients are the same.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from torchcranio._checks import check_point_pair, check_shape
from torchcranio.errors import DependencyError, MeshError, ParameterError
from torchcranio.geometry._common import check_triangles

__all__ = ["SurfaceProjection", "point_to_surface", "closest_point_on_triangles"]

# Candidate triangles per point tried first; most points are certified with these.
_K_CANDIDATES = 8
# Point-triangle pairs evaluated at once.
_PAIR_BLOCK = 1 << 18


class SurfaceProjection(NamedTuple):
    """Closest points on a mesh. Shapes (B, P, ...) or, for unbatched inputs, (P, ...).

    distance: (B, P) Euclidean distance to the surface, millimetres.
    point: (B, P, 3) the closest point on the surface.
    triangle: (B, P) int64 index of the triangle holding it.
    barycentric: (B, P, 3) its barycentric coordinates in that triangle (sum to 1).
    """

    distance: torch.Tensor
    point: torch.Tensor
    triangle: torch.Tensor
    barycentric: torch.Tensor


def _safe_div(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    ok = den != 0
    return torch.where(ok, num / torch.where(ok, den, torch.ones_like(den)), torch.zeros_like(num))


def closest_point_on_triangles(
    points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor
) -> torch.Tensor:
    """Barycentric coordinates (…, 3) of the point of triangle ``abc`` closest to ``points``.

    All inputs (…, 3), paired elementwise. Follows the Voronoi-region tests of Ericson (2005)
    §5.1.5: vertex regions, then edge regions, then the face interior. Degenerate triangles give
    a point on one of their edges or corners.
    """
    for x, name in ((points, "points"), (a, "a"), (b, "b"), (c, "c")):
        check_shape(x, name, ["...", 3])
    ab, ac, ap = b - a, c - a, points - a
    bp, cp = points - b, points - c
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    one, zero = torch.ones_like(d1), torch.zeros_like(d1)

    # Face interior (the default), then override by region, the highest priority last.
    den = va + vb + vc
    v = _safe_div(vb, den)
    w = _safe_div(vc, den)
    u = 1.0 - v - w
    bary = torch.stack([u, v, w], -1)

    def put(mask: torch.Tensor, value: torch.Tensor) -> None:
        nonlocal bary
        bary = torch.where(mask.unsqueeze(-1), value, bary)

    # Edge bc.
    t = _safe_div(d4 - d3, (d4 - d3) + (d5 - d6))
    put((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), torch.stack([zero, 1 - t, t], -1))
    # Edge ac.
    t = _safe_div(d2, d2 - d6)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), torch.stack([1 - t, zero, t], -1))
    # Corner c.
    put((d6 >= 0) & (d5 <= d6), torch.stack([zero, zero, one], -1))
    # Edge ab.
    t = _safe_div(d1, d1 - d3)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), torch.stack([1 - t, t, zero], -1))
    # Corner b.
    put((d3 >= 0) & (d4 <= d3), torch.stack([zero, one, zero], -1))
    # Corner a.
    put((d1 <= 0) & (d2 <= 0), torch.stack([one, zero, zero], -1))
    return bary


def _pair_distances(
    q: np.ndarray, tri_xyz: np.ndarray, qi: np.ndarray, ti: np.ndarray
) -> np.ndarray:
    """Squared distances of pairs (query qi, triangle ti), in blocks, without gradients."""
    out = np.empty(len(qi))
    qt = torch.from_numpy(q)
    tt = torch.from_numpy(tri_xyz)
    for s in range(0, len(qi), _PAIR_BLOCK):
        qq = qt[torch.from_numpy(qi[s : s + _PAIR_BLOCK])]
        tr = tt[torch.from_numpy(ti[s : s + _PAIR_BLOCK])]
        bary = closest_point_on_triangles(qq, tr[:, 0], tr[:, 1], tr[:, 2])
        x = (bary.unsqueeze(-1) * tr).sum(1)
        out[s : s + _PAIR_BLOCK] = ((qq - x) ** 2).sum(-1).numpy()
    return out


def _best_per_query(qi: np.ndarray, ti: np.ndarray, d2: np.ndarray, n: int):
    order = np.lexsort((d2, qi))
    first = np.unique(qi[order], return_index=True)[1]
    pick = order[first]
    best_t = np.full(n, -1, dtype=np.int64)
    best_d2 = np.full(n, np.inf)
    best_t[qi[pick]] = ti[pick]
    best_d2[qi[pick]] = d2[pick]
    return best_t, best_d2


def _closest_triangles(q: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Index of the closest triangle (P,) for each query point; float64 numpy inputs."""
    tri_xyz = v[f]  # (F, 3, 3)
    centroid = tri_xyz.mean(1)
    radius = np.sqrt(((tri_xyz - centroid[:, None]) ** 2).sum(-1)).max(1)
    r_max = float(radius.max())
    tree = cKDTree(centroid)
    k = min(_K_CANDIDATES, len(f))
    dk, tk = tree.query(q, k=k, workers=-1)
    dk, tk = dk.reshape(len(q), k), tk.reshape(len(q), k)
    qi = np.repeat(np.arange(len(q)), k)
    ti = tk.reshape(-1)
    best_t, best_d2 = _best_per_query(qi, ti, _pair_distances(q, tri_xyz, qi, ti), len(q))
    best = np.sqrt(best_d2)
    # Triangles outside the k nearest centroids lie at least d_k − r_max away.
    todo = np.flatnonzero((dk[:, -1] - r_max < best) & (k < len(f)))
    if not len(todo):
        return best_t
    reach = best[todo] + r_max + 1e-12
    counts = tree.query_ball_point(q[todo], reach, workers=-1, return_length=True)
    # Points far from the surface see many triangles: take them in chunks of bounded size.
    chunk_id = np.cumsum(counts) // (4 * _PAIR_BLOCK)
    for c in np.unique(chunk_id):
        sel = todo[chunk_id == c]
        balls = tree.query_ball_point(q[sel], reach[chunk_id == c], workers=-1)
        n_in = np.fromiter((len(x) for x in balls), dtype=np.int64, count=len(sel))
        qi2 = np.repeat(sel, n_in)
        ti2 = np.fromiter((t for x in balls for t in x), dtype=np.int64, count=int(n_in.sum()))
        # Keep only triangles whose own bounding sphere could beat the current best.
        gap = np.linalg.norm(q[qi2] - centroid[ti2], axis=1) - radius[ti2]
        near = gap <= best[qi2] + 1e-12
        qi2, ti2 = qi2[near], ti2[near]
        t2, d22 = _best_per_query(qi2, ti2, _pair_distances(q, tri_xyz, qi2, ti2), len(q))
        better = d22[sel] < best_d2[sel]
        best_t[sel[better]] = t2[sel[better]]
    return best_t


def _have_igl() -> bool:
    try:
        import igl  # noqa: F401
    except ImportError:
        return False
    return True


def point_to_surface(
    points: Any, vertices: Any, triangles: Any, method: str = "auto"
) -> SurfaceProjection:
    """Find the closest point on a triangle mesh to each query point.

    With its distance, triangle and barycentric coordinates.

    Args:
        points: (P, 3) or (B, P, 3) float tensor, millimetres.
        vertices: (V, 3) or (B, V, 3) float tensor, millimetres; an unbatched side is shared.
        triangles: (F, 3) int64 vertex indices (F ≥ 1).
        method: how the closest triangle is found: "auto" (libigl when installed, else
            "kdtree"), "kdtree" (scipy KD-tree candidates + exact torch test) or "igl".

    Returns:
        :class:`SurfaceProjection` ``(distance, point, triangle, barycentric)``, batched if an
        input was. ``distance`` and ``point`` are differentiable in ``points`` and ``vertices``
        (the triangle and barycentric choice is held fixed, which gives the exact gradient
        almost everywhere).

    Example:
        >>> d, x, t, bc = point_to_surface(v, scan.vertices, scan.triangles)   # (V,) each
        >>> mean_error = d.mean()                                             # mm
    """
    if method not in ("auto", "kdtree", "igl"):
        raise ParameterError(f"method: expected 'auto', 'kdtree' or 'igl', got {method!r}")
    if method == "auto":
        method = "igl" if _have_igl() else "kdtree"
    elif method == "igl" and not _have_igl():
        raise DependencyError("method='igl' needs libigl (pip install libigl)")
    p, v, batched = check_point_pair(points, vertices, ("points", "vertices"), dims=(3,))
    f = check_triangles(triangles, v.shape[1], device=v.device)
    if f.shape[0] == 0:
        raise MeshError("triangles: expected at least one triangle, got none")
    bsz = p.shape[0]
    f_np = f.cpu().numpy()
    tri_ids = []
    for b in range(bsz):
        q_np = p[b].detach().cpu().double().numpy()
        v_np = v[b].detach().cpu().double().numpy()
        if method == "igl":
            import igl

            ids = np.asarray(igl.point_mesh_squared_distance(q_np, v_np, f_np)[1], np.int64)
        else:
            ids = _closest_triangles(q_np, v_np, f_np)
        tri_ids.append(torch.from_numpy(ids.reshape(-1)))
    tri = torch.stack(tri_ids).to(p.device)
    corners = f[tri]  # (B, P, 3)
    xyz = v.gather(1, corners.reshape(bsz, -1, 1).expand(-1, -1, 3)).reshape(bsz, -1, 3, 3)
    with torch.no_grad():
        bary = closest_point_on_triangles(p, xyz[..., 0, :], xyz[..., 1, :], xyz[..., 2, :])
    point = (bary.unsqueeze(-1) * xyz).sum(-2)
    dist = (p - point).norm(dim=-1)
    out = SurfaceProjection(dist, point, tri, bary)
    if not batched:
        out = SurfaceProjection(*(x[0] for x in out))
    return out
