"""Synthetic populations: covariates drive size and shape; modes have the stated symmetry."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio import ParameterError
from torchcranio.synthetic.population import (
    MODE_SD_MM,
    growth_factors,
    population,
    scaphocephaly,
)

RES = 12
FLIP = torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)


def _dist(pop, a, b):
    lm = pop.template.landmarks
    return (pop.vertices[:, lm[a]] - pop.vertices[:, lm[b]]).norm(dim=-1)


def test_shapes_and_determinism():
    a = population(5, seed=4, resolution=RES)
    b = population(5, seed=4, resolution=RES)
    c = population(5, seed=5, resolution=RES)
    v = a.template.n_vertices
    assert a.vertices.shape == (5, v, 3) and a.coeffs.shape == (5, len(a.mode_names))
    assert a.directions.shape == (len(a.mode_names), v, 3)
    assert torch.equal(a.vertices, b.vertices) and not torch.equal(a.vertices, c.vertices)
    assert bool(((a.age >= 1) & (a.age <= 90)).all()) and set(a.sex.tolist()) <= {0, 1}
    assert torch.isfinite(a.vertices).all()
    pos = a.landmark_positions(["nasion", "pogonion"])
    assert pos.shape == (5, 2, 3)
    torch.testing.assert_close(pos[:, 0], a.vertices[:, a.landmarks["nasion"]])
    m = a.mesh(2)
    assert torch.equal(m.vertices, a.vertices[2]) and torch.equal(m.sym, a.sym)
    with pytest.raises(ParameterError):
        a.landmark_positions(["inion"])


def test_mode_symmetry_and_magnitude():
    pop = population(1, seed=0, resolution=RES)
    sym = pop.template.sym
    for name, d, is_sym in zip(pop.mode_names, pop.directions, pop.symmetric):
        mirrored = d[sym] * FLIP
        expected = d if is_sym else -d
        torch.testing.assert_close(mirrored, expected, atol=1e-9, rtol=0)
        assert float(d.norm(dim=1).max()) == pytest.approx(MODE_SD_MM[name], rel=1e-9)
    assert set(np.array(pop.mode_names)[~pop.symmetric.numpy()]) == {
        "head_roll",
        "head_yaw",
        "nose_bend",
        "plagiocephaly",
    }


def test_zero_asymmetry_gives_exactly_symmetric_heads():
    pop = population(3, seed=1, resolution=RES, asymmetry=0.0)
    sym = pop.template.sym
    torch.testing.assert_close(pop.vertices[:, sym] * FLIP, pop.vertices, atol=1e-9, rtol=0)
    # With asymmetry the heads are not symmetric, by about the stated magnitudes.
    asym = population(3, seed=1, resolution=RES)
    gap = (asym.vertices[:, sym] * FLIP - asym.vertices).norm(dim=-1).max()
    assert 1.0 < float(gap) < 60.0


def test_linear_generation_reproduced_for_adults_without_growth_gap():
    # For a fixed age and sex the head is template + Σ b_k D_k scaled by fixed growth factors.
    pop = population(2, seed=2, resolution=RES, age_range=(40.0, 40.0), sex=1)
    shape = pop.template.vertices + torch.einsum("nk,kvd->nvd", pop.coeffs, pop.directions)
    f = growth_factors(pop.age.numpy(), pop.sex.numpy())
    assert f.max() / f.min() < 1.03  # adults: nearly uniform
    ratio = pop.vertices.norm(dim=-1) / shape.norm(dim=-1)
    assert float(ratio.min()) >= f.min() - 1e-9 and float(ratio.max()) <= f.max() + 1e-9


def test_growth_cranium_before_face():
    young = population(40, seed=3, resolution=RES, age_range=(1.0, 1.0), shape_scale=0.0)
    adult = population(40, seed=3, resolution=RES, age_range=(30.0, 30.0), shape_scale=0.0)
    length = (
        _dist(adult, "glabella", "opisthocranion").mean()
        / _dist(young, "glabella", "opisthocranion").mean()
    )
    lower = (
        _dist(adult, "tragion_l", "gnathion").mean() / _dist(young, "tragion_l", "gnathion").mean()
    )
    middle = (
        _dist(adult, "tragion_l", "subnasale").mean()
        / _dist(young, "tragion_l", "subnasale").mean()
    )
    # Thesis §4.8.3: ~19 % cranial length, ~33 % mid-face and ~40 % lower-face depth (age 0-20).
    assert 1.10 < float(length) < 1.22
    assert float(length) < float(middle) < float(lower)
    assert 1.25 < float(lower) < 1.45
    # At 6 years the cranium is nearer its adult size than the face.
    g = growth_factors(np.array([6.0]), np.array([0]))[0]
    assert g[0] > g[1] > g[2]


def test_sex_difference_in_adults():
    men = population(60, seed=6, resolution=RES, age_range=(25.0, 60.0), sex=1)
    women = population(60, seed=7, resolution=RES, age_range=(25.0, 60.0), sex=0)
    dl = (
        _dist(men, "glabella", "opisthocranion").mean()
        - _dist(women, "glabella", "opisthocranion").mean()
    )
    dface = _dist(men, "nasion", "gnathion").mean() - _dist(women, "nasion", "gnathion").mean()
    assert 5.0 < float(dl) < 14.0  # Farkas: 197 vs 188 mm
    assert 5.0 < float(dface) < 15.0  # Farkas: 121 vs 111 mm


def test_local_mode_moves_its_region():
    pop = population(1, seed=0, resolution=RES)
    d = pop.directions[pop.mode_names.index("nose_projection")].norm(dim=1)
    nose = pop.template.regions["nose"]
    cranium = pop.template.regions["cranium"]
    assert float(d[nose].max()) > 20 * float(d[cranium].max())


def test_scaphocephaly_and_correction():
    pair = scaphocephaly(4, seed=0, resolution=RES)
    normal = population(4, seed=0, resolution=RES, age_range=(1.0, 4.0))
    lm = normal.template.landmarks

    def index(v):  # cephalic index: breadth / length
        b = (v[:, lm["eurion_l"]] - v[:, lm["eurion_r"]]).norm(dim=-1)
        ln = (v[:, lm["glabella"]] - v[:, lm["opisthocranion"]]).norm(dim=-1)
        return b / ln

    pre, post, ref = index(pair.pre.vertices), index(pair.post.vertices), index(normal.vertices)
    assert bool((pre < post).all()) and bool((post < ref + 0.01).all())
    assert float(ref.mean() - pre.mean()) > 0.1
    assert bool((pair.residual < pair.severity).all())
    torch.testing.assert_close(pair.pre.age, pair.post.age)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n": 0},
        {"n": 2.5},
        {"n": 2, "age_range": (50, 10)},
        {"n": 2, "sex": 2},
        {"n": 2, "asymmetry": -1.0},
    ],
)
def test_bad_arguments(kwargs):
    with pytest.raises(ParameterError):
        population(resolution=RES, **kwargs)


def test_antisymmetric_part_is_exactly_the_asymmetric_modes():
    # For one age and sex the growth is a fixed symmetric scaling, so the antisymmetric half of
    # every head, (x - F x[sym]) / 2, is the grown sum of its asymmetric modes alone.
    from torchcranio.synthetic.population import _cached_weights, grow

    pop = population(6, seed=9, resolution=RES, age_range=(35.0, 35.0), sex=0)
    sym = pop.template.sym
    anti = 0.5 * (pop.vertices - pop.vertices[:, sym] * FLIP)
    asym = ~pop.symmetric
    disp = torch.einsum("nk,kvd->nvd", pop.coeffs[:, asym], pop.directions[asym]).numpy()
    factors = growth_factors(pop.age.numpy(), pop.sex.numpy())
    expected = grow(disp, _cached_weights(RES), factors)
    np.testing.assert_allclose(anti.numpy(), expected, atol=1e-9)
    # Their size: millimetres, as stated by MODE_SD_MM.
    assert 0.5 < float(np.abs(expected).max()) < 40.0
