"""Discrete Laplace-Beltrami operators and mass matrices of triangle meshes.

The cotangent Laplacian is the linear-FEM discretisation of the Laplace-Beltrami operator
(Pinkall & Polthier 1993; Meyer, Desbrun, Schröder & Barr 2003), used by the thesis for LB mesh
editing and LB-regularised projection (§2.6.4, §4.3.3 eq. 4.4, §5.2.4). Sign and scaling follow
libigl's ``cotmatrix`` / ``massmatrix`` so results can be checked against it: ``L`` is symmetric,
negative semi-definite, with ``L_ij = (cot α_ij + cot β_ij) / 2`` off the diagonal and rows that sum
to zero. All matrices are returned as coalesced ``torch`` sparse COO tensors of shape (V, V) in the
dtype of the vertices; values stay differentiable with respect to the vertices.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from torchcranio.errors import MeshError, ParameterError
from torchcranio.geometry._common import check_triangles, check_vertices

__all__ = [
    "cotangent_laplacian",
    "mass_matrix",
    "vertex_mass",
    "uniform_laplacian",
    "edges",
    "triangle_areas",
]


def _corner_geometry(v: torch.Tensor, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Squared edge lengths opposite each corner (F, 3) and twice the triangle areas (F,)."""
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # Edge k is the one opposite corner k.
    e = torch.stack([p2 - p1, p0 - p2, p1 - p0], dim=1)
    sq = (e * e).sum(-1)
    double_area = torch.linalg.cross(e[:, 1], e[:, 2], dim=-1).norm(dim=-1)
    return sq, double_area


def _cotangents(sq: torch.Tensor, double_area: torch.Tensor) -> torch.Tensor:
    """Cotangent of each corner angle (F, 3): cot θ_k = (l_i² + l_j² − l_k²) / (4 · area).

    Zero-area triangles get cotangents of 0 (they contribute nothing) instead of inf/NaN.
    """
    num = sq.sum(-1, keepdim=True) - 2.0 * sq
    ok = double_area > 0
    denom = torch.where(ok, double_area, torch.ones_like(double_area))
    return torch.where(ok.unsqueeze(-1), num / (2.0 * denom.unsqueeze(-1)), torch.zeros_like(num))


def triangle_areas(vertices: Any, triangles: Any) -> torch.Tensor:
    """Areas of the triangles.

    Args:
        vertices: (V, 3) float tensor, millimetres.
        triangles: (F, 3) int64 vertex indices.

    Returns:
        (F,) tensor of areas, square millimetres.
    """
    v = check_vertices(vertices)
    f = check_triangles(triangles, v.shape[0], device=v.device)
    return _corner_geometry(v, f)[1] / 2.0


def edges(triangles: Any) -> torch.Tensor:
    """Unique undirected edges of a triangle mesh: sorted (E, 2) int64, ``e[:, 0] < e[:, 1]``.

    Example:
        >>> edges(torch.tensor([[0, 1, 2], [0, 2, 3]])).tolist()
        [[0, 1], [0, 2], [0, 3], [1, 2], [2, 3]]
    """
    f = check_triangles(triangles, None)
    return _unique_edges(f)


