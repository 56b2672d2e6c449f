"""Factorised sparse least squares against dense lstsq; gradients by torch.autograd.gradcheck."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError
from torchcranio.geometry import (
    SparseLeastSquares,
    cotangent_laplacian,
    selection_matrix,
    sparse_least_squares,
)

BACKENDS = ["splu", "factorized"]
try:
    import cholespy  # noqa: F401

    BACKENDS.append("cholespy")
except ImportError:
    pass


def _mesh(subdivisions: int = 2):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return torch.from_numpy(m.vertices.copy()), torch.from_numpy(m.faces.astype(np.int64))


def _dense_reference(L, S, lam, X0, C, w=None):
    """Stacked system [λL; √W S] X = [λ L X0; √W C] solved by dense least squares."""
    Ld = L.to_dense()
    sw = torch.ones(S.shape[0], dtype=torch.float64) if w is None else w.sqrt()
    A = torch.cat([lam * Ld, sw[:, None] * S])
    b = torch.cat([lam * Ld @ X0, sw[:, None] * C])
    return torch.linalg.lstsq(A, b).solution


@pytest.mark.parametrize("backend", BACKENDS)
def test_matches_dense_lstsq(backend):
    v, f = _mesh()
    L = cotangent_laplacian(v, f)
    g = torch.Generator().manual_seed(0)
    idx = torch.randperm(len(v), generator=g)[:40]
    C = v[idx] * 1.2 + 0.1 * torch.randn(40, 3, dtype=torch.float64, generator=g)
    S = torch.zeros(40, len(v), dtype=torch.float64)
    S[torch.arange(40), idx] = 1.0
    for lam in (0.1, 3.0):
        X = SparseLeastSquares(L, idx, lam=lam, backend=backend).solve(v, C)
        assert torch.allclose(X, _dense_reference(L, S, lam, v, C), atol=1e-9)


def test_weights_barycentric_rows_and_batches():
    v, f = _mesh()
    L = cotangent_laplacian(v, f)
    g = torch.Generator().manual_seed(1)
    tri = f[torch.randperm(len(f), generator=g)[:30]]
    bary = torch.rand(30, 3, dtype=torch.float64, generator=g)
    bary = bary / bary.sum(1, keepdim=True)
    S_sp = selection_matrix(tri, len(v), bary)
    S = torch.from_numpy(S_sp.toarray())
    w = torch.rand(30, dtype=torch.float64, generator=g) + 0.5
    C = torch.randn(2, 30, 3, dtype=torch.float64, generator=g)
    X0 = v + 0.05 * torch.randn(2, len(v), 3, dtype=torch.float64, generator=g)
    solver = SparseLeastSquares(L, S_sp, lam=0.7, weights=w)
    X = solver.solve(X0, C)
    assert X.shape == (2, len(v), 3)
    for b in range(2):
        assert torch.allclose(X[b], _dense_reference(L, S, 0.7, X0[b], C[b], w), atol=1e-9)
    # A torch sparse S gives the same system; an unbatched X0 is shared by the batch of C.
    Xs = SparseLeastSquares(L, S.to_sparse(), lam=0.7, weights=w).solve(v, C)
    assert torch.allclose(Xs[1], _dense_reference(L, S, 0.7, v, C[1], w), atol=1e-9)


def test_limits_of_lambda_and_delta():
    v, f = _mesh()
    L = cotangent_laplacian(v, f)
    idx = torch.arange(0, len(v), 5)
    C = v[idx] + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    # Large λ keeps L X = L X0: constraints that are a translation of X0 are met exactly.
    X = SparseLeastSquares(L, idx, lam=1e3).solve(v, C)
    assert torch.allclose(X, v + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64), atol=1e-8)
    # delta = L X0 is the same problem as X0.
    solver = SparseLeastSquares(L, idx, lam=2.0)
    lap = torch.sparse.mm(L, v * 1.3)
    assert torch.allclose(solver.solve(None, C, delta=lap), solver.solve(v * 1.3, C), atol=1e-10)


def test_with_constraints_reuses_laplacian():
    v, f = _mesh()
    L = cotangent_laplacian(v, f)
    first = SparseLeastSquares(L, torch.arange(10), lam=1.0, backend="splu")
    idx = torch.arange(0, len(v), 3)
    second = first.with_constraints(idx, lam=0.5)
    assert second.backend == "splu" and second.n_constraints == len(idx)
    ref = SparseLeastSquares(L, idx, lam=0.5).solve(v, v[idx] * 0.9)
    assert torch.allclose(second.solve(v, v[idx] * 0.9), ref, atol=1e-10)


def test_gradcheck_tiny_mesh():
    v, f = _mesh(0)  # 12 vertices
    L = cotangent_laplacian(v, f)
    idx = torch.tensor([0, 3, 7])
    solver = SparseLeastSquares(L, idx, lam=0.8, weights=torch.tensor([1.0, 2.0, 0.5]))
    X0 = (v + 0.1).clone().requires_grad_(True)
    C = torch.randn(2, 3, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, c: solver.solve(a, c), (X0, C))
    delta = torch.randn(12, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda d, c: solver.solve(None, c, delta=d), (delta, C))


def test_float32_inputs_keep_dtype():
    v, f = _mesh(1)
    L = cotangent_laplacian(v, f)
    idx = torch.arange(0, len(v), 4)
    X = sparse_least_squares(L, idx, v.float(), v[idx].float(), lam=1.0)
    assert X.dtype == torch.float32
    assert torch.allclose(X.double(), v, atol=1e-5)


def test_errors():
    v, f = _mesh(1)
    L = cotangent_laplacian(v, f)
    # Two disjoint spheres with constraints only on the first: not unique.
    L2 = torch.block_diag(L.to_dense(), L.to_dense()).to_sparse()
    with pytest.raises(DegenerateInputError, match="connected parts"):
        SparseLeastSquares(L2, torch.arange(5))
    with pytest.raises(DegenerateInputError):
        SparseLeastSquares(L, torch.arange(3), weights=torch.zeros(3))
    with pytest.raises(ParameterError, match="lam"):
        SparseLeastSquares(L, torch.arange(3), lam=-1.0)
    with pytest.raises(ParameterError, match="backend"):
        SparseLeastSquares(L, torch.arange(3), backend="cholmod")
    with pytest.raises(ParameterError, match="index"):
        SparseLeastSquares(L, torch.tensor([0, len(v)]))
    solver = SparseLeastSquares(L, torch.arange(3))
    with pytest.raises(ShapeError, match="C"):
        solver.solve(v, torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ShapeError, match="X0"):
        solver.solve(v[:-1], torch.zeros(3, 3, dtype=torch.float64))
