"""Nearest and mutual nearest neighbours against scipy's cKDTree and a dense reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry import (
    NearestNeighbourIndex,
    mutual_nearest_neighbours,
    nearest_neighbours,
)


@pytest.mark.parametrize("method", ["torch", "kdtree", "auto"])
@pytest.mark.parametrize("k", [1, 4])
def test_matches_ckdtree(method, k):
    g = torch.Generator().manual_seed(1)
    q = torch.randn(700, 3, dtype=torch.float64, generator=g)
    p = torch.randn(900, 3, dtype=torch.float64, generator=g)
    d, i = nearest_neighbours(q, p, k=k, method=method)
    rd, ri = cKDTree(p.numpy()).query(q.numpy(), k=k)
    assert i.shape == ((700,) if k == 1 else (700, k))
    assert np.array_equal(i.numpy(), ri)
    np.testing.assert_allclose(d.numpy(), rd, atol=1e-12)


def test_batched_and_shared_points():
    g = torch.Generator().manual_seed(2)
    q = torch.randn(3, 200, 2, generator=g)
    p = torch.randn(3, 150, 2, generator=g)
    for method in ("torch", "kdtree"):
        d, i = nearest_neighbours(q, p, method=method)
        assert d.shape == (3, 200) and i.dtype == torch.int64
        for b in range(3):
            ref = torch.cdist(q[b], p[b]).argmin(1)
            assert torch.equal(i[b], ref)
        # An unbatched point set is shared across the batch of queries.
        _, i0 = nearest_neighbours(q, p[0], method=method)
        assert torch.equal(i0[1], torch.cdist(q[1], p[0]).argmin(1))


def test_distances_are_differentiable():
    q = torch.randn(20, 3, dtype=torch.float64, requires_grad=True)
    p = torch.randn(30, 3, dtype=torch.float64, requires_grad=True)
    for method in ("torch", "kdtree"):
        d, i = nearest_neighbours(q, p, method=method)
        (gq, gp) = torch.autograd.grad(d.sum(), (q, p))
        unit = (q - p[i]) / d.unsqueeze(1)
        assert torch.allclose(gq, unit.detach())
        assert torch.allclose(gp.sum(0), -unit.detach().sum(0))


def test_index_reuse():
    g = torch.Generator().manual_seed(3)
    p = torch.randn(500, 3, dtype=torch.float64, generator=g)
    index = NearestNeighbourIndex(p)
    for _ in range(2):
        q = torch.randn(100, 3, dtype=torch.float64, generator=g)
        d, i = index.query(q)
        d2, i2 = nearest_neighbours(q, p, method="torch")
        assert torch.equal(i, i2) and torch.allclose(d, d2)
    d, i = index.query(torch.randn(2, 50, 3, dtype=torch.float64, generator=g), k=3)
    assert i.shape == (2, 50, 3)


def test_mutual_nearest_neighbours_against_dense_reference():
    g = torch.Generator().manual_seed(4)
    a = torch.randn(2, 300, 3, dtype=torch.float64, generator=g)
    b = torch.randn(2, 250, 3, dtype=torch.float64, generator=g)
    mask, index, dist = mutual_nearest_neighbours(a, b)
    for k in range(2):
        D = torch.cdist(a[k], b[k])
        ab, ba = D.argmin(1), D.argmin(0)
        ref = ba[ab] == torch.arange(300)
        assert torch.equal(mask[k], ref) and torch.equal(index[k], ab)
        assert 0 < int(ref.sum()) < 250
    m2, _, _ = mutual_nearest_neighbours(a[0], b[0], max_distance=0.2)
    assert torch.equal(m2, mask[0] & (dist[0] <= 0.2))


def test_mutual_pairs_ignore_missing_region():
    # A copy of a point set with half of it removed: every remaining point is paired to itself.
    g = torch.Generator().manual_seed(5)
    a = torch.rand(400, 3, dtype=torch.float64, generator=g)
    keep = a[:, 0] < 0.5
    mask, index, dist = mutual_nearest_neighbours(a, a[keep])
    assert torch.equal(mask, keep)
    assert torch.allclose(dist[keep], torch.zeros(int(keep.sum()), dtype=torch.float64))


def test_bad_inputs():
    with pytest.raises(ShapeError, match="dimensions differ"):
        nearest_neighbours(torch.zeros(4, 3), torch.zeros(5, 2))
    with pytest.raises(ShapeError, match="batch sizes"):
        nearest_neighbours(torch.zeros(2, 4, 3), torch.zeros(3, 5, 3))
    with pytest.raises(ParameterError, match="k"):
        nearest_neighbours(torch.zeros(4, 3), torch.zeros(5, 3), k=6)
    with pytest.raises(ParameterError, match="method"):
        nearest_neighbours(torch.zeros(4, 3), torch.zeros(5, 3), method="faiss")
    with pytest.raises(ParameterError, match="max_distance"):
        mutual_nearest_neighbours(torch.zeros(4, 3), torch.zeros(5, 3), max_distance=-1.0)


def test_float32_far_from_origin():
    # Coordinates ~1 m from the origin in float32: the brute-force pass centres first and still
    # finds the exact neighbours.
    g = torch.Generator().manual_seed(6)
    p = (torch.randn(400, 3, generator=g) * 20 + 1000).float()
    q = (torch.randn(300, 3, generator=g) * 20 + 1000).float()
    d, i = nearest_neighbours(q, p, method="torch")
    rd, ri = cKDTree(p.double().numpy()).query(q.double().numpy())
    assert d.dtype == torch.float32
    assert np.array_equal(i.numpy(), ri)
    np.testing.assert_allclose(d.double().numpy(), rd, atol=1e-4)
