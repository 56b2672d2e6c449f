"""Rotation conversions against scipy's Rotation (an independent implementation)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcranio.camera import (
    as_rotation_matrix,
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quaternion,
)
from torchcranio.errors import NonFiniteError, ParameterError, ShapeError


def _rotvecs(n: int = 16) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    v = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return (
        v / v.norm(dim=1, keepdim=True) * torch.linspace(0.0, 3.1, n, dtype=torch.float64)[:, None]
    )


def test_axis_angle_matches_scipy() -> None:
    v = _rotvecs()
    want = Rotation.from_rotvec(v.numpy()).as_matrix()
    np.testing.assert_allclose(as_rotation_matrix(v).numpy(), want, atol=1e-12)
    np.testing.assert_allclose(axis_angle_to_matrix(v).numpy(), want, atol=1e-12)


def test_quaternion_matches_scipy_and_round_trips() -> None:
    v = _rotvecs()
    q_xyzw = Rotation.from_rotvec(v.numpy()).as_quat()
    q_wxyz = torch.from_numpy(np.roll(q_xyzw, 1, axis=1))
    R = as_rotation_matrix(q_wxyz * 2.5)  # normalised first
    np.testing.assert_allclose(R.numpy(), Rotation.from_quat(q_xyzw).as_matrix(), atol=1e-12)
    q_back = matrix_to_quaternion(R)
    sign = torch.sign((q_back * q_wxyz).sum(-1, keepdim=True))
    np.testing.assert_allclose((q_back * sign).numpy(), q_wxyz.numpy(), atol=1e-9)
    np.testing.assert_allclose(matrix_to_axis_angle(R).numpy(), v.numpy(), atol=1e-7)


def test_matrix_passes_through_and_kind_disambiguates() -> None:
    R = axis_angle_to_matrix(_rotvecs(4))
    assert torch.equal(as_rotation_matrix(R), R)
    three = torch.tensor([[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.3]], dtype=torch.float64)
    assert as_rotation_matrix(three, kind="axis_angle").shape == (3, 3, 3)


def test_orthonormal_with_finite_gradient_at_zero() -> None:
    v = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    R = axis_angle_to_matrix(v)
    R.sum().backward()
    assert torch.isfinite(v.grad).all()
    v = _rotvecs()
    R = axis_angle_to_matrix(v)
    eye = torch.eye(3, dtype=torch.float64)
    assert float((R.transpose(1, 2) @ R - eye).abs().max()) < 1e-14
    assert torch.allclose(torch.linalg.det(R), torch.ones(len(v), dtype=torch.float64))


def test_errors() -> None:
    with pytest.raises(ShapeError, match="rotation"):
        as_rotation_matrix(torch.zeros(5))
    with pytest.raises(ParameterError, match="reflection"):
        as_rotation_matrix(torch.diag(torch.tensor([1.0, 1.0, -1.0])))
    with pytest.raises(ParameterError, match="orthonormal"):
        as_rotation_matrix(2 * torch.eye(3))
    with pytest.raises(NonFiniteError):
        as_rotation_matrix(torch.tensor([float("nan"), 0.0, 0.0]))
    with pytest.raises(ParameterError, match="norm 0"):
        as_rotation_matrix(torch.zeros(4))
    with pytest.raises(ParameterError, match="kind"):
        as_rotation_matrix(torch.zeros(3), kind="euler")
    with pytest.raises(ShapeError):
        as_rotation_matrix(torch.zeros(4), kind="axis_angle")
