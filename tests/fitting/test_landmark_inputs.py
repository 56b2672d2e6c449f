"""Landmark fits on degenerate landmarks and at extreme coordinate scales.

Degenerate landmarks used to return s = 0 and extreme scales used to lose accuracy at 1e8:
normalised internally, the fit is scale-equivariant.
"""

from __future__ import annotations

import pytest
import torch

from tests.fitting.conftest import random_model, synth_2d
from torchcranio import fit_landmarks_2d, fit_landmarks_3d
from torchcranio.errors import DegenerateInputError

IDS = torch.arange(0, 300, 5)


def test_identical_landmarks_are_an_error_naming_the_argument():
    m = random_model()
    with pytest.raises(DegenerateInputError, match="^landmarks: all 60 observed landmarks"):
        fit_landmarks_2d(m, torch.full((60, 2), 5.0), IDS)
    with pytest.raises(DegenerateInputError, match="^landmarks: all 60 observed landmarks"):
        fit_landmarks_3d(m, torch.full((60, 3), 5.0), IDS)
    x = torch.randn(2, 60, 2, dtype=torch.float64) * 50
    x[1] = 3.0
    with pytest.raises(DegenerateInputError, match="batch element 1"):
        fit_landmarks_2d(m, x, IDS)


@pytest.mark.parametrize("scale", [1e8, 1e-6])
def test_2d_fit_is_scale_equivariant(scale):
    m = random_model()
    x, c, *_ = synth_2d(m, IDS, 6, noise=0.5)
    ref = fit_landmarks_2d(m, x, IDS, prior=1.0)
    got = fit_landmarks_2d(m, x * scale, IDS, prior=scale**2)
    assert bool(got.converged.all())
    torch.testing.assert_close(got.coeffs, ref.coeffs, rtol=0, atol=1e-6)
    torch.testing.assert_close(got.R, ref.R, rtol=0, atol=1e-8)
    torch.testing.assert_close(got.s / scale, ref.s, rtol=1e-8, atol=0)
    torch.testing.assert_close(got.t / scale, ref.t, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(got.reprojection_error / scale, ref.reprojection_error)
    torch.testing.assert_close(got.points / scale, ref.points, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("scale", [True, False])
def test_3d_fit_far_from_the_origin(scale):
    m = random_model()
    X = m(torch.randn(4, m.n_components, dtype=torch.float64))[:, IDS]
    shift = torch.tensor([1e7, -2e7, 3e7], dtype=torch.float64)
    ref = fit_landmarks_3d(m, X, IDS, prior=1.0, scale=scale)
    got = fit_landmarks_3d(m, X + shift, IDS, prior=1.0, scale=scale)
    torch.testing.assert_close(got.coeffs, ref.coeffs, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.t - shift, ref.t, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.rms_error, ref.rms_error, rtol=1e-6, atol=1e-9)
