"""The projections trace with a dynamic batch (ONNX export of networks that end in a camera)."""

from __future__ import annotations

import warnings

import torch

from torchcranio.camera import axis_angle_to_matrix, scaled_orthographic_projection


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
