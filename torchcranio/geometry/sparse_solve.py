"""Factorised sparse least squares for Laplace-Beltrami systems, differentiable in torch.

The LB mesh-editing and LB-regularised projection steps of the thesis (§2.6.4 eqs. 2.9-2.10,
§4.3.1 eq. 4.1, §4.3.3 eq. 4.4, §5.2.4) all solve, in the least-squares sense,

    [ λ L ]       [ λ L X0 ]
    [ S   ] X  =  [ C      ]          X, X0: (V, D);  L: (V, V);  S: (K, V);  C: (K, D)

with ``L`` the cotangent Laplacian, ``S`` a selection (or any sparse constraint) matrix and ``C``
the constrained positions. Through the normal equations this is

    A X = λ² LᵀL X0 + Sᵀ W C,    A = λ² LᵀL + Sᵀ W S   (W: optional per-constraint weights),

where ``A`` is symmetric positive definite as soon as every connected part of the mesh holds at
least one constraint. ``A`` is factorised once and reused for every right-hand side: all D
columns and all batch elements of ``X0``/``C`` go through one solve.

Back ends, chosen by measurement (``benchmarks/geometry.py``, ~10k-vertex mesh, 2 cores):
cholespy (CHOLMOD's supernodal Cholesky) factorises and solves fastest and is used when
installed; otherwise scipy's SuperLU (``splu``, COLAMD ordering), or ``factorized`` (UMFPACK when
scikit-umfpack is installed, else the same SuperLU).

Gradients: ``X = A⁻¹ b`` with ``A`` symmetric, so the vector-Jacobian product is ``A⁻¹ g``, one
more solve with the same factor; gradients reach ``X0`` and ``C`` (``L``, ``S`` and ``W`` are
treated as constants).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.sparse.csgraph import connected_components

from torchcranio._checks import as_tensor, check_finite, check_shape
from torchcranio.errors import (
    DegenerateInputError,
    DependencyError,
    NumericalError,
    ParameterError,
    ShapeError,
)
from torchcranio.geometry._common import to_scipy_sparse

__all__ = [
    "SparseLeastSquares",
    "CoordinateLeastSquares",
    "sparse_least_squares",
    "selection_matrix",
    "SparseFactor",
    "have_cholespy",
]

_BACKENDS = ("auto", "cholespy", "splu", "factorized")


def have_cholespy() -> bool:
    """Tell whether the optional cholespy backend imports."""
    try:
        import cholespy  # noqa: F401
    except ImportError:
        return False
    return True


def selection_matrix(index: Any, n_vertices: int, weights: Any | None = None) -> sp.csr_matrix:
    """Sparse (K, V) matrix picking vertices ``index`` (K,), or blending them.

    With ``index`` (K,) each row has a single 1 (or ``weights`` (K,)); with ``index`` (K, m) and
    ``weights`` (K, m) row k is ``Σ_j weights[k, j] · e_index[k, j]``, e.g. barycentric
    coordinates of a point on a triangle (m = 3).
    """
    idx = as_tensor(index, "index")
    if idx.is_floating_point() or idx.dtype == torch.bool:
        raise ShapeError(f"index: expected integer vertex indices, got dtype {idx.dtype}")
    idx = idx.long()
    if idx.dim() == 1:
        idx = idx.unsqueeze(1)  # (K,): one vertex per row
    check_shape(idx, "index", ["K", "m"])
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= n_vertices):
        raise ParameterError(
            f"index: indices must lie in [0, {n_vertices}), got range "
            f"[{int(idx.min())}, {int(idx.max())}]"
        )
    k, m = idx.shape
    if weights is None:
        if m != 1:
            raise ParameterError("weights: required when index has shape (K, m) with m > 1")
        w = np.ones(k)
    else:
        wt = as_tensor(weights, "weights", dtype=torch.float64)
        if wt.numel() != k * m:
            raise ShapeError(
                f"weights: expected {k * m} values for index of shape {(k, m)}, "
                f"got shape {tuple(wt.shape)}"
            )
        check_finite(wt, "weights")
        w = wt.reshape(-1).cpu().numpy()
    rows = np.repeat(np.arange(k), m)
    return sp.csr_matrix((w, (rows, idx.reshape(-1).cpu().numpy())), shape=(k, n_vertices))


def _as_scipy(matrix: Any, name: str, n_cols: int | None = None) -> sp.csr_matrix:
    if sp.issparse(matrix):
        out = sp.csr_matrix(matrix, dtype=np.float64)
    elif isinstance(matrix, torch.Tensor) and matrix.dim() == 2:
        out = to_scipy_sparse(matrix.double(), "csr")
    else:
        raise ShapeError(
            f"{name}: expected a 2-D torch (sparse or dense) tensor or a scipy sparse matrix, "
            f"got {type(matrix).__name__}"
            + (f" of shape {tuple(matrix.shape)}" if hasattr(matrix, "shape") else "")
        )
    if n_cols is not None and out.shape[1] != n_cols:
        raise ShapeError(f"{name}: expected {n_cols} columns, got shape {out.shape}")
    if not np.isfinite(out.data).all():
        raise NumericalError(f"{name}: holds NaN or infinite values")
    return out


def _torch_sparse(m: sp.spmatrix) -> torch.Tensor:
    coo = m.tocoo()
    idx = torch.from_numpy(np.vstack([coo.row, coo.col]).astype(np.int64))
    return torch.sparse_coo_tensor(
        idx, torch.from_numpy(coo.data.astype(np.float64)), coo.shape, check_invariants=False
    ).coalesce()


class SparseFactor:
    """A factorisation of the SPD matrix ``A`` behind one ``solve(B (V, n)) -> (V, n)``."""

    def __init__(self, A: sp.csc_matrix, backend: str) -> None:
        self.backend = backend
        n = A.shape[0]
        if backend == "cholespy":
            from cholespy import CholeskySolverD, MatrixType

            coo = A.tocoo()
            try:
                self._chol = CholeskySolverD(
                    n,
                    coo.row.astype(np.int32),
                    coo.col.astype(np.int32),
                    coo.data.astype(np.float64),
                    MatrixType.COO,
                )
            except ValueError as exc:
                raise NumericalError(f"the normal matrix is not positive definite: {exc}") from exc
        else:
            try:
                if backend == "splu":
                    # Default COLAMD ordering: measured faster to factorise and to solve here
                    # than the symmetric MMD orderings, despite ~25 % more fill.
                    self._lu = spla.splu(A)
                else:
                    self._solve1 = spla.factorized(A)
            except RuntimeError as exc:  # SuperLU: "Factor is exactly singular"
                raise NumericalError(f"the normal matrix is singular: {exc}") from exc

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve ``A X = b`` for ``b`` (V,) or (V, n)."""
        b = np.ascontiguousarray(b, dtype=np.float64)
        if self.backend == "cholespy":
            x = np.zeros_like(b)
            self._chol.solve(b, x)
            return x
        if self.backend == "splu":
            return self._lu.solve(b)
        # factorized() may wrap UMFPACK, which takes one column at a time.
        return np.column_stack([self._solve1(b[:, j]) for j in range(b.shape[1])])


