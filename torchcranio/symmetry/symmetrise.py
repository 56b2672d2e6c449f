"""Point-set symmetrisation with Laplace–Beltrami regularisation (thesis §5.4.3, §5.5.4).

Given a mesh with symmetric topology and its symmetry plane at x = 0, find the exactly symmetric
mesh ``T x_sym`` (eq. 5.1) that distorts it least. The thesis (and Dai et al., ICCV-W 2017) measure
distortion with two linear operators, here vertex positions (M_a = I) and the Laplace–Beltrami
differential coordinates of the subject's own surface (M_b = the cotangent Laplacian L of that
mesh):

    x_sym* = argmin ‖T x_sym − x‖² + λ ‖L T x_sym − δ‖²,        δ = L x,

one sparse least-squares problem. T acts on the three coordinates separately (x: +1 on the left,
−1 on the right, absent on the midline; y and z: copied to both sides and the midline), so the
normal equations split into one M × M system for x and one (M + S) × (M + S) system shared by y
and z, each factorised once.

Linear differential coordinates are not rotation invariant: a nose bent sideways has its δ
rotated, and matching them literally drags the symmetric result towards the bend. With
``rotation_invariant=True`` (the default) each δ_i is first rotated into the frame of the
linearly averaged mesh by the rotation that best maps the subject's one-ring onto the average's
(a single local step of as-rigid-as-possible editing, Sorkine & Alexa 2007); the system solved
is the same. The linear average of each vertex with its reflected partner (λ = 0) is the
baseline: it narrows a bent nose bridge, which the Laplacian term counteracts.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from torchcranio._checks import check_points
from torchcranio.errors import NumericalError, ParameterError, ShapeError
from torchcranio.geometry import cotangent_laplacian, to_scipy_sparse
from torchcranio.symmetry.topology import (
    SymmetricTopology,
    symmetric_topology,
    symmetrise_average,
)

__all__ = ["symmetrise", "reduced_coordinate_operators", "local_rotations"]


def reduced_coordinate_operators(topo: SymmetricTopology) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """The per-coordinate blocks of T (eq. 5.1) as scipy sparse matrices.

    Returns ``(T_x, T_yz)`` of shapes (N, M) and (N, M + S): ``X = T_x u`` rebuilds the x
    coordinates from the M left x values and ``Y = T_yz w`` the y (or z) coordinates from the M
    left and S midline values, in the layout of :func:`~torchcranio.symmetry.topology.to_reduced`.
    """
    left, self_, right = (t.cpu().numpy() for t in (topo.left, topo.self_, topo.right))
    n, m, s = topo.n_vertices, topo.n_pairs, topo.n_self
    cols_m = np.arange(m)
    tx = sp.csr_matrix(
        (np.r_[np.ones(m), -np.ones(m)], (np.r_[left, right], np.r_[cols_m, cols_m])), shape=(n, m)
    )
    tyz = sp.csr_matrix(
        (np.ones(2 * m + s), (np.r_[left, right, self_], np.r_[cols_m, cols_m, m + np.arange(s)])),
        shape=(n, m + s),
    )
    return tx, tyz


def local_rotations(
    source: torch.Tensor,
    target: torch.Tensor,
    rows: torch.Tensor,
    cols: torch.Tensor,
    weights: torch.Tensor,
) -> torch.Tensor:
    """Per-vertex rotations best mapping one-ring edges of ``source`` onto those of ``target``.

    ``R_i = argmin Σ_j w_ij ‖R (p_j − p_i) − (q_j − q_i)‖²`` over the directed edges (i, j)
    (orthogonal Procrustes per vertex, reflections excluded).

    Args:
        source, target: (B, N, 3) vertex positions.
        rows, cols: (E,) int64 directed edge endpoints (i, j).
        weights: (E,) non-negative edge weights.

    Returns:
        (B, N, 3, 3) rotation matrices.
    """
    b, n = source.shape[:2]
    es = source[:, cols] - source[:, rows]
    et = target[:, cols] - target[:, rows]
    outer = weights[None, :, None, None] * et[..., :, None] * es[..., None, :]
    cov = source.new_zeros(b, n, 3, 3).index_add_(1, rows, outer)
    u, _, vt = torch.linalg.svd(cov)
    det = torch.linalg.det(u @ vt)
    d = torch.ones_like(u[..., 0])
    d[..., 2] = torch.where(det < 0, -1.0, 1.0)
    # Vertices with no usable ring (isolated) get the identity from the SVD of zero anyway.
    return (u * d[..., None, :]) @ vt


class _Factor:
    """A symmetric positive definite sparse matrix factorised once, solved for many columns."""

    def __init__(self, a: sp.spmatrix) -> None:
        try:
            self._lu = spla.splu(
                a.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}
            )
        except RuntimeError as exc:
            raise NumericalError(f"symmetrise: the normal matrix is singular ({exc})") from exc

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(b)


def _solve_one(
    lap: sp.csr_matrix,
    targets: np.ndarray,
    positions: np.ndarray,
    tx: sp.csr_matrix,
    tyz: sp.csr_matrix,
    lam: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Solve the symmetrisation normal equations for one Laplacian and K subjects.

    positions, targets: (N, 3, K). Returns the reduced unknowns (M, K) for x and (M+S, 2, K) for
    y, z.
    """
    n_sub = positions.shape[2]
    results = []
    for coord_op, coords in ((tx, [0]), (tyz, [1, 2])):
        lt = (lap @ coord_op).tocsr()
        a = (coord_op.T @ coord_op + lam * (lt.T @ lt)).tocsc()
        rhs = np.concatenate(
            [coord_op.T @ positions[:, c] + lam * (lt.T @ targets[:, c]) for c in coords], axis=1
        )
        sol = _Factor(a).solve(rhs)
        results.append(sol.reshape(sol.shape[0], len(coords), n_sub))
    return results[0][:, 0], results[1]


