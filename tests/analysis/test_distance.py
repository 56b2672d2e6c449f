"""Mahalanobis distances with χ percentiles (vs scipy), z-scores, and deviation maps."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats
import torch

from torchcranio import LinearModel, ParameterError
from torchcranio.analysis import (
    DEFAULT_COMPONENTS,
    chi_percentile,
    mahalanobis,
    marginal_normal_sd,
    mean_normals,
    normal_deviation,
    render_deviation,
)
from torchcranio.building.build import build_model
from torchcranio.geometry.procrustes import apply_similarity
from torchcranio.synthetic import head_template, population


def _model(seed: int = 0, k: int = 6) -> LinearModel:
    rng = np.random.default_rng(seed)
    t = head_template(8)
    n = t.n_vertices
    q, _ = np.linalg.qr(rng.normal(size=(n * 3, k)))
    sd = np.sort(rng.uniform(1.0, 20.0, k))[::-1].copy()
    return LinearModel(
        t.vertices, q.T.reshape(k, n, 3), sd, triangles=t.triangles, dtype=torch.float64
    )


@pytest.mark.parametrize("k", [1, 2, 3, 10, 50])
def test_percentile_and_p_value_match_scipy_chi(k):
    d = torch.tensor([0.0, 0.3, 1.0, 1.1774, 2.0, 2.4477, 3.21, 5.0, 9.0], dtype=torch.float64)
    want = scipy.stats.chi.cdf(d.numpy(), k) * 100
    np.testing.assert_allclose(chi_percentile(d, k).numpy(), want, rtol=1e-10, atol=1e-12)
    coeffs = torch.zeros(len(d), k, dtype=torch.float64)
    coeffs[:, 0] = d
    model = LinearModel(torch.zeros(60, 1), torch.eye(60)[:k, :, None], torch.ones(k))
    r = mahalanobis(model, coeffs.float(), n_components=k)
    np.testing.assert_allclose(r.percentile.numpy(), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        r.p_value.numpy(), scipy.stats.chi.sf(d.numpy(), k), rtol=1e-5, atol=1e-7
    )
    np.testing.assert_allclose(
        model.mahalanobis_percentile(coeffs.float(), n_components=k).numpy(),
        want,
        rtol=1e-5,
        atol=1e-5,
    )


def test_members_of_the_population_are_uniform_in_percentile():
    # Shapes drawn from the model itself: their percentiles must be uniform on [0, 100]
    # whatever the number of components (the point of reporting them).
    model = _model(1, k=8)
    g = torch.Generator().manual_seed(3)
    shapes = model.sample(2000, generator=g)
    for k in (2, 8):
        r = mahalanobis(model, shapes, n_components=k, align=False)
        stat = scipy.stats.kstest(r.percentile.numpy() / 100.0, "uniform").statistic
        assert stat < 0.04, (k, stat)
        # The raw distance sits near sqrt(k), not near 0.
        assert abs(float(r.distance.median()) - scipy.stats.chi.median(k)) < 0.1


def test_vertex_sets_are_aligned_and_projected():
    model = _model(2)
    b = torch.tensor([[2.0, -1.0, 0.5, 0.0, 0.0, 0.3]], dtype=torch.float64)
    shape = model(b)
    # A rigid motion of the shape changes nothing once it is aligned to the mean.
    ang = torch.tensor(0.2, dtype=torch.float64)
    rot = torch.tensor(
        [[torch.cos(ang), 0, torch.sin(ang)], [0, 1, 0], [-torch.sin(ang), 0, torch.cos(ang)]],
        dtype=torch.float64,
    )
    moved = apply_similarity(shape, rot, torch.tensor(1.0), torch.tensor([5.0, -3.0, 2.0]))
    r = mahalanobis(model, moved[0])
    assert r.n_components == DEFAULT_COMPONENTS == 2
    torch.testing.assert_close(r.z, mahalanobis(model, shape[0]).z, atol=1e-8, rtol=0)
    # Without alignment the coefficients are exactly the generating ones.
    exact = mahalanobis(model, shape[0], align=False)
    torch.testing.assert_close(exact.z, b[0, :2], atol=1e-9, rtol=0)
    torch.testing.assert_close(exact.distance, b[0, :2].norm(), atol=1e-9, rtol=0)
    # Alignment removes only the rigid part of the deviation: the coefficients move a little.
    torch.testing.assert_close(r.z, b[0, :2], atol=0.02, rtol=0)
    text = r.describe()
    assert "over the first 2 components" in text and "percentile" in text
    assert set(r.to_dict()) == {"n_components", "distance_sd", "percentile", "p_value", "z"}
    # Over all six components, as LinearModel.mahalanobis gives it.
    r6 = mahalanobis(model, shape, n_components=6, align=False)
    torch.testing.assert_close(r6.distance, model.mahalanobis(shape), atol=1e-8, rtol=0)
    with pytest.raises(ParameterError, match="n_components"):
        mahalanobis(model, shape, n_components=7)
    with pytest.raises(ParameterError, match="n_components"):
        mahalanobis(model, shape, n_components=0)


def test_normal_deviation_in_mm_and_sd():
    t = head_template(8)
    n = mean_normals(
        LinearModel(
            t.vertices,
            torch.zeros(1, t.n_vertices, 3),
            torch.ones(1),
            triangles=t.triangles,
            dtype=torch.float64,
        )
    )
    # One mode: the unit-norm field along the normals, 4 mm standard deviation overall.
    comp = n / n.norm()
    model = LinearModel(
        t.vertices, comp[None], torch.tensor([4.0]), triangles=t.triangles, dtype=torch.float64
    )
    bulge = t.vertices + 2.0 * n
    dev = normal_deviation(model, bulge, align=False)
    torch.testing.assert_close(dev, torch.full_like(dev, 2.0), atol=1e-9, rtol=0)
    # Hand-computed marginal SD: 4 · |c_v · n_v| = 4 / ||n||.
    want_sd = torch.full((t.n_vertices,), 4.0 / float(n.norm()), dtype=torch.float64)
    torch.testing.assert_close(marginal_normal_sd(model), want_sd, atol=1e-9, rtol=0)
    torch.testing.assert_close(
        normal_deviation(model, bulge, units="sd", align=False), 2.0 / want_sd
    )
    with pytest.raises(ParameterError, match="units"):
        normal_deviation(model, bulge, units="cm")


def test_deviation_render_marks_the_changed_region():
    pop = population(30, seed=2, resolution=10)
    model = build_model(pop.vertices, triangles=pop.triangles, dtype=torch.float64)
    x = model.mean.detach().clone()
    # Push the back of the head out by 6 mm along the normals.
    n = mean_normals(model)
    back = x[:, 2] < -60
    x[back] += 6.0 * n[back]
    dev = normal_deviation(model, x, align=False)
    assert float(dev[back].mean()) == pytest.approx(6.0, abs=1e-6)
    assert float(dev[~back].abs().max()) < 1e-6
    img = render_deviation(model, x, view="back", size=96)
    assert img.shape[0] == 96 and img.dtype == np.uint8
    # Outward deviation maps to red in the diverging colour map.
    rgb = img[:, :96].reshape(-1, 3).astype(int)
    assert ((rgb[:, 0] - rgb[:, 2]) > 60).sum() > 200
