"""The synthetic population's asymmetry level control and the surgical cohorts."""

from __future__ import annotations

import pytest
import torch

from torchcranio import ParameterError
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.synthetic import (
    asymmetric_fraction,
    asymmetry_scale,
    population,
    scaphocephaly_cohorts,
)


def test_scale_and_fraction_are_inverse():
    for f in (0.0, 0.01, 0.05, 0.1, 0.4):
        s = asymmetry_scale(f, resolution=8)
        assert asymmetric_fraction(s, resolution=8) == pytest.approx(f, abs=1e-12)
    # The default population is about 2 % asymmetric.
    assert 0.01 < asymmetric_fraction(1.0, resolution=8) < 0.04
    with pytest.raises(ParameterError, match="asymmetry_fraction"):
        asymmetry_scale(1.0, resolution=8)
    with pytest.raises(ParameterError, match="not both"):
        population(3, resolution=8, asymmetry=2.0, asymmetry_fraction=0.05)


@pytest.mark.parametrize("fraction", [0.01, 0.10])
def test_measured_asymmetry_follows_the_control(fraction):
    # The factored model's split of a sample's variance (after alignment) estimates the level;
    # with four random asymmetric coefficients per head a 200-head sample varies by ~25 %.
    pop = population(200, seed=21, resolution=8, asymmetry_fraction=fraction)
    fm = build_symmetry_factored_model(
        pop.vertices, pop.sym, pop.triangles, symmetrisation="average"
    )
    measured = fm.metadata["asymmetric_variance"] / fm.metadata["total_variance"]
    assert 0.6 * fraction < measured < 1.5 * fraction, measured


def test_cohorts_share_the_condition_and_differ_in_correction():
    groups = scaphocephaly_cohorts({"strong": 3, "mild": 2}, seed=4, resolution=8)
    assert set(groups) == {"strong", "mild"}
    assert len(groups["strong"].pre) == 3 and len(groups["mild"].pre) == 2
    for name, (lo, hi) in {"strong": (0.10, 0.35), "mild": (0.45, 0.75)}.items():
        frac = groups[name].residual / groups[name].severity
        assert bool(((frac >= lo) & (frac <= hi)).all())
    torch.testing.assert_close(groups["strong"].field, groups["mild"].field)
    with pytest.raises(ParameterError, match="no patient count"):
        scaphocephaly_cohorts({"strong": 3}, resolution=8)