class _FactorSolve(torch.autograd.Function):
    """``X = A⁻¹ B`` for a fixed factorised SPD ``A``; backward is one more solve."""

    @staticmethod
    def forward(ctx, rhs: torch.Tensor, factor: SparseFactor) -> torch.Tensor:  # type: ignore[override]
        ctx.factor = factor
        x = factor.solve(rhs.detach().cpu().double().numpy())
        return torch.from_numpy(x).to(device=rhs.device, dtype=rhs.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        g = ctx.factor.solve(grad.detach().cpu().double().numpy())
        return torch.from_numpy(g).to(device=grad.device, dtype=grad.dtype), None


class SparseLeastSquares:
    """Least-squares solver for ``[λL; S] X = [λ L X0; C]`` that factorises once.

    Thesis eq. 4.4 (LB-regularised projection) and eq. 4.1 / §2.6.4 (LB mesh editing).

    Args:
        L: (V, V) Laplacian (torch sparse/dense tensor or scipy sparse), e.g.
            :func:`~torchcranio.geometry.cotangent_laplacian`.
        S: the constraints: (K,) int vertex indices (a selection matrix), or a (K, V) sparse
            matrix (torch or scipy), e.g. barycentric rows from :func:`selection_matrix`.
        lam: stiffness λ ≥ 0; λ → 0 tends to matching the constraints exactly, λ → ∞ to
            keeping ``L X = L X0`` (a translation of ``X0`` when the constraints allow).
        weights: optional (K,) non-negative per-constraint weights ``W``.
        backend: "auto" (cholespy when installed, else "splu"), "cholespy", "splu" or
            "factorized".

    Cost: building ``A = λ² LᵀL + SᵀWS`` is a sparse product (``LᵀL`` is cached and reused by
    :meth:`with_constraints`); factorising is the dominant cost, ~0.3 s for a 10k-vertex mesh
    with cholespy on 2 cores; each :meth:`solve` costs ~1 ms per right-hand-side column
    (D columns per batch element) plus two sparse products. Changing ``S``, ``W`` or λ needs a new
    factorisation (:meth:`with_constraints`); changing ``X0`` or ``C`` does not.

    Raises:
        DegenerateInputError: a connected part of the mesh holds no constraint (no unique X).
        NumericalError: the factorisation failed.

    Example:
        >>> from torchcranio.geometry import cotangent_laplacian, mutual_nearest_neighbours
        >>> L = cotangent_laplacian(v, f)
        >>> mask, j, _ = mutual_nearest_neighbours(v, scan_points)
        >>> i = mask.nonzero()[:, 0]
        >>> solver = SparseLeastSquares(L, i, lam=1.0)
        >>> X = solver.solve(v, scan_points[j[i]])  # (V, 3)
    """

    def __init__(
        self,
        L: Any,
        S: Any,
        lam: float = 1.0,
        weights: Any | None = None,
        backend: str = "auto",
        _LtL: sp.csr_matrix | None = None,
    ) -> None:
        if backend not in _BACKENDS:
            raise ParameterError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
        if backend == "auto":
            backend = "cholespy" if have_cholespy() else "splu"
        elif backend == "cholespy" and not have_cholespy():
            raise DependencyError(
                "backend='cholespy' needs the cholespy package (pip install "
                "cholespy, or the torchcranio[solvers] extra)"
            )
        lam = float(lam)
        if not np.isfinite(lam) or lam < 0:
            raise ParameterError(f"lam: expected a finite number >= 0, got {lam}")
        self._L = _as_scipy(L, "L")
        n = self._L.shape[0]
        check_shape(self._L, "L", ["V", "V"])
        if isinstance(S, torch.Tensor) and S.dim() == 2 and not S.is_floating_point():
            raise ShapeError(f"S: integer indices must be 1-D (K,), got shape {tuple(S.shape)}")
        if sp.issparse(S) or (isinstance(S, torch.Tensor) and S.dim() == 2):
            self._S = _as_scipy(S, "S", n_cols=n)
        else:
            self._S = selection_matrix(S, n)
        k = self._S.shape[0]
        if weights is None:
            w = np.ones(k)
        else:
            wt = as_tensor(weights, "weights", dtype=torch.float64).reshape(-1)
            if wt.numel() != k:
                raise ShapeError(
                    f"weights: expected ({k},) for {k} constraints, got "
                    f"shape {tuple(as_tensor(weights, 'weights').shape)}"
                )
            check_finite(wt, "weights")
            w = wt.cpu().numpy()
            if (w < 0).any():
                raise ParameterError("weights: expected non-negative weights")
        self.lam = lam
        self.backend = backend
        self._w = w
        self._LtL = (self._L.T @ self._L).tocsr() if _LtL is None else _LtL
        StW = self._S.T.multiply(w).tocsr() if weights is not None else self._S.T.tocsr()
        A = (lam * lam * self._LtL + StW @ self._S).tocsc()
        self._check_anchored()
        self._factor = SparseFactor(A, backend)
        self._A = A
        self._L_t = _torch_sparse(self._L)
        self._Lt_t = _torch_sparse(self._L.T)
        self._StW_t = _torch_sparse(StW)

    def _check_anchored(self) -> None:
        # Every connected part needs a constraint, else A is singular (L X = 0 has translations).
        graph = abs(self._L) + abs(self._L.T) + sp.eye(self.n_vertices)
        n_parts, label = connected_components(graph, directed=False)
        constrained = np.asarray(abs(self._S).T @ self._w).ravel() > 0
        anchored = np.zeros(n_parts, dtype=bool)
        anchored[label[constrained]] = True
        if not anchored.all():
            raise DegenerateInputError(
                f"S: {int((~anchored).sum())} of {n_parts} connected parts of the mesh hold no "
                "(weighted) constraint, so the least-squares solution is not unique; constrain "
                "at least one vertex in each part"
            )

    @property
    def n_vertices(self) -> int:
        """Number of vertices V of the factorised system."""
        return int(self._L.shape[0])

    @property
    def n_constraints(self) -> int:
        """Number of constraint rows of the factorised system."""
        return int(self._S.shape[0])

    @property
    def normal_matrix(self) -> torch.Tensor:
        """The factorised (V, V) matrix ``A = λ² LᵀL + SᵀWS`` as a torch sparse tensor."""
        return _torch_sparse(self._A)

    def with_constraints(
        self, S: Any, weights: Any | None = None, lam: float | None = None
    ) -> SparseLeastSquares:
        """A new solver with other constraints (and optionally λ), reusing ``L`` and ``LᵀL``."""
        return SparseLeastSquares(
            self._L,
            S,
            self.lam if lam is None else lam,
            weights=weights,
            backend=self.backend,
            _LtL=self._LtL,
        )

    def solve_normal(self, rhs: torch.Tensor) -> torch.Tensor:
        """``A⁻¹ rhs`` for rhs (V, n), differentiable; the building block of :meth:`solve`."""
        check_finite(rhs, "rhs")
        return _FactorSolve.apply(rhs, self._factor)

    def solve(self, X0: Any | None, C: Any, delta: Any | None = None) -> torch.Tensor:
        """Least-squares ``X`` for ``[λL; S] X = [λ L X0; C]`` (or ``[λ delta; C]``).

        Args:
            X0: (V, D) or (B, V, D) float tensor, the shape whose Laplacian is kept (e.g. the
                deformed template, millimetres); may be None when ``delta`` is given.
            C: (K, D) or (B, K, D) float tensor, the constraint targets (millimetres).
            delta: optional (V, D) or (B, V, D) Laplacian target used in place of ``L X0``
                (e.g. rotated differential coordinates in LB mesh editing).

        Returns:
            X: (V, D) or (B, V, D), batched if any input was, dtype of the inputs.
            Differentiable with respect to ``X0``, ``C`` and ``delta``.
        """
        c = as_tensor(C, "C")
        if X0 is None and delta is None:
            raise ParameterError("X0: give X0 or delta (the Laplacian target)")
        target = X0 if delta is None else delta
        name = "X0" if delta is None else "delta"
        x0 = as_tensor(target, name)
        dtype = torch.promote_types(c.dtype, x0.dtype)
        if not dtype.is_floating_point:
            dtype = torch.float64
        # X0 and C may each be unbatched or batched (their batches broadcast, checked below).
        dims = check_shape(x0, name, ["B?", "V", "D"], dims={"V": self.n_vertices})
        dims.pop("B", None)
        check_shape(c, "C", ["B?", "K", "D"], dims={**dims, "K": self.n_constraints})
        batched = x0.dim() == 3 or c.dim() == 3
        x0 = x0 if x0.dim() == 3 else x0.unsqueeze(0)
        c = c if c.dim() == 3 else c.unsqueeze(0)
        if c.shape[0] != x0.shape[0] and 1 not in (c.shape[0], x0.shape[0]):
            raise ShapeError(f"X0 and C: batch sizes differ ({x0.shape[0]} and {c.shape[0]})")
        check_finite(x0, name)
        check_finite(c, "C")
        b_size, d = max(x0.shape[0], c.shape[0]), x0.shape[2]
        device = x0.device
        # Stack batch and coordinate columns: (B, V, D) -> (V, B·D), one solve for all.
        x0 = x0.to(dtype).expand(b_size, -1, -1).permute(1, 0, 2).reshape(self.n_vertices, -1)
        c = c.to(device=device, dtype=dtype).expand(b_size, -1, -1)
        c = c.permute(1, 0, 2).reshape(self.n_constraints, -1)
        lt, l_, stw = (
            m.to(device=device, dtype=dtype) for m in (self._Lt_t, self._L_t, self._StW_t)
        )
        lap = x0 if delta is not None else torch.sparse.mm(l_, x0)
        rhs = self.lam**2 * torch.sparse.mm(lt, lap) + torch.sparse.mm(stw, c)
        x = self.solve_normal(rhs).reshape(self.n_vertices, b_size, d).permute(1, 0, 2)
        return x if batched else x[0]


class CoordinateLeastSquares:
    """``[λL; S_d] X[:, d] = [λ L X0[:, d]; C_d]`` with a constraint set of its own per coordinate.

    The sibling of :class:`SparseLeastSquares` for constraints that fix some coordinates of a
    vertex and leave the others free, e.g. 2D landmarks that pin x and y only (thesis eq. 6.5,
    ``G(M) S`` keeps the first two coordinates of each landmark vertex). Since ``L₃ = I₃ ⊗ L``
    acts on each coordinate alone, the system splits into one least-squares problem per
    coordinate; coordinates that share a constraint set share one factorisation (and ``LᵀL``
    is computed once for all).

    Args:
        L: (V, V) Laplacian.
        constraints: a sequence of D constraint sets, each as :class:`SparseLeastSquares`'s
            ``S`` ((K_d,) vertex indices or a (K_d, V) sparse matrix). Pass the *same object*
            for coordinates that share a set (they then share a factorisation).
        lam: stiffness λ ≥ 0.
        weights: None, or a sequence of D per-constraint weight vectors (or None each).
        backend: as :class:`SparseLeastSquares`.

    Example:
        >>> from torchcranio.geometry import cotangent_laplacian
        >>> L = cotangent_laplacian(v, f)
        >>> names = list(scan.landmarks)
        >>> ids = torch.tensor([tpl.landmarks[n] for n in names])
        >>> V, M = v.shape[0], ids.numel()
        >>> anchor = selection_matrix(ids[None].expand(1, -1), V, torch.full((1, M), 1 / M))
        >>> solver = CoordinateLeastSquares(L, [ids, ids, anchor], lam=0.1)
        >>> targets = torch.stack([scan.landmarks[n] for n in names])[None]  # (B, M, 3), B = 1
        >>> mean_z = targets[..., 2].mean(-1, keepdim=True)  # (B, 1): the anchor's target
        >>> X = solver.solve(v[None], [targets[..., 0], targets[..., 1], mean_z])  # (B, V, 3)
        >>> X.shape
        torch.Size([1, 1423, 3])
    """

    def __init__(
        self,
        L: Any,
        constraints: Any,
        lam: float = 1.0,
        weights: Any | None = None,
        backend: str = "auto",
    ) -> None:
        sets = list(constraints)
        if not sets:
            raise ParameterError("constraints: expected one constraint set per coordinate")
        w = [None] * len(sets) if weights is None else list(weights)
        if len(w) != len(sets):
            raise ShapeError(
                f"weights: expected {len(sets)} entries (one per coordinate), got {len(w)}"
            )
        self.groups: list[tuple[list[int], SparseLeastSquares]] = []
        first: SparseLeastSquares | None = None
        for d, (S, wd) in enumerate(zip(sets, w)):
            for coords, _ in self.groups:
                e = coords[0]
                if sets[e] is S and w[e] is wd:
                    coords.append(d)
                    break
            else:
                if first is None:
                    first = SparseLeastSquares(L, S, lam, weights=wd, backend=backend)
                    solver = first
                else:
                    solver = first.with_constraints(S, weights=wd)
                self.groups.append(([d], solver))
        self.dim = len(sets)

    def solve(self, X0: Any, C: Any) -> torch.Tensor:
        """Least-squares ``X``, one coordinate group at a time.

        Args:
            X0: (V, D) or (B, V, D) the shape whose Laplacian is kept.
            C: a sequence of D targets, each (K_d,) or (B, K_d), for coordinate d.

        Returns:
            (V, D) or (B, V, D) as :meth:`SparseLeastSquares.solve`.
        """
        x0 = as_tensor(X0, "X0")
        if x0.shape[-1] != self.dim:
            raise ShapeError(f"X0: expected {self.dim} coordinates, got shape {tuple(x0.shape)}")
        targets = list(C)
        if len(targets) != self.dim:
            raise ShapeError(f"C: expected {self.dim} target sets, got {len(targets)}")
        out: list[torch.Tensor | None] = [None] * self.dim
        for coords, solver in self.groups:
            c = torch.stack([as_tensor(targets[d], "C") for d in coords], -1)
            x = solver.solve(x0[..., coords], c)
            for j, d in enumerate(coords):
                out[d] = x[..., j]
        return torch.stack(out, -1)  # type: ignore[arg-type]


def sparse_least_squares(
    L: Any,
    S: Any,
    X0: Any,
    C: Any,
    lam: float = 1.0,
    weights: Any | None = None,
) -> torch.Tensor:
    """One-shot :class:`SparseLeastSquares` ``(L, S, lam, weights).solve(X0, C)``.

    Prefer the class when solving repeatedly with the same ``L``, ``S`` and λ.
    """
    return SparseLeastSquares(L, S, lam, weights=weights).solve(X0, C)
