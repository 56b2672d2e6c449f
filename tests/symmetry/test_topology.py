"""Tests of the symmetric topology helpers and the T operator (thesis §5.1, eq. 5.1)."""

from __future__ import annotations

import pytest
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.symmetry.topology import (
    check_symmetry,
    from_reduced,
    reflect,
    symmetric_topology,
    symmetrise_average,
    symmetry_index_sets,
    to_reduced,
)


def _random_sym(n: int, n_pairs: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    perm = torch.randperm(n, generator=g)
    sym = torch.arange(n)
    for a, b in perm[: 2 * n_pairs].reshape(-1, 2):
        sym[a], sym[b] = b, a
    return sym


def _dense_t(sym: torch.Tensor) -> torch.Tensor:
    """Independent reference: the dense T of eq. 5.1 built entry by entry (small N only)."""
    topo = symmetric_topology(sym)
    n, m = topo.n_vertices, topo.n_pairs
    t = torch.zeros(3 * n, topo.reduced_size, dtype=torch.float64)
    for k, (i, j) in enumerate(zip(topo.left.tolist(), topo.right.tolist())):
        for c, sign in enumerate((-1.0, 1.0, 1.0)):
            t[3 * i + c, 3 * k + c] = 1.0
            t[3 * j + c, 3 * k + c] = sign
    for k, i in enumerate(topo.self_.tolist()):
        t[3 * i + 1, 3 * m + 2 * k] = 1.0
        t[3 * i + 2, 3 * m + 2 * k + 1] = 1.0
    return t


def test_index_sets_partition_the_vertices():
    sym = _random_sym(23, 8, seed=1)
    left, self_, right = symmetry_index_sets(sym)
    assert left.numel() == right.numel() == 8 and self_.numel() == 7
    assert torch.equal(sym[left], right)
    assert torch.equal(sym[self_], self_)
    assert torch.equal(torch.sort(torch.cat([left, self_, right])).values, torch.arange(23))
    assert bool((left < right).all())  # without vertices: the lower index is left


def test_left_side_follows_positive_x_of_reference():
    sym = _random_sym(30, 12, seed=2)
    v = torch.randn(30, 3, generator=torch.Generator().manual_seed(3))
    left, _, right = symmetry_index_sets(sym, vertices=v)
    assert bool((v[left, 0] >= v[right, 0]).all())
    assert torch.equal(sym[left], right)


def test_t_operator_matches_dense_reference_and_round_trips():
    sym = _random_sym(17, 6, seed=4)
    x_sym = torch.randn(3, 3 * 6 + 2 * 5, dtype=torch.float64)
    full = from_reduced(x_sym, sym)
    ref = (_dense_t(sym) @ x_sym.T).T.reshape(3, 17, 3)
    torch.testing.assert_close(full, ref, rtol=0, atol=1e-14)
    # Exactly symmetric, and the reduced form comes back unchanged.
    torch.testing.assert_close(reflect(full, sym), full, rtol=0, atol=1e-14)
    torch.testing.assert_close(to_reduced(full, sym), x_sym, rtol=0, atol=1e-14)


def test_to_reduced_is_the_least_squares_inverse_of_t():
    sym = _random_sym(17, 6, seed=5)
    x = torch.randn(2, 17, 3, dtype=torch.float64)
    t = _dense_t(sym)
    lstsq = torch.linalg.lstsq(t, x.reshape(2, -1).T).solution.T
    torch.testing.assert_close(to_reduced(x, sym), lstsq, rtol=0, atol=1e-12)
    torch.testing.assert_close(from_reduced(to_reduced(x, sym), sym), symmetrise_average(x, sym))


def test_reflect_is_an_involution_and_unbatched_stays_unbatched():
    sym = _random_sym(12, 4, seed=6)
    x = torch.randn(12, 3)
    y = reflect(x, sym)
    assert y.shape == (12, 3)
    torch.testing.assert_close(reflect(y, sym), x)
    # Reflection of vertex i is the mirror of its partner.
    torch.testing.assert_close(y[0], x[sym[0]] * torch.tensor([-1.0, 1.0, 1.0]))


def test_from_reduced_is_differentiable():
    sym = _random_sym(9, 3, seed=7)
    x_sym = torch.randn(3 * 3 + 2 * 3, dtype=torch.float64, requires_grad=True)
    w = torch.randn(9, 3, dtype=torch.float64)
    (from_reduced(x_sym, sym) * w).sum().backward()
    expected = _dense_t(sym).T @ w.reshape(-1)
    torch.testing.assert_close(x_sym.grad, expected)


@pytest.mark.parametrize(
    ("sym", "error", "match"),
    [
        (torch.tensor([1, 0, 0]), ParameterError, "permutation"),
        (torch.tensor([1, 2, 0]), ParameterError, "involution"),
        (torch.tensor([0, 5]), ParameterError, "range"),
        (torch.tensor([[0, 1]]), ShapeError, r"expected shape \(N,\)"),
        (torch.tensor([0.0, 1.0]), ShapeError, "integer"),
    ],
)
def test_invalid_permutations_are_rejected(sym, error, match):
    with pytest.raises(error, match=match):
        check_symmetry(sym)


def test_size_mismatches_are_rejected():
    sym = _random_sym(8, 2, seed=8)
    with pytest.raises(ShapeError, match="sym"):
        reflect(torch.zeros(9, 3), sym)
    with pytest.raises(ShapeError, match="x_sym"):
        from_reduced(torch.zeros(5), sym)
