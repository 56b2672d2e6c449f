"""Procrustes fits against synthetic ground truth and a direct optimisation over rotations."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import torch
from scipy.spatial.transform import Rotation

from torchcranio import DegenerateInputError, ShapeError
from torchcranio.geometry.procrustes import apply_similarity, procrustes, procrustes_align


def _random_similarity(seed: int, d: int = 3):
    rng = np.random.default_rng(seed)
    if d == 3:
        r = Rotation.random(random_state=seed).as_matrix()
    else:
        a = rng.uniform(-np.pi, np.pi)
        r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return r, rng.uniform(0.5, 2.0), rng.normal(size=d) * 10


@pytest.mark.parametrize("d", [2, 3])
def test_recovers_a_known_similarity(d):
    rng = np.random.default_rng(0)
    src = rng.normal(size=(30, d)) * 20
    r, s, t = _random_similarity(1, d)
    tgt = s * src @ r.T + t
    R, s_hat, t_hat = procrustes(torch.from_numpy(src), torch.from_numpy(tgt))
    np.testing.assert_allclose(R.numpy(), r, atol=1e-10)
    np.testing.assert_allclose(float(s_hat), s, rtol=1e-10)
    np.testing.assert_allclose(t_hat.numpy(), t, atol=1e-9)
    out = apply_similarity(torch.from_numpy(src), R, s_hat, t_hat)
    np.testing.assert_allclose(out.numpy(), tgt, atol=1e-9)


def test_batched_rigid_and_weighted():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(4, 25, 3))
    rots, ts = [], []
    tgt = np.empty_like(src)
    for b in range(4):
        r, _, t = _random_similarity(10 + b)
        rots.append(r)
        ts.append(t)
        tgt[b] = src[b] @ r.T + t
    # Corrupt five points, then give them zero weight: the fit must ignore them.
    tgt[:, :5] += rng.normal(size=(4, 5, 3)) * 50
    w = np.ones(25)
    w[:5] = 0
    R, s, t = procrustes(torch.from_numpy(src), torch.from_numpy(tgt), scale=False, weights=w)
    assert R.shape == (4, 3, 3) and s.shape == (4,) and t.shape == (4, 3)
    np.testing.assert_allclose(s.numpy(), 1.0)
    np.testing.assert_allclose(R.numpy(), np.stack(rots), atol=1e-10)
    np.testing.assert_allclose(t.numpy(), np.stack(ts), atol=1e-9)
    aligned = procrustes_align(torch.from_numpy(src), torch.from_numpy(tgt), False, w)
    np.testing.assert_allclose(aligned.numpy()[:, 5:], tgt[:, 5:], atol=1e-9)


def test_never_returns_a_reflection_and_is_optimal():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(20, 3)) * [5, 3, 1]
    tgt = src * [-1, 1, 1] + rng.normal(size=(20, 3)) * 0.1  # a mirror image
    R, s, t = procrustes(torch.from_numpy(src), torch.from_numpy(tgt), scale=False)
    assert abs(float(torch.linalg.det(R)) - 1) < 1e-12

    def cost(rotvec):
        rot = Rotation.from_rotvec(rotvec[:3]).as_matrix()
        return np.square(tgt - (src @ rot.T + rotvec[3:])).sum()

    best = min(
        scipy.optimize.minimize(
            cost, np.r_[Rotation.random(random_state=i).as_rotvec(), 0, 0, 0], method="BFGS"
        ).fun
        for i in range(12)
    )
    ours = np.square(tgt - (src @ R.numpy().T + t.numpy())).sum()
    assert ours <= best + 1e-6


def test_errors():
    with pytest.raises(DegenerateInputError):
        procrustes(torch.ones(5, 3), torch.randn(5, 3))
    with pytest.raises(ShapeError, match="target"):
        procrustes(torch.randn(5, 3), torch.randn(6, 3))
    with pytest.raises(ShapeError, match="weights"):
        procrustes(torch.randn(5, 3), torch.randn(5, 3), weights=torch.ones(4))
