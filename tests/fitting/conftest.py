"""Small random linear models and synthetic observations for the fitting tests."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest
import torch

from torchcranio import LinearModel
from torchcranio.camera import axis_angle_to_matrix


def random_model(n: int = 300, k: int = 12, seed: int = 0, dtype=torch.float64) -> LinearModel:
    """A head-sized random shape model: ellipsoid mean, orthonormal components by QR."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=dtype)
    mean = d / d.norm(dim=1, keepdim=True) * torch.tensor([75.0, 100.0, 90.0], dtype=dtype)
    q, _ = torch.linalg.qr(torch.randn(3 * n, k, generator=g, dtype=dtype))
    sd = 3.0 * math.sqrt(n) / torch.arange(1, k + 1, dtype=dtype)  # a few mm per vertex
    return LinearModel(mean, q.T.reshape(k, n, 3), sd, dtype=dtype)


def synth_2d(
    model: LinearModel,
    ids: torch.Tensor,
    b: int,
    seed: int = 1,
    noise: float = 0.0,
    angles: torch.Tensor | None = None,
):
    """Landmarks ``s · (X @ R.T)[:, :2] + t`` of random model shapes; returns (x, c, R, s, t)."""
    g = torch.Generator().manual_seed(seed)
    dt = model.dtype
    c = torch.randn(b, model.n_components, generator=g, dtype=dt)
    if angles is None:
        angles = (torch.rand(b, 3, generator=g, dtype=dt) * 2 - 1) * 0.6
    R = axis_angle_to_matrix(angles.to(dt))
    s = 1 + torch.rand(b, generator=g, dtype=dt) * 2
    t = torch.randn(b, 2, generator=g, dtype=dt) * 100 + 300
    X = model(c)[:, ids]
    x = s[:, None, None] * (X @ R.transpose(1, 2))[..., :2] + t[:, None]
    return x + noise * torch.randn(x.shape, generator=g, dtype=dt), c, R, s, t


@pytest.fixture
def make_model() -> Callable[..., LinearModel]:
    return random_model


@pytest.fixture
def make_2d() -> Callable:
    return synth_2d
