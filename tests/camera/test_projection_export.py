"""The projections trace with a dynamic batch (ONNX export of networks that end in a camera)."""

from __future__ import annotations

import warnings

import torch

from torchcranio.camera import (
    axis_angle_to_matrix,
    pinhole_projection,
    scaled_orthographic_projection,
)


def _project(points: torch.Tensor, axis_angle: torch.Tensor, log_scale: torch.Tensor, t):
    return scaled_orthographic_projection(points, axis_angle, log_scale.exp(), t)


def test_scaled_orthographic_projection_traces_with_a_dynamic_batch():
    gen = torch.Generator().manual_seed(0)

    def inputs(b: int):
        return (
            torch.randn(b, 6, 3, generator=gen),
            0.5 * torch.randn(b, 3, generator=gen),
            0.1 * torch.randn(b, generator=gen),
            torch.randn(b, 2, generator=gen),
        )

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about the value checks
        traced = torch.jit.trace(_project, inputs(4))
    pts, aa, ls, t = inputs(7)  # another batch size than the traced one
    got = traced(pts, aa, ls, t)
    # Reference: eq. 6.3 written out, s · (X @ R.T)[..., :2] + t.
    R = axis_angle_to_matrix(aa)
    want = ls.exp()[:, None, None] * (pts @ R.transpose(1, 2))[..., :2] + t[:, None]
    assert got.shape == (7, 6, 2)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def _pinhole(points: torch.Tensor, axis_angle: torch.Tensor, T: torch.Tensor, f: torch.Tensor):
    return pinhole_projection(points, axis_angle, T, f, torch.tensor([320.0, 240.0]))


def test_pinhole_projection_traces_with_a_dynamic_batch():
    gen = torch.Generator().manual_seed(1)

    def inputs(b: int):
        return (
            torch.randn(b, 5, 3, generator=gen),
            0.3 * torch.randn(b, 3, generator=gen),
            torch.tensor([0.0, 0.0, 20.0]) + torch.randn(b, 3, generator=gen),
            500.0 + 10 * torch.rand(b, 2, generator=gen),
        )

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(_pinhole, inputs(4))  # (3, 3) would read as a matrix
    pts, aa, T, f = inputs(6)
    got = traced(pts, aa, T, f)
    xc = pts @ axis_angle_to_matrix(aa).transpose(1, 2) + T[:, None]
    want = f[:, None] * xc[..., :2] / xc[..., 2:] + torch.tensor([320.0, 240.0])
    assert got.shape == (6, 5, 2)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-4)