def _unique_edges(f: torch.Tensor) -> torch.Tensor:
    e = torch.cat([f[:, [1, 2]], f[:, [2, 0]], f[:, [0, 1]]], dim=0)
    e = torch.sort(e, dim=1).values.cpu().numpy()
    # Unique integer keys sort much faster than unique rows.
    n = int(e.max()) + 1 if e.size else 1
    keys = np.unique(e[:, 0] * n + e[:, 1])
    return torch.from_numpy(np.stack([keys // n, keys % n], axis=1)).to(f.device)


def _sparse(rows: torch.Tensor, cols: torch.Tensor, vals: torch.Tensor, n: int) -> torch.Tensor:
    """Coalesced (n, n) COO tensor summing duplicate entries, differentiable in ``vals``.

    One sort of the integer keys ``row · n + col`` gives the pattern and each entry's slot;
    the values are then summed into it with ``index_add`` (faster than ``Tensor.coalesce``).
    """
    keys = rows.cpu().numpy() * n + cols.cpu().numpy()
    order = np.argsort(keys)
    sorted_keys = keys[order]
    first = np.empty(len(keys), dtype=bool)
    first[:1] = True
    np.not_equal(sorted_keys[1:], sorted_keys[:-1], out=first[1:])
    slot = np.empty(len(keys), dtype=np.int64)
    slot[order] = np.cumsum(first) - 1
    pattern = sorted_keys[first]
    values = torch.zeros(len(pattern), dtype=vals.dtype, device=vals.device).index_add(
        0, torch.from_numpy(slot).to(vals.device), vals
    )
    idx = torch.from_numpy(np.stack([pattern // n, pattern % n])).to(vals.device)
    return torch.sparse_coo_tensor(idx, values, (n, n), is_coalesced=True, check_invariants=False)


def _diagonal(index: torch.Tensor, vals: torch.Tensor, n: int) -> torch.Tensor:
    """Coalesced diagonal (n, n) COO tensor with ``d[index[k]] += vals[k]``."""
    d = torch.zeros(n, dtype=vals.dtype, device=vals.device).index_add(0, index, vals)
    idx = torch.arange(n, device=vals.device).expand(2, n)
    return torch.sparse_coo_tensor(idx, d, (n, n), is_coalesced=True, check_invariants=False)


def cotangent_laplacian(vertices: Any, triangles: Any) -> torch.Tensor:
    """Cotangent Laplacian of a triangle mesh, equal to libigl's ``cotmatrix``.

    Pinkall & Polthier (1993); thesis §4.3.3 (the ``L`` of eq. 4.4). Off-diagonal entries are
    ``(cot α_ij + cot β_ij) / 2`` over the one or two angles opposite edge ij; the diagonal makes
    each row sum to zero, so ``L`` is negative semi-definite. Boundary edges get one cotangent;
    zero-area triangles contribute nothing.

    Args:
        vertices: (V, 3) float tensor, millimetres (float64 recommended).
        triangles: (F, 3) int64 vertex indices.

    Returns:
        (V, V) coalesced sparse COO tensor, dtype of ``vertices`` (dimensionless: cotangents).

    Example:
        >>> L = cotangent_laplacian(v, f)
        >>> smooth = torch.sparse.mm(L, v)  # (V, 3) mean-curvature normal × area
        >>> smooth.shape
        torch.Size([1423, 3])
    """
    v = check_vertices(vertices)
    f = check_triangles(triangles, v.shape[0], device=v.device)
    n = v.shape[0]
    sq, dbl = _corner_geometry(v, f)
    half_cot = 0.5 * _cotangents(sq, dbl)
    # Corner k's angle faces the edge (i, j) made of the other two corners.
    i = torch.cat([f[:, 1], f[:, 2], f[:, 0]])
    j = torch.cat([f[:, 2], f[:, 0], f[:, 1]])
    w = torch.cat([half_cot[:, 0], half_cot[:, 1], half_cot[:, 2]])
    rows = torch.cat([i, j, i, j])
    cols = torch.cat([j, i, i, j])
    vals = torch.cat([w, w, -w, -w])
    return _sparse(rows, cols, vals, n)


def mass_matrix(vertices: Any, triangles: Any, kind: str = "barycentric") -> torch.Tensor:
    """Mass (area) matrix of a triangle mesh, equal to libigl's ``massmatrix`` of the same type.

    - ``"barycentric"``: diagonal, each vertex gets a third of the area of its triangles.
    - ``"voronoi"``: diagonal, the mixed Voronoi areas of Meyer et al. (2003): in a non-obtuse
      triangle a corner gets its Voronoi cell ``(l_a² cot α + l_b² cot β) / 8``; in an obtuse
      triangle the obtuse corner gets half the area and the others a quarter.
    - ``"full"``: the linear-FEM (consistent) mass matrix, ``area/6`` on the diagonal and
      ``area/12`` for each edge, per triangle.

    Args:
        vertices: (V, 3) float tensor, millimetres.
        triangles: (F, 3) int64 vertex indices.
        kind: "barycentric", "voronoi" or "full".

    Returns:
        (V, V) coalesced sparse COO tensor, square millimetres, dtype of ``vertices``.
    """
    if kind not in ("barycentric", "voronoi", "full"):
        raise ParameterError(f"kind: expected 'barycentric', 'voronoi' or 'full', got {kind!r}")
    v = check_vertices(vertices)
    f = check_triangles(triangles, v.shape[0], device=v.device)
    n = v.shape[0]
    sq, dbl = _corner_geometry(v, f)
    area = dbl / 2.0
    flat = f.T.reshape(-1)  # corner-major: all corner-0 vertices, then corner 1, then corner 2
    if kind == "barycentric":
        return _diagonal(flat, (area / 3.0).repeat(3), n)
    if kind == "full":
        i = torch.cat([f[:, 1], f[:, 2], f[:, 0]])
        j = torch.cat([f[:, 2], f[:, 0], f[:, 1]])
        off = (area / 12.0).repeat(3)
        rows = torch.cat([flat, i, j])
        cols = torch.cat([flat, j, i])
        vals = torch.cat([(area / 6.0).repeat(3), off, off])
        return _sparse(rows, cols, vals, n)
    cot = _cotangents(sq, dbl)
    # Voronoi part of corner k: the two edges at k are the ones opposite the other corners.
    voronoi = torch.stack(
        [
            (sq[:, 1] * cot[:, 1] + sq[:, 2] * cot[:, 2]) / 8.0,
            (sq[:, 2] * cot[:, 2] + sq[:, 0] * cot[:, 0]) / 8.0,
            (sq[:, 0] * cot[:, 0] + sq[:, 1] * cot[:, 1]) / 8.0,
        ],
        dim=1,
    )
    # An angle is obtuse when the opposite squared edge exceeds the sum of the other two.
    obtuse = (sq.sum(-1, keepdim=True) - 2.0 * sq) < 0  # (F, 3): corner k is obtuse
    any_obtuse = obtuse.any(-1, keepdim=True)
    mixed = torch.where(obtuse, area.unsqueeze(-1) / 2.0, area.unsqueeze(-1) / 4.0)
    corner_area = torch.where(any_obtuse, mixed, voronoi)
    return _diagonal(flat, corner_area.T.reshape(-1), n)


def vertex_mass(vertices: Any, triangles: Any) -> torch.Tensor:
    """Barycentric (lumped) vertex mass, the diagonal of ``mass_matrix(..., "barycentric")``.

    Args:
        vertices: (N, 3) float tensor, millimetres.
        triangles: (F, 3) int64 vertex indices.

    Returns:
        (N,) float64 areas, mm². Vertices on no triangle get the smallest positive mass, so
        that a metric weighted by it (weighted PCA) stays positive definite.
    """
    v = check_vertices(vertices).double()
    # The barycentric mass matrix is a coalesced diagonal over all N vertices.
    mass = mass_matrix(v, triangles, "barycentric").values()
    positive = mass > 0
    if not bool(positive.any()):
        raise MeshError("triangles: every triangle has zero area; no mass can be computed")
    return torch.where(positive, mass, mass[positive].min())


def uniform_laplacian(
    triangles: Any,
    n_vertices: int | None = None,
    normalized: bool = False,
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """Uniform (graph, "umbrella") Laplacian of the mesh's edge graph.

    ``L = A − D`` with ``A`` the 0/1 adjacency of mesh edges and ``D`` the vertex degrees, the
    same sign convention as :func:`cotangent_laplacian` (negative semi-definite). With
    ``normalized=True`` the rows are divided by the degree, ``D⁻¹A − I`` (each row averages the
    neighbours minus the vertex itself); isolated vertices get an all-zero row.

    Args:
        triangles: (F, 3) int64 vertex indices.
        n_vertices: number of vertices V (default: largest index + 1).
        normalized: divide each row by the vertex degree.
        dtype: floating dtype of the values.

    Returns:
        (V, V) coalesced sparse COO tensor.
    """
    f = check_triangles(triangles, n_vertices)
    n = int(f.max()) + 1 if n_vertices is None else int(n_vertices)
    if n_vertices is None and f.numel() == 0:
        n = 0
    e = _unique_edges(f)
    dev = f.device
    deg = torch.zeros(n, dtype=dtype, device=dev).index_add_(
        0, e.reshape(-1), torch.ones(e.numel(), dtype=dtype, device=dev)
    )
    rows = torch.cat([e[:, 0], e[:, 1]])
    cols = torch.cat([e[:, 1], e[:, 0]])
    ones = torch.ones(rows.shape[0], dtype=dtype, device=dev)
    diag = torch.arange(n, device=dev)
    if normalized:
        inv = torch.where(deg > 0, 1.0 / deg.clamp_min(1.0), torch.zeros_like(deg))
        off = ones * inv[rows]
        dvals = -(deg > 0).to(dtype)
    else:
        off = ones
        dvals = -deg
    return _sparse(torch.cat([rows, diag]), torch.cat([cols, diag]), torch.cat([off, dvals]), n)