def symmetrise(
    vertices: Any,
    sym: Any,
    triangles: Any,
    smoothness: float = 100.0,
    rotation_invariant: bool = True,
    laplacian: str = "subject",
) -> torch.Tensor:
    """Closest exactly symmetric mesh under position + Laplace–Beltrami distortion (thesis §5.4.3).

    Solves ``argmin ‖T x_sym − x‖² + λ ‖L T x_sym − δ‖²`` (module docstring) for each mesh.
    ``smoothness = 0`` is the linear average of each vertex with its reflected partner; a
    symmetric input is returned unchanged for every setting.

    Args:
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres, symmetry plane at x = 0 (see
            :func:`~torchcranio.symmetry.plane.align_symmetry_plane`).
        sym: (N,) symmetric-partner permutation or a SymmetricTopology.
        triangles: (F, 3) int64 triangles shared by all meshes.
        smoothness: λ ≥ 0, the weight of differential-coordinate distortion (dimensionless: the
            cotangent Laplacian has dimensionless weights).
        rotation_invariant: rotate each δ_i into the averaged mesh's local frame first.
        laplacian: "subject" (each mesh's own cotangent Laplacian, as in the thesis; one
            factorisation per mesh) or "mean" (the Laplacian of the batch mean for all meshes: one
            factorisation for the batch, much faster for large populations).

    Returns:
        Tensor of the input's shape and dtype, exactly symmetric under ``sym``.

    Example:
        >>> sym_mesh = symmetrise(aligned, template.sym, template.triangles)
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    topo = symmetric_topology(sym)
    if topo.n_vertices != v.shape[1]:
        raise ShapeError(f"sym: has {topo.n_vertices} entries but the mesh has {v.shape[1]}")
    if not smoothness >= 0:
        raise ParameterError(f"smoothness: expected λ >= 0, got {smoothness}")
    if laplacian not in ("subject", "mean"):
        raise ParameterError(f"laplacian: expected 'subject' or 'mean', got {laplacian!r}")
    vd = v.detach().to(torch.float64)
    average = symmetrise_average(vd, topo)
    if smoothness == 0:
        out = average.to(v.dtype)
        return out if batched else out[0]

    tx, tyz = reduced_coordinate_operators(topo)
    if laplacian == "mean":
        groups = [(vd.mean(0), torch.arange(vd.shape[0]))]
    else:
        groups = [(vd[k], torch.tensor([k])) for k in range(vd.shape[0])]

    out = torch.empty_like(vd)
    for ref, members in groups:
        lap_t = cotangent_laplacian(ref, triangles)
        lap = to_scipy_sparse(lap_t).tocsr()
        sub = vd[members]
        delta = _apply(lap, sub)
        if rotation_invariant:
            idx = lap_t.indices()
            off = idx[0] != idx[1]
            rows, cols = idx[0][off], idx[1][off]
            w = lap_t.values()[off].abs()
            rot = local_rotations(sub, average[members], rows, cols, w)
            delta = torch.einsum("bnij,bnj->bni", rot, delta)
        pos = sub.permute(1, 2, 0).numpy()
        tgt = delta.permute(1, 2, 0).numpy()
        ux, uyz = _solve_one(lap, tgt, pos, tx, tyz, float(smoothness))
        full_x = tx @ ux  # (N, K)
        full_y = tyz @ uyz[:, 0]
        full_z = tyz @ uyz[:, 1]
        out[members] = torch.from_numpy(np.stack([full_x, full_y, full_z], axis=1)).permute(2, 0, 1)
    out = out.to(v.dtype)
    return out if batched else out[0]


def _apply(lap: sp.csr_matrix, points: torch.Tensor) -> torch.Tensor:
    """``L @ points`` for a batch (K, N, 3) of float64 points."""
    k, n, _ = points.shape
    flat = points.permute(1, 0, 2).reshape(n, 3 * k).numpy()
    res = lap @ flat
    return torch.from_numpy(np.ascontiguousarray(res)).reshape(n, k, 3).permute(1, 0, 2)
