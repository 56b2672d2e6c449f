"""Mirror-symmetric geodesic spheres: the parameter domain of the procedural head.

A class-I geodesic sphere of frequency ``n`` (every icosahedron face cut into ``n²`` triangles,
``10 n² + 2`` vertices) built from an icosahedron whose coordinate planes are mirror planes, so
that the plane x = 0 maps the vertex set and the triangle set onto themselves. The mirror pairing
is found once by nearest-neighbour matching and then imposed exactly.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, cKDTree

__all__ = ["geodesic_sphere", "mirror_pairs", "symmetrise_exactly"]


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    g = (1.0 + 5.0**0.5) / 2.0
    v = []
    for a in (-1.0, 1.0):
        for b in (-g, g):
            v += [(0.0, a, b), (a, b, 0.0), (b, 0.0, a)]
    verts = np.array(v) / np.sqrt(1.0 + g * g)
    faces = ConvexHull(verts).simplices
    # Outward orientation: the normal of each face points away from the origin.
    n = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    flip = (n * verts[faces].mean(1)).sum(1) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces


def geodesic_sphere(frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit geodesic sphere of the given frequency.

    Returns:
        vertices: (10 n² + 2, 3) float64 unit vectors.
        triangles: (20 n², 3) int64, counter-clockwise seen from outside.
    """
    n = int(frequency)
    base_v, base_f = _icosahedron()
    # Barycentric lattice of one face: integer (i, j) with i + j <= n, k = n - i - j.
    ij = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    index = {p: t for t, p in enumerate(ij)}
    lat = np.array(ij, dtype=np.float64)
    w = np.stack([n - lat[:, 0] - lat[:, 1], lat[:, 0], lat[:, 1]], 1) / n  # (P, 3)
    tri = []
    for i in range(n):
        for j in range(n - i):
            a, b, c = index[(i, j)], index[(i + 1, j)], index[(i, j + 1)]
            tri.append((a, b, c))
            if i + j < n - 1:
                tri.append((b, index[(i + 1, j + 1)], c))
    tri = np.array(tri, dtype=np.int64)
    pts = np.einsum("pk,fkd->fpd", w, base_v[base_f]).reshape(-1, 3)
    faces = (tri[None] + (np.arange(len(base_f)) * len(ij))[:, None, None]).reshape(-1, 3)
    # Merge the copies of edge and corner points shared by neighbouring faces.
    pairs = cKDTree(pts).query_pairs(1e-9 + 0.25 / (n * 10.0), output_type="ndarray")
    graph = coo_matrix(
        (np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(pts), len(pts))
    )
    _, label = connected_components(graph, directed=False)
    _, first = np.unique(label, return_index=True)
    verts = pts[first]
    verts /= np.linalg.norm(verts, axis=1, keepdims=True)
    faces = label[faces]
    # The lattice triangles inherit the base faces' outward orientation.
    nrm = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    flip = (nrm * verts[faces].mean(1)).sum(1) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces.astype(np.int64)


def mirror_pairs(points: np.ndarray, tol: float = 1e-6) -> np.ndarray:
    """(V,) permutation pairing each point with its reflection in x = 0 (raises if none)."""
    d, sym = cKDTree(points).query(points * np.array([-1.0, 1.0, 1.0]))
    if float(d.max()) > tol:
        raise RuntimeError(f"point set is not mirror-symmetric (worst mismatch {d.max():.3g})")
    return sym.astype(np.int64)


def symmetrise_exactly(points: np.ndarray, sym: np.ndarray) -> np.ndarray:
    """Copy of ``points`` made exactly mirror-symmetric.

    Right points are the exact mirror of their left partners and self-symmetric points lie exactly
    on x = 0.
    """
    out = points.copy()
    idx = np.arange(len(points))
    self_ = sym == idx
    left = (points[:, 0] > 0) & ~self_
    out[self_, 0] = 0.0
    out[sym[left]] = out[left] * np.array([-1.0, 1.0, 1.0])
    return out
