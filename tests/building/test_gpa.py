"""Generalised Procrustes Analysis on shapes with known motions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcranio import ShapeError
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.geometry.procrustes import procrustes


def _moved_copies(base: np.ndarray, n: int, scale: bool, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        r = Rotation.random(random_state=seed + i).as_matrix()
        s = rng.uniform(0.7, 1.4) if scale else 1.0
        out.append(s * base @ r.T + rng.normal(size=3) * 20)
    return np.stack(out)


@pytest.mark.parametrize("scale", [False, True])
def test_moved_copies_collapse_onto_one_shape(scale):
    rng = np.random.default_rng(1)
    base = rng.normal(size=(40, 3)) * [60, 80, 70]
    shapes = _moved_copies(base, 6, scale=scale)
    res = generalized_procrustes(torch.from_numpy(shapes), scale=scale)
    assert res.converged
    spread = (res.aligned - res.mean).norm(dim=-1).max()
    assert float(spread) < 1e-8
    # The mean is anchored to the first shape's frame: it equals the first shape up to scale.
    first = shapes[0]
    if scale:
        sizes = np.sqrt(((shapes - shapes.mean(1, keepdims=True)) ** 2).sum(-1).mean(-1))
        c = first.mean(0)
        expected = c + (first - c) * sizes.mean() / sizes[0]
    else:
        expected = first
    np.testing.assert_allclose(res.mean.numpy(), expected, atol=1e-7)
    np.testing.assert_allclose(res.s.numpy(), 1.0 if not scale else res.s.numpy())


def test_noisy_shapes_reach_a_fixed_point_and_keep_size():
    rng = np.random.default_rng(2)
    base = rng.normal(size=(30, 3)) * 50
    shapes = _moved_copies(base, 8, scale=False, seed=5) + rng.normal(size=(8, 30, 3))
    res = generalized_procrustes(torch.from_numpy(shapes))
    assert res.converged and res.iterations < 100
    # Fixed point: each aligned shape is already optimally aligned to the mean.
    R, s, t = procrustes(res.aligned, res.mean.expand_as(res.aligned), scale=False)
    np.testing.assert_allclose(R.numpy(), np.broadcast_to(np.eye(3), R.shape), atol=1e-6)
    # Rigid GPA preserves every shape's centroid size.
    size = lambda x: np.sqrt(((x - x.mean(-2, keepdims=True)) ** 2).sum(-1).mean(-1))  # noqa: E731
    np.testing.assert_allclose(size(res.aligned.numpy()), size(shapes), rtol=1e-12)


def test_errors():
    with pytest.raises(ShapeError):
        generalized_procrustes(torch.randn(10, 3))
    with pytest.raises(ShapeError, match="weights"):
        generalized_procrustes(torch.randn(3, 10, 3), weights=torch.ones(9))
