"""Camera layers: same numbers as the functions, trainable parameters."""

from __future__ import annotations

import pytest
import torch

from torchcranio.camera import (
    PinholeCamera,
    ScaledOrthographicCamera,
    axis_angle_to_matrix,
    pinhole_projection,
    scaled_orthographic_projection,
)
from torchcranio.errors import ParameterError, ShapeError


def test_sop_module_matches_function_and_trains() -> None:
    g = torch.Generator().manual_seed(0)
    X = torch.randn(2, 15, 3, generator=g, dtype=torch.float64) * 40
    aa = torch.tensor([[0.1, 0.4, -0.2], [0.0, -0.3, 0.1]], dtype=torch.float64)
    cam = ScaledOrthographicCamera(
        aa, scale=[1.5, 2.0], translation=[[1.0, 2.0], [3.0, 4.0]], dtype=torch.float64
    )
    want = scaled_orthographic_projection(X, aa, torch.tensor([1.5, 2.0]), cam.t.detach())
    torch.testing.assert_close(cam(X), want)
    torch.testing.assert_close(cam.R, axis_angle_to_matrix(aa))
    # Gauss-Newton-free check that the layer is trainable: LBFGS recovers the camera.
    target = want.detach()
    fresh = ScaledOrthographicCamera(scale=1.0, batch_size=2, dtype=torch.float64)
    opt = torch.optim.LBFGS(fresh.parameters(), max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = (fresh(X) - target).square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    torch.testing.assert_close(
        fresh.s.detach(), torch.tensor([1.5, 2.0], dtype=torch.float64), atol=1e-5, rtol=0
    )


def test_pinhole_module_matches_function() -> None:
    g = torch.Generator().manual_seed(1)
    X = torch.randn(3, 10, 3, generator=g) * 30
    cam = PinholeCamera(
        torch.eye(3).expand(3, 3, 3),
        translation=[0.0, 0.0, 500.0],
        focal=[800.0, 810.0],
        principal_point=[320.0, 240.0],
    )
    want = pinhole_projection(
        X,
        torch.eye(3),
        torch.tensor([0.0, 0.0, 500.0]),
        torch.tensor([800.0, 810.0]),
        torch.tensor([320.0, 240.0]),
    )
    torch.testing.assert_close(cam(X), want)
    assert cam.K.shape == (3, 3, 3)


def test_module_errors() -> None:
    with pytest.raises(ParameterError, match="scale"):
        ScaledOrthographicCamera(scale=-1.0)
    with pytest.raises(ShapeError, match="batch sizes"):
        ScaledOrthographicCamera(torch.zeros(2, 3), scale=[1.0, 2.0, 3.0])
    cam = ScaledOrthographicCamera(batch_size=2)
    with pytest.raises(ShapeError, match="points"):
        cam(torch.zeros(3, 4, 3))
