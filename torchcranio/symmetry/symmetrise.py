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
linearly averaged mesh: by the smallest rotation taking the subject's vertex normal onto the
symmetrised normal (its average with the mirrored partner's normal), δ being mostly the
mean-curvature normal. This is one local step in the spirit of as-rigid-as-possible editing
(Sorkine & Alexa 2007). On the bent-nose case of the tests (tests/symmetry/test_symmetrise.py)
the mean change of symmetric-pair distances is 0.27 mm Euclidean and 0.29 mm geodesic against
0.32 and 0.51 mm for linear averaging; a full one-ring Procrustes rotation per vertex gained only
a little more (0.24 / 0.26 mm) at several times the cost. The system solved is the same.
On the smooth synthetic head (tests/symmetry/test_synthetic_heads.py) the picture
differs: a nose turned by 0.2 rad changes the nose's pair distances by 0.14 mm with averaging,
0.29 mm with this method and 0.56 mm without the rotation; and the population's own nose-bend
mode, a lateral shear, is removed exactly by averaging while this method keeps 0.2 mm of it.
The linear average of each vertex with its reflected partner (λ = 0) is the baseline: on a
rotated nose in correspondence it narrows the bridge, which the Laplacian term counteracts.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from torchcranio._checks import as_tensor, check_points
from torchcranio.errors import NumericalError, ParameterError, ShapeError
from torchcranio.geometry import cotangent_laplacian, to_scipy_sparse
from torchcranio.symmetry.topology import (
    SymmetricTopology,
    symmetric_topology,
    symmetrise_average,
)

__all__ = [
    "symmetrise",
    "symmetrise_unchecked",
    "reduced_coordinate_operators",
    "rotate_between_normals",
]

# Meshes per block when one Laplacian serves the whole batch: bounds the (F, 3, K) face work.
_CHUNK = 128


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


def _incidence(triangles: np.ndarray, n: int) -> sp.csr_matrix:
    """(N, F) vertex–face incidence: summing face vectors onto their corners is one product."""
    f = triangles.shape[0]
    cols = np.repeat(np.arange(f), 3)
    return sp.csr_matrix((np.ones(3 * f), (triangles.reshape(-1), cols)), shape=(n, f))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product along axis 1 of (..., 3, K) arrays, component by component (contiguous)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.sqrt((a * a).sum(1, keepdims=True)), 1e-30)


def _vertex_normals(points: np.ndarray, triangles: np.ndarray, incidence: sp.csr_matrix):
    """Area-weighted unit vertex normals, (N, 3, K) float64 points → (N, 3, K)."""
    p0 = points[triangles[:, 0]]
    face = _cross(points[triangles[:, 1]] - p0, points[triangles[:, 2]] - p0)
    acc = incidence @ face.reshape(face.shape[0], -1)
    return _unit(acc.reshape(points.shape))


def _rotate(vectors: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """:func:`rotate_between_normals` in the (N, 3, K) layout."""
    k = _cross(source, target)
    c = (source * target).sum(1, keepdims=True)
    kv = (k * vectors).sum(1, keepdims=True)
    return c * vectors + _cross(k, vectors) + (kv / np.maximum(1.0 + c, 1e-6)) * k


def rotate_between_normals(
    vectors: torch.Tensor, source_normals: torch.Tensor, target_normals: torch.Tensor
) -> torch.Tensor:
    """Rotate each vector by the smallest rotation taking its source normal to its target normal.

    Rodrigues' formula with ``k = n_s × n_t`` (``|k| = sin θ``) and ``c = n_s · n_t``:
    ``R v = c v + k × v + (k · v) k / (1 + c)``. All arguments (..., 3); normals of unit length.
    """
    k = torch.linalg.cross(source_normals, target_normals, dim=-1)
    c = (source_normals * target_normals).sum(-1, keepdim=True)
    kv = (k * vectors).sum(-1, keepdim=True)
    return c * vectors + torch.linalg.cross(k, vectors, dim=-1) + kv * k / (1.0 + c).clamp_min(1e-6)


class _Factor:
    """A symmetric positive definite sparse matrix factorised once, solved for many columns.

    CHOLMOD's supernodal Cholesky through cholespy (optional ``solvers`` extra) when installed:
    its multi-column solves are an order of magnitude faster than SuperLU's here; otherwise
    scipy's SuperLU in symmetric mode.
    """

    def __init__(self, a: sp.spmatrix) -> None:
        self._chol = None
        try:
            from cholespy import CholeskySolverD, MatrixType
        except ImportError:
            CholeskySolverD = None  # noqa: N806
        if CholeskySolverD is not None:
            coo = a.tocoo()
            try:
                self._chol = CholeskySolverD(
                    a.shape[0],
                    coo.row.astype(np.int32),
                    coo.col.astype(np.int32),
                    coo.data.astype(np.float64),
                    MatrixType.COO,
                )
                return
            except ValueError as exc:
                raise NumericalError(f"symmetrise: the normal matrix is not SPD ({exc})") from exc
        try:
            self._lu = spla.splu(
                a.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}
            )
        except RuntimeError as exc:
            raise NumericalError(f"symmetrise: the normal matrix is singular ({exc})") from exc

    def solve(self, b: np.ndarray) -> np.ndarray:
        if self._chol is not None:
            b = np.ascontiguousarray(b, dtype=np.float64)
            x = np.zeros_like(b)
            self._chol.solve(b, x)
            return x
        return self._lu.solve(b)


