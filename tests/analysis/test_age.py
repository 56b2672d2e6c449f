"""Age regression: known linear growth, the spline basis, the population's growth law.

A known linear growth recovered, the spline basis against scipy, the synthetic population's growth
law recovered, and age from shape.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.interpolate
import torch

from torchcranio import LinearModel, ParameterError
from torchcranio.analysis import (
    AgeRegression,
    age_cross_validation,
    coefficients,
    growth_sequence,
    measurements,
    natural_spline_basis,
)
from torchcranio.building.build import build_model
from torchcranio.synthetic import growth_factors, population
from torchcranio.synthetic.population import _cached_weights, grow


def _linear_data(seed: int, n: int = 400, k: int = 6, noise: float = 0.3):
    rng = np.random.default_rng(seed)
    model = LinearModel(
        torch.zeros(20, 3), torch.eye(60)[:k].reshape(k, 20, 3), torch.ones(k), dtype=torch.float64
    )
    ages = rng.uniform(0.0, 80.0, n)
    sex = rng.integers(0, 2, n)
    intercept = rng.normal(size=k)
    slope = rng.normal(size=k) * 0.05  # SD per year
    sex_effect = rng.normal(size=k)
    b = intercept + ages[:, None] * slope + sex[:, None] * sex_effect
    b = b + noise * rng.normal(size=b.shape)
    return model, ages, sex, b, (intercept, slope, sex_effect)


def test_linear_growth_is_recovered():
    model, ages, sex, b, (c0, c1, cs) = _linear_data(0)
    reg = AgeRegression(model, basis="linear").fit(torch.from_numpy(b), ages, sex)
    # Standard error of the slope: noise / (sqrt(n) · SD(age)) ≈ 0.3 / (20 · 23) ≈ 6.5e-4.
    for age in (0.0, 40.0, 80.0):
        for s in (0, 1):
            want = c0 + age * c1 + s * cs
            np.testing.assert_allclose(reg.predict(age, sex=s).numpy(), want, atol=0.08)
    slope = (reg.predict(80.0, sex=0) - reg.predict(0.0, sex=0)).numpy() / 80.0
    np.testing.assert_allclose(slope, c1, atol=3e-3)
    # Unbatched in, unbatched out; (n,) ages give (n, K).
    assert reg.predict(10.0).shape == (6,) and reg.predict([1.0, 2.0, 3.0]).shape == (3, 6)
    # Noise-free data: the inverse recovers the age to the grid step.
    exact = c0 + ages[:, None] * c1 + sex[:, None] * cs
    reg_exact = AgeRegression(model).fit(torch.from_numpy(exact), ages, sex)
    est = reg_exact.estimate_age(torch.from_numpy(exact[:50]), sex=sex[:50]).numpy()
    np.testing.assert_allclose(est, ages[:50], atol=0.051)


def test_spline_on_linear_truth_is_linear():
    model, ages, sex, b, (c0, c1, cs) = _linear_data(1, noise=0.0)
    reg = AgeRegression(model, basis="spline").fit(torch.from_numpy(b), ages, sex)
    assert reg.n_knots_ in reg.knot_choices and reg.age_scale_ == "linear"
    assert {k for _, k in reg.cv_errors_} <= set(reg.knot_choices)
    assert {sc for sc, _ in reg.cv_errors_} == {"linear", "log"}
    for age in (3.0, 33.0, 77.0):
        np.testing.assert_allclose(reg.predict(age, sex=1).numpy(), c0 + age * c1 + cs, atol=1e-8)


def test_natural_spline_basis_spans_scipys_natural_spline():
    knots = np.array([0.0, 2.0, 5.0, 11.0, 20.0, 45.0, 80.0])
    rng = np.random.default_rng(5)
    values = rng.normal(size=knots.size)
    ref = scipy.interpolate.CubicSpline(knots, values, bc_type="natural")
    x = np.linspace(0.0, 80.0, 500)
    basis = natural_spline_basis(x, knots)
    assert basis.shape == (500, knots.size)
    coef, *_ = np.linalg.lstsq(basis, ref(x), rcond=None)
    np.testing.assert_allclose(basis @ coef, ref(x), atol=1e-8)
    # Linear beyond the boundary knots.
    out = natural_spline_basis(np.array([90.0, 100.0, 110.0]), knots)
    np.testing.assert_allclose(out[2] - out[1], out[1] - out[0], atol=1e-8)


def test_growth_law_of_the_synthetic_population_is_recovered(tmp_path):
    # The mean head at (age, sex) is the template grown by growth_factors(age, sex): the
    # regression's heads must measure like it. Stated tolerance: 5 % at every age from 1 to 80
    # years, both sexes (benchmarks/age_growth.py, 600 heads: median 2 %, worst 3 % over fresh
    # populations; 300 heads here).
    pop = population(300, seed=60, resolution=10, age_range=(0.0, 90.0), child_fraction=0.5)
    t = pop.template
    model = build_model(
        pop.vertices, triangles=pop.triangles, landmarks=pop.landmarks, dtype=torch.float64
    )
    c = coefficients(model, pop.vertices)[0]
    reg = AgeRegression(model, basis="spline").fit(c, pop.age, pop.sex)
    ages = np.array([1.0, 3.0, 6.0, 10.0, 14.0, 18.0, 25.0, 40.0, 60.0, 80.0])
    worst = 0.0
    for s in (0, 1):
        got = measurements(reg.heads(ages, sex=[s] * len(ages)), t.landmarks, triangles=t.triangles)
        truth = grow(
            t.vertices.numpy()[None].repeat(len(ages), 0),
            _cached_weights(10),
            growth_factors(ages, np.full(len(ages), s)),
        )
        want = measurements(torch.from_numpy(truth), t.landmarks, triangles=t.triangles)
        for name in (
            "cranial_length",
            "head_circumference",
            "upper_facial_depth",
            "lower_facial_depth",
        ):
            worst = max(worst, float(((got[name] - want[name]) / want[name]).abs().max()))
    assert worst < 0.05, worst
    # The linear basis cannot follow a saturating growth curve (reported, not hidden).
    lin = AgeRegression(model, basis="linear").fit(c, pop.age, pop.sex)
    young = measurements(lin.heads(1.0, sex=0), t.landmarks, triangles=t.triangles)
    truth1 = grow(t.vertices.numpy()[None], _cached_weights(10), growth_factors([1.0], [0]))
    ref1 = measurements(torch.from_numpy(truth1[0]), t.landmarks, triangles=t.triangles)
    assert float(young["cranial_length"] / ref1["cranial_length"]) > 1.08
    # Age from shape: children's ages are well determined, cross-validated.
    cv = age_cross_validation(model, c, pop.age, pop.sex, basis="spline", folds=3)
    assert cv.by_group["0-12"][0] < 4.0, cv.by_group
    img = growth_sequence(reg, ages=(2, 20, 80), path=tmp_path / "growth.png", size=64)
    assert img.shape[1] > 3 * 64 and (tmp_path / "growth.png").is_file()


def test_bad_input():
    model, ages, sex, b, _ = _linear_data(2, n=30)
    with pytest.raises(ParameterError, match="basis"):
        AgeRegression(model, basis="cubic")
    with pytest.raises(ParameterError, match="fit"):
        AgeRegression(model).predict(3.0)
    with pytest.raises(ParameterError, match="M/F"):
        AgeRegression(model).fit(torch.from_numpy(b), ages, ["X"] * 30)
    with pytest.raises(ParameterError, match="ages"):
        AgeRegression(model).fit(torch.from_numpy(b), -ages, sex)
