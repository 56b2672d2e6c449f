"""Loop subdivision of triangle meshes, as a sparse linear operator on the vertices.

Loop, *Smooth Subdivision Surfaces Based on Triangles* (MSc thesis, University of Utah, 1987),
with the usual boundary rules: every triangle splits into four; a new ("odd") vertex on an interior
edge ``ab`` with opposite vertices ``c, d`` is ``3/8 (a + b) + 1/8 (c + d)``, on a boundary edge the
midpoint; an old ("even") interior vertex of valence ``k`` becomes ``(1 − kβ) v + β Σ neighbours``
with ``β = (5/8 − (3/8 + cos(2π/k)/4)²) / k``, a boundary vertex ``3/4 v + 1/8 (b₀ + b₁)`` over
its two boundary neighbours. The thesis uses subdivision to upscale a morphed template (§6.2).

Because the new vertices are linear in the old ones and the weights depend on the topology alone,
the operator is built once as a sparse (V', V) matrix and applied to any number of shapes sharing
the triangles (a batch of registered heads, a model's mean and components) in one product. Old
vertices keep their indices (the first V rows), so landmarks and regions carry over unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from torchcranio._checks import check_points
from torchcranio.errors import MeshError, ParameterError
from torchcranio.geometry._common import check_triangles, from_scipy_sparse

__all__ = ["loop_subdivision_matrix", "loop_subdivide"]


def _loop_step(f: np.ndarray, n: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """One Loop step: the (n + E, n) weight matrix and the (4F, 3) new triangles."""
    n_f = len(f)
    # Face-edges in the order (v0 v1), (v1 v2), (v2 v0); the opposite corner of each.
    fe = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=1).reshape(-1, 2)
    opposite = f[:, [2, 0, 1]].reshape(-1)
    uniq, inverse, count = np.unique(
        np.sort(fe, axis=1), axis=0, return_inverse=True, return_counts=True
    )
    inverse = inverse.reshape(-1)
    if (count > 2).any():
        bad = uniq[count > 2][:5].tolist()
        raise MeshError(
            f"triangles: {int((count > 2).sum())} edges are shared by more than two triangles "
            f"(non-manifold, e.g. {bad}); Loop subdivision needs a manifold mesh "
            "(see torchcranio.geometry.check_mesh)"
        )
    n_e = len(uniq)
    boundary_edge = count == 1

    rows, cols, vals = [], [], []
    # Odd vertices: each face-edge adds 3/8 of both ends (twice for interior edges, once for
    # boundary ones, where 1/2 is wanted) plus 1/8 of its opposite corner (interior only).
    edge_of = inverse
    end_w = np.where(boundary_edge[edge_of], 0.5, 0.375)
    for k in range(2):
        rows.append(n + edge_of)
        cols.append(fe[:, k])
        vals.append(end_w)
    interior_fe = ~boundary_edge[edge_of]
    rows.append(n + edge_of[interior_fe])
    cols.append(opposite[interior_fe])
    vals.append(np.full(int(interior_fe.sum()), 0.125))
    # Boundary end weights were added once per face-edge, interior ones twice (3/8 = 2 × 3/16).
    vals[0] = np.where(boundary_edge[edge_of], 0.5, 0.1875)
    vals[1] = vals[0]

    # Even vertices.
    nb_i = np.concatenate([uniq[:, 0], uniq[:, 1]])
    nb_j = np.concatenate([uniq[:, 1], uniq[:, 0]])
    valence = np.bincount(nb_i, minlength=n)
    bnd = np.concatenate([boundary_edge, boundary_edge])
    bvalence = np.bincount(nb_i[bnd], minlength=n)
    on_boundary = bvalence > 0
    k = valence.astype(float)
    with np.errstate(divide="ignore", invalid="ignore"):
        beta = np.where(k > 0, (0.625 - (0.375 + 0.25 * np.cos(2 * np.pi / k)) ** 2) / k, 0.0)
    centre = np.where(on_boundary, 0.75, 1.0 - k * beta)
    rows.append(np.arange(n))
    cols.append(np.arange(n))
    vals.append(centre)
    inner = ~on_boundary[nb_i]
    rows.append(nb_i[inner])
    cols.append(nb_j[inner])
    vals.append(beta[nb_i[inner]])
    # Boundary vertices average their boundary neighbours (1/8 each when there are two).
    rows.append(nb_i[bnd])
    cols.append(nb_j[bnd])
    vals.append(0.25 / bvalence[nb_i[bnd]])

    S = sp.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n + n_e, n)
    )
    odd = (n + inverse).reshape(n_f, 3)  # odd vertex of edges (v0 v1), (v1 v2), (v2 v0)
    new_f = np.stack(
        [
            np.stack([f[:, 0], odd[:, 0], odd[:, 2]], 1),
            np.stack([odd[:, 0], f[:, 1], odd[:, 1]], 1),
            np.stack([odd[:, 2], odd[:, 1], f[:, 2]], 1),
            np.stack([odd[:, 0], odd[:, 1], odd[:, 2]], 1),
        ],
        axis=1,
    ).reshape(-1, 3)
    return S, new_f


def loop_subdivision_matrix(
    triangles: Any, n_vertices: int, iterations: int = 1, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor]:
    """The Loop subdivision operator of a mesh topology.

    Args:
        triangles: (F, 3) int64 vertex indices of a manifold mesh (boundaries allowed).
        n_vertices: number of vertices V.
        iterations: number of subdivision steps (≥ 0).
        dtype: dtype of the matrix values.

    Returns:
        S: (V', V) sparse COO tensor with ``new_vertices = S @ vertices``; rows sum to 1.
        triangles: (4^iterations · F, 3) int64 triangles of the subdivided mesh (same
        orientation as the input).

    Raises:
        MeshError: an edge is shared by more than two triangles.
    """
    f = check_triangles(triangles, n_vertices).cpu().numpy()
    if int(iterations) != iterations or iterations < 0:
        raise ParameterError(f"iterations: expected an integer >= 0, got {iterations}")
    S = sp.identity(n_vertices, format="csr")
    n = n_vertices
    for _ in range(int(iterations)):
        step, f = _loop_step(f, n)
        S = (step @ S).tocsr()
        n = step.shape[0]
    return from_scipy_sparse(S, dtype=dtype), torch.from_numpy(np.ascontiguousarray(f))


def loop_subdivide(
    vertices: Any, triangles: Any, iterations: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Loop-subdivide a mesh, or a batch of meshes sharing one topology.

    Args:
        vertices: (V, 3) or (B, V, 3) float tensor, millimetres.
        triangles: (F, 3) int64 vertex indices (manifold; boundaries allowed).
        iterations: number of subdivision steps.

    Returns:
        vertices: (V', 3) or (B, V', 3), the first V being the smoothed old vertices;
        differentiable in the input vertices.
        triangles: (4^iterations · F, 3) int64.

    Example:
        >>> fine_v, fine_f = loop_subdivide(meshes[:2], template.triangles)  # (B, V', 3)
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    b, n, _ = v.shape
    S, f = loop_subdivision_matrix(triangles, n, iterations, dtype=v.dtype)
    S = S.to(v.device)
    flat = v.permute(1, 0, 2).reshape(n, b * 3)
    out = torch.sparse.mm(S, flat).reshape(-1, b, 3).permute(1, 0, 2)
    return (out if batched else out[0]), f.to(v.device)