class _System:
    """The factorised normal equations for one Laplacian: x block and shared y, z block."""

    def __init__(
        self, lap: sp.csr_matrix, tx: sp.csr_matrix, tyz: sp.csr_matrix, lam: float
    ) -> None:
        self.lap, self.tx, self.tyz, self.lam = lap, tx, tyz, lam
        self.blocks = []
        for op in (tx, tyz):
            lt = (lap @ op).tocsr()
            a = (op.T @ op + lam * (lt.T @ lt)).tocsc()
            self.blocks.append((op, lt.T.tocsr(), _Factor(a)))

    def solve(self, positions: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """positions, targets: (N, 3, K) → symmetric meshes (N, 3, K)."""
        k = positions.shape[2]
        out = np.empty_like(positions)
        for (op, ltt, factor), coords in zip(self.blocks, ([0], [1, 2])):
            rhs = np.concatenate(
                [op.T @ positions[:, c] + self.lam * (ltt @ targets[:, c]) for c in coords], axis=1
            )
            sol = factor.solve(rhs)
            for j, c in enumerate(coords):
                out[:, c] = op @ sol[:, j * k : (j + 1) * k]
        return out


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
        Tensor of the input's shape, dtype and device, exactly symmetric under ``sym`` (the
        sparse solves run on the CPU, in float64).

    Example:
        >>> sym_mesh = symmetrise(meshes[0], template.sym, template.triangles)
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    topo = symmetric_topology(sym)
    if topo.n_vertices != v.shape[1]:
        raise ShapeError(f"sym: has {topo.n_vertices} entries but the mesh has {v.shape[1]}")
    if not smoothness >= 0:
        raise ParameterError(f"smoothness: expected λ >= 0, got {smoothness}")
    if laplacian not in ("subject", "mean"):
        raise ParameterError(f"laplacian: expected 'subject' or 'mean', got {laplacian!r}")
    out = symmetrise_unchecked(v, topo, triangles, smoothness, rotation_invariant, laplacian)
    return out if batched else out[0]


def symmetrise_unchecked(
    v: torch.Tensor,
    topo: SymmetricTopology,
    triangles: Any,
    smoothness: float,
    rotation_invariant: bool = True,
    laplacian: str = "mean",
) -> torch.Tensor:
    """:func:`symmetrise` on validated (B, N, 3) input → (B, N, 3) (no re-validation pass)."""
    if smoothness == 0:
        return symmetrise_average(v, topo)

    tx, tyz = reduced_coordinate_operators(topo)
    tri = as_tensor(triangles, "triangles").long().cpu().numpy()
    incidence = _incidence(tri, topo.n_vertices)
    # Mirror of the partner's normal: x flips sign. Layout (N, 3, K): one column per mesh, so the
    # Laplacian, the normals and the solves act on all K meshes of a block at once.
    mirror = np.array([-1.0, 1.0, 1.0])[None, :, None]
    partner = topo.sym.cpu().numpy()
    out = torch.empty(v.shape, dtype=torch.float64)
    system = None
    if laplacian == "mean":
        lap_t = cotangent_laplacian(v.detach().cpu().double().mean(0), triangles)
        system = _System(to_scipy_sparse(lap_t).tocsr(), tx, tyz, float(smoothness))
    step = 1 if laplacian == "subject" else _CHUNK
    for lo in range(0, v.shape[0], step):
        sub = v[lo : lo + step].detach().to(device="cpu", dtype=torch.float64)
        if laplacian == "subject":
            lap_t = cotangent_laplacian(sub[0], triangles)
            system = _System(to_scipy_sparse(lap_t).tocsr(), tx, tyz, float(smoothness))
        pts = np.ascontiguousarray(sub.permute(1, 2, 0).numpy())
        k = pts.shape[2]
        delta = (system.lap @ pts.reshape(pts.shape[0], -1)).reshape(pts.shape)
        if rotation_invariant:
            # The averaged mesh's frame, approximated by the symmetrised normal field (the
            # normal averaged with its mirrored partner's): one normal computation, not two.
            normals = _vertex_normals(pts, tri, incidence)
            delta = _rotate(delta, normals, _unit(normals + normals[partner] * mirror))
        res = system.solve(pts, delta)
        out[lo : lo + k] = torch.from_numpy(res).permute(2, 0, 1)
    return out.to(device=v.device, dtype=v.dtype)
