"""The sparse systems of the fine stage (:mod:`torchcranio.registration.fine`).

Constraint rows (point-to-plane, point-to-point, the sliding hold, landmarks) assembled per
solve, both per vertex (V columns, the coordinates as right-hand sides: the preconditioner) and
over the 3V coordinates (the exact point-to-plane system), the preconditioned conjugate
gradients that solve the latter, and the mesh helpers the rows need (normals, boundaries).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import torch


def _kron3(m: sp.spmatrix) -> sp.csr_matrix:
    """(V, V) → (3V, 3V) acting on vertex-major flattened coordinates (x0, y0, z0, x1, …)."""
    return sp.kron(m, sp.eye(3), format="csr")


def _rows(
    vertex: np.ndarray, weight: np.ndarray, direction: np.ndarray, n_vertices: int
) -> sp.csr_matrix:
    """Rows Σ_m weight[k, m] · direction[k]ᵀ x_{vertex[k, m]}: (K, 3V).

    vertex: (K, m) vertex ids, weight: (K, m) (e.g. barycentric), direction: (K, 3).
    """
    k, m = vertex.shape
    cols = (3 * vertex[:, :, None] + np.arange(3)).reshape(k, -1)  # (K, 3m)
    vals = (weight[:, :, None] * direction[:, None, :]).reshape(k, -1)
    rows = np.repeat(np.arange(k), 3 * m)
    return sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(k, 3 * n_vertices))


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K, 3) spanning the plane orthogonal to each unit normal."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    return t1, np.cross(n, t1)


def _face_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) area-weighted face normals (twice the area long)."""
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(V, 3) unit, area-weighted vertex normals (numpy: called once per solve)."""
    fn = _face_cross(v, f)
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], fn)
    return _unit(out)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


class _Assembly:
    """Constraint rows of one solve.

    Always per vertex (V columns, the three coordinates as right-hand-side columns): the
    normal-projection rows, or for ``plane=True`` their isotropic bound (each row weighted as
    if it held all three coordinates), which is the preconditioner of the point-to-plane solve.
    With ``plane=True`` also the exact rows over the 3V coordinates.
    """

    def __init__(self, n_vertices: int, plane: bool) -> None:
        self.n, self.plane = n_vertices, plane
        self.clear()

    def clear(self) -> None:
        self._S: list[sp.csr_matrix] = []
        self._C: list[np.ndarray] = []
        self._W: list[np.ndarray] = []
        self._S3: list[sp.csr_matrix] = []
        self._C3: list[np.ndarray] = []
        self._W3: list[np.ndarray] = []

    @property
    def empty(self) -> bool:
        """Whether no row has been added since the last :meth:`clear`."""
        return not self._S

    def _add(self, S: sp.csr_matrix, C: np.ndarray, w: float) -> None:
        self._S.append(S)
        self._C.append(C)
        self._W.append(np.full(S.shape[0], float(w)))

    def _add3(self, S: sp.csr_matrix, C: np.ndarray, w: float) -> None:
        self._S3.append(S)
        self._C3.append(C)
        self._W3.append(np.full(S.shape[0], float(w)))

    def data(
        self,
        vertex: np.ndarray,
        weight: np.ndarray,
        now: np.ndarray,
        target: np.ndarray,
        normal: np.ndarray,
        w: float,
        mu: float,
    ) -> None:
        """Points Σ weight·x_vertex (now at ``now``) towards ``target`` along ``normal``.

        Plus ``mu`` of point-to-point. Without ``plane``, the plane is replaced by the target
        projected on it along the normal from the current point (a normal-projection step).
        """
        if vertex.shape[0] == 0:
            return
        rows = _blend(vertex, weight, self.n)
        if self.plane:
            self._add(rows, target, w * (1.0 + mu))
            self._add3(_rows(vertex, weight, normal, self.n), (normal * target).sum(1), w)
            if mu > 0:
                self._add3(_rows_xyz(vertex, weight, self.n), target.reshape(-1), w * mu)
            return
        along = ((target - now) * normal).sum(1, keepdims=True) * normal
        self._add(rows, now + along + mu * (target - now - along), w)

    def hold(
        self, vertex: np.ndarray, now: np.ndarray, held: np.ndarray, normal: np.ndarray, w: float
    ) -> None:
        """Tangential motion away from ``held`` costs ``w``; motion along the normal is free."""
        one = np.ones((vertex.size, 1))
        rows = _blend(vertex[:, None], one, self.n)
        if self.plane:
            self._add(rows, held[vertex], w)
            for t in _tangents(normal[vertex]):
                self._add3(_rows(vertex[:, None], one, t, self.n), (t * held[vertex]).sum(1), w)
            return
        goal = held + ((now - held) * normal).sum(1, keepdims=True) * normal
        self._add(rows, goal[vertex], w)

    def points(self, vertex: np.ndarray, target: np.ndarray, w: float) -> None:
        one = np.ones((vertex.size, 1))
        self._add(_blend(vertex[:, None], one, self.n), target, w)
        if self.plane:
            self._add3(_rows_xyz(vertex[:, None], one, self.n), target.reshape(-1), w)

    def build(self) -> tuple[sp.csr_matrix, torch.Tensor, torch.Tensor]:
        """Per-vertex rows (K, V), targets (K, 3), weights (K,)."""
        S = sp.vstack(self._S, format="csr")
        C = np.ascontiguousarray(np.concatenate(self._C))
        return S, torch.from_numpy(C), torch.from_numpy(np.concatenate(self._W))

    def build3(self) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
        """Rows over the 3V coordinates (K', 3V), targets (K',), weights (K',)."""
        return sp.vstack(self._S3, format="csr"), np.concatenate(self._C3), np.concatenate(self._W3)


def _pcg(
    A: sp.csr_matrix,
    b: np.ndarray,
    x: np.ndarray,
    precondition: Any,
    rtol: float,
    max_iter: int,
) -> tuple[np.ndarray, int]:
    """Preconditioned conjugate gradients for the SPD ``A x = b`` (3V,), from ``x``."""
    r = b - A @ x
    norm_b = max(float(np.linalg.norm(b)), 1e-300)
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    for k in range(max_iter):
        if float(np.linalg.norm(r)) <= rtol * norm_b:
            return x, k
        ap = A @ p
        step = rz / float(p @ ap)
        x = x + step * p
        r = r - step * ap
        z = precondition(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iter


def _blend(vertex: np.ndarray, weight: np.ndarray, n: int) -> sp.csr_matrix:
    """(K, V) rows Σ_m weight[k, m] e_{vertex[k, m]}."""
    k, m = vertex.shape
    rows = np.repeat(np.arange(k), m)
    return sp.csr_matrix((weight.ravel(), (rows, vertex.ravel())), shape=(k, n))


def _rows_xyz(vertex: np.ndarray, weight: np.ndarray, n: int) -> sp.csr_matrix:
    """(3K, 3V) rows blending each coordinate of vertex rows separately."""
    k, m = vertex.shape
    cols = (3 * vertex[:, None, :] + np.arange(3)[None, :, None]).reshape(3 * k, m)
    rows = np.repeat(np.arange(3 * k), m)
    vals = np.repeat(weight, 3, axis=0).ravel()
    return sp.csr_matrix((vals, (rows, cols.ravel())), shape=(3 * k, 3 * n))


def _boundary_vertices(triangles: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: vertices on a boundary edge (an edge of one triangle only)."""
    e = np.sort(
        np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), 1
    )
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    b = keys[counts == 1]
    out = np.zeros(n, bool)
    out[b // n] = True
    out[b % n] = True
    return out


def _on_boundary(bary: np.ndarray, tri: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """(K,) bool: closest points on a boundary vertex or edge of the template.

    One barycentric weight ~0 with the other corners on the boundary.
    """
    zero = bary < 1e-9
    inner = ~boundary[tri]
    # The point lies on the face spanned by its nonzero corners; it is on the boundary when
    # all of those are boundary vertices and it is not in the interior.
    return zero.any(1) & ~(inner & ~zero).any(1)


class SurfaceIndex:
    """Closest points on a triangle mesh, its search tree built once.

    The fine stage queries the fixed scan once per solve with the moving template; libigl's AABB
    tree (when installed) is built here once instead of on every query. The barycentric
    coordinates are those of libigl's closest point in its triangle. Without libigl each query
    goes through :func:`~torchcranio.geometry.point_to_surface` (the same closest points).

    Args:
        vertices: (N, 3) float64 numpy, the mesh's vertices.
        triangles: (F, 3) int64 numpy.
    """

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray) -> None:
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.triangles = np.ascontiguousarray(triangles, dtype=np.int64)
        self._tree: Any = None
        try:
            import igl
        except ImportError:
            return
        self._tree = igl.AABB()
        self._tree.init(self.vertices, self.triangles)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closest points on the mesh of ``points`` (P, 3).

        Returns:
            distance (P,), closest point (P, 3), triangle (P,) and barycentric (P, 3), numpy.
        """
        q = np.ascontiguousarray(points, dtype=np.float64)
        if self._tree is None:
            from torchcranio.geometry import point_to_surface

            mesh = torch.from_numpy(self.vertices), torch.from_numpy(self.triangles)
            proj = point_to_surface(torch.from_numpy(q), *mesh)
            return (
                proj.distance.numpy(),
                proj.point.numpy(),
                proj.triangle.numpy(),
                proj.barycentric.numpy(),
            )
        _, tri, point = self._tree.squared_distance(self.vertices, self.triangles, q)
        tri = np.asarray(tri, np.int64)
        point = np.asarray(point, np.float64)
        bary = _barycentric(point, self.vertices[self.triangles[tri]])
        return np.linalg.norm(q - point, axis=1), point, tri, bary


def _barycentric(point: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (P, 3) of points (P, 3) lying on triangles (P, 3, 3).

    Clipped to [0, 1] and renormalised (the points lie on the triangles up to rounding); a
    degenerate triangle gives its nearest corner.
    """
    a = corners[:, 0]
    e0, e1, e2 = corners[:, 1] - a, corners[:, 2] - a, point - a
    d00, d01, d11 = (e0 * e0).sum(1), (e0 * e1).sum(1), (e1 * e1).sum(1)
    d20, d21 = (e2 * e0).sum(1), (e2 * e1).sum(1)
    den = d00 * d11 - d01 * d01
    ok = den > 1e-300
    safe = np.where(ok, den, 1.0)
    v = np.where(ok, (d11 * d20 - d01 * d21) / safe, 0.0)
    w = np.where(ok, (d00 * d21 - d01 * d20) / safe, 0.0)
    bary = np.clip(np.stack([1.0 - v - w, v, w], 1), 0.0, 1.0)
    bary /= np.maximum(bary.sum(1, keepdims=True), 1e-300)
    bad = ~ok
    if bad.any():  # degenerate: the nearest corner
        dist = np.linalg.norm(corners[bad] - point[bad, None], axis=2)
        bary[bad] = np.eye(3)[dist.argmin(1)]
    return bary
