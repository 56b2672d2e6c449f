"""Linear camera estimates: exact on noise-free data, identical to eos on noisy data."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.camera import (
    axis_angle_to_matrix,
    estimate_affine_camera,
    estimate_scaled_orthographic,
    nearest_scaled_orthographic,
    scaled_orthographic_projection,
)
from torchcranio.errors import DegenerateInputError, ShapeError


def _data(b: int = 4, n: int = 30, noise: float = 0.0):
    g = torch.Generator().manual_seed(7)
    X = torch.randn(n, 3, generator=g, dtype=torch.float64) * torch.tensor(
        [70.0, 90.0, 40.0], dtype=torch.float64
    )
    R = axis_angle_to_matrix(torch.randn(b, 3, generator=g, dtype=torch.float64) * 0.6)
    s = 1 + torch.rand(b, generator=g, dtype=torch.float64) * 3
    t = torch.randn(b, 2, generator=g, dtype=torch.float64) * 100
    x = scaled_orthographic_projection(X, R, s, t)
    return X, R, s, t, x + noise * torch.randn(x.shape, generator=g, dtype=torch.float64)


def test_noise_free_recovery() -> None:
    X, R, s, t, x = _data()
    cam = estimate_scaled_orthographic(x, X)
    torch.testing.assert_close(cam.R, R, atol=1e-10, rtol=0)
    torch.testing.assert_close(cam.s, s, atol=1e-10, rtol=0)
    torch.testing.assert_close(cam.t, t, atol=1e-8, rtol=0)
    M, tt = estimate_affine_camera(x[0], X)
    torch.testing.assert_close(M, s[0] * R[0, :2], atol=1e-10, rtol=0)


def test_nearest_sop_is_a_proper_rotation() -> None:
    g = torch.Generator().manual_seed(0)
    M = torch.randn(10, 2, 3, generator=g, dtype=torch.float64)
    R, s, _ = nearest_scaled_orthographic(M, torch.zeros(2, dtype=torch.float64))
    eye = torch.eye(3, dtype=torch.float64)
    assert float((R.transpose(1, 2) @ R - eye).abs().max()) < 1e-12
    assert torch.allclose(torch.linalg.det(R), torch.ones(10, dtype=torch.float64))
    torch.testing.assert_close(s, 0.5 * M.norm(dim=-1).sum(-1))


def test_zero_weights_drop_points() -> None:
    X, _, _, _, x = _data(noise=2.0)
    w = torch.ones(30, dtype=torch.float64)
    w[::3] = 0
    a = estimate_scaled_orthographic(x, X, weights=w)
    b = estimate_scaled_orthographic(x[:, w > 0], X[w > 0])
    for u, v in zip(a, b):
        torch.testing.assert_close(u, v)


def test_matches_eos() -> None:
    eos = pytest.importorskip("eos")
    X, _, _, _, x = _data(noise=3.0)
    cam = estimate_scaled_orthographic(x, X)
    for i in range(x.shape[0]):
        img = [np.asarray(p, dtype=np.float32).reshape(2, 1) for p in x[i].numpy()]
        mp = [np.asarray([*p, 1.0], dtype=np.float32).reshape(4, 1) for p in X.numpy()]
        ref = eos.fitting.estimate_orthographic_projection_linear(img, mp, False, 0)
        np.testing.assert_allclose(cam.R[i].numpy(), np.asarray(ref.R), atol=2e-4)
        np.testing.assert_allclose(float(cam.s[i]), ref.s, rtol=2e-4)
        np.testing.assert_allclose(cam.t[i].numpy(), ref.s * np.array([ref.tx, ref.ty]), atol=2e-2)


def test_degenerate_inputs() -> None:
    X, _, _, _, x = _data()
    flat = X.clone()
    flat[:, 2] = 0
    with pytest.raises(DegenerateInputError, match="plane"):
        estimate_scaled_orthographic(x, flat)
    with pytest.raises(DegenerateInputError, match="at least 4"):
        estimate_scaled_orthographic(x[:, :3], X[:3])
    with pytest.raises(ShapeError):
        estimate_scaled_orthographic(x[:, :10], X)
