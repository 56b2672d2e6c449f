"""ECN and GPA alignment of corresponding profiles."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.profiles import align_profiles, ecn_align, profile_layout, resample_profile


def _similar(p: torch.Tensor, angle: float, s: float, t) -> torch.Tensor:
    c, si = math.cos(angle), math.sin(angle)
    r = torch.tensor([[c, -si], [si, c]], dtype=p.dtype)
    return s * p @ r.T + torch.tensor(t, dtype=p.dtype)


@pytest.fixture(scope="module")
def side_profiles(heads):
    _, outlines, _ = heads
    lay = profile_layout("side", 120)
    return torch.stack([resample_profile(o["side"], None, layout=lay) for o in outlines[:6]]), lay


def test_ecn_frame_is_similarity_invariant(side_profiles):
    x, lay = side_profiles
    ref = ecn_align(x, lay, scale=True)
    moved = torch.stack(
        [_similar(p, 0.1 * k - 0.2, 0.8 + 0.1 * k, (5.0 * k, -3.0)) for k, p in enumerate(x)]
    )
    again = ecn_align(moved, lay, scale=True, direction=ref.direction, size=ref.size)
    np.testing.assert_allclose(again.aligned.numpy(), ref.aligned.numpy(), atol=1e-3)


def test_ecn_puts_centre_at_origin_and_nasion_on_the_direction(side_profiles):
    x, lay = side_profiles
    res = ecn_align(x, lay, scale=True, direction=(1.0, 0.0), size=100.0)
    nasion = res.aligned[:, lay.landmarks["nasion"]]
    np.testing.assert_allclose(nasion[:, 0].numpy(), 100.0, atol=1e-6)
    np.testing.assert_allclose(nasion[:, 1].numpy(), 0.0, atol=1e-6)
    # The ellipse refitted to the aligned cranial points is centred at the origin.
    again = ecn_align(res.aligned, lay, scale=False, direction=(1.0, 0.0))
    np.testing.assert_allclose(again.centre.numpy(), 0.0, atol=1e-3)
    unscaled = ecn_align(x, lay, scale=False)
    np.testing.assert_allclose(unscaled.s.numpy(), 1.0)


def test_gpa_alignment_removes_similarities(side_profiles):
    x, lay = side_profiles
    base = x[:1].expand(4, -1, -1)
    moved = torch.stack([_similar(base[k], 0.2 * k, 1.0 + 0.05 * k, (k, 2 * k)) for k in range(4)])
    out = align_profiles(moved, lay, "gpa", scale=True)
    np.testing.assert_allclose(out.numpy(), out[:1].expand(4, -1, -1).numpy(), atol=1e-6)


def test_alignment_errors(side_profiles):
    x, lay = side_profiles
    with pytest.raises(ShapeError, match="layout"):
        ecn_align(x[:, :100], lay)
    with pytest.raises(ParameterError, match="method"):
        align_profiles(x, lay, "icp")
