"""Projections against closed forms and OpenCV's projectPoints."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from torchcranio.camera import (
    axis_angle_to_matrix,
    intrinsic_matrix,
    pinhole_projection,
    scaled_orthographic_projection,
)
from torchcranio.errors import NonFiniteError, ParameterError, ShapeError


def _scene(b: int = 4, n: int = 20):
    g = torch.Generator().manual_seed(1)
    X = torch.randn(b, n, 3, generator=g, dtype=torch.float64) * 50
    aa = torch.randn(b, 3, generator=g, dtype=torch.float64) * 0.4
    return X, aa, axis_angle_to_matrix(aa)


def test_sop_closed_form_and_rotation_forms() -> None:
    X, aa, R = _scene()
    s = torch.tensor([0.5, 1.0, 2.0, 3.0], dtype=torch.float64)
    t = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]], dtype=torch.float64)
    want = np.einsum("bij,bnj->bni", R.numpy(), X.numpy())[..., :2] * s.numpy()[:, None, None]
    want = want + t.numpy()[:, None]
    for rot in (R, aa):
        got = scaled_orthographic_projection(X, rot, s, t)
        np.testing.assert_allclose(got.numpy(), want, atol=1e-10)
    one = scaled_orthographic_projection(X[0], R[0], 0.5, t[0])
    assert one.shape == (20, 2)
    np.testing.assert_allclose(one.numpy(), want[0], atol=1e-10)
    # A shared point set seen by a batch of cameras.
    assert scaled_orthographic_projection(X[0], R, s, t).shape == (4, 20, 2)


def test_pinhole_matches_opencv() -> None:
    X, aa, R = _scene(3)
    aa = aa.clone()
    T = torch.tensor(
        [[0.0, 0.0, 600.0], [10.0, -5.0, 700.0], [0.0, 20.0, 900.0]], dtype=torch.float64
    )
    f = torch.tensor([[800.0, 820.0], [900.0, 900.0], [1000.0, 990.0]], dtype=torch.float64)
    c = torch.tensor([[320.0, 240.0], [300.0, 200.0], [0.0, 0.0]], dtype=torch.float64)
    got = pinhole_projection(X, R, T, f, c)
    K = intrinsic_matrix(f, c)
    for i in range(3):
        want, _ = cv2.projectPoints(
            X[i].numpy(), aa[i].numpy(), T[i].numpy(), K[i].numpy(), np.zeros(5)
        )
        np.testing.assert_allclose(got[i].numpy(), want[:, 0], atol=1e-8)


def test_sop_is_the_far_limit_of_pinhole() -> None:
    # Thesis eq. 6.2: s = focal / distance; the error shrinks as depth / distance.
    X, _, R = _scene(1)
    f = 1000.0
    errs = []
    for dist in (1e4, 1e5):
        T = torch.tensor([0.0, 0.0, dist], dtype=torch.float64)
        pin = pinhole_projection(X[0], R[0], T, f)
        sop = scaled_orthographic_projection(X[0], R[0], f / dist, torch.zeros(2))
        errs.append(float((pin - sop).abs().max() / sop.abs().max()))
    assert errs[1] < errs[0] / 5 and errs[1] < 5e-3


def test_gradients_flow() -> None:
    X, aa, _ = _scene(1, 5)
    aa = aa.clone().requires_grad_(True)
    s = torch.tensor([1.5], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda a, sc: scaled_orthographic_projection(X, a, sc, torch.zeros(2)), (aa, s)
    )


def test_errors() -> None:
    X, _, R = _scene()
    with pytest.raises(ShapeError, match="points"):
        scaled_orthographic_projection(torch.zeros(5, 2), R[0], 1.0, torch.zeros(2))
    with pytest.raises(ShapeError, match="batch"):
        scaled_orthographic_projection(X, R[:2], 1.0, torch.zeros(2))
    with pytest.raises(ShapeError, match="translation"):
        scaled_orthographic_projection(X, R, 1.0, torch.zeros(3))
    with pytest.raises(NonFiniteError):
        scaled_orthographic_projection(X, R, float("nan"), torch.zeros(2))
    with pytest.raises(ParameterError):
        pinhole_projection(X, 2 * torch.eye(3), torch.zeros(3), 1.0)
