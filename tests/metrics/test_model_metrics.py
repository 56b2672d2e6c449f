"""Model-quality curves against brute-force refits and direct computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio import ParameterError, build_model
from torchcranio.building.pca import pca
from torchcranio.metrics import compactness, generalisation, plot_model_metrics, specificity


def _population(s: int = 9, n: int = 12, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 3)) * 30
    modes = rng.normal(size=(4, n, 3))
    coeffs = rng.normal(size=(s, 4)) * [6, 3, 2, 1]
    return torch.from_numpy(
        base + np.einsum("sk,knd->snd", coeffs, modes) + rng.normal(size=(s, n, 3)) * 0.3
    )


def _brute_generalisation(x: torch.Tensor, k: int, weights=None) -> np.ndarray:
    """S refits: each left-out shape reconstructed by its fold's PCA with m = 1..k components."""
    s, n, d = x.shape
    out = np.zeros(k)
    for i in range(s):
        fold = torch.cat([x[:i], x[i + 1 :]])
        res = pca(fold, weights=weights)
        wc = np.ones(n * d) if weights is None else np.repeat((weights / weights.mean()).numpy(), d)
        psi = res.components.numpy().reshape(res.components.shape[0], -1)
        r = (x[i] - res.mean).numpy().ravel()
        c = (psi * wc) @ r
        for m in range(1, k + 1):
            resid = r - c[:m] @ psi[:m]
            out[m - 1] += np.linalg.norm(resid.reshape(n, d), axis=1).mean()
    return out / s


def test_compactness():
    x = _population()
    model = build_model(x, align=None, dtype=torch.float64)
    curve = compactness(model)
    var = model.stddev.numpy() ** 2
    np.testing.assert_allclose(curve.numpy(), np.cumsum(var) / var.sum(), rtol=1e-12)
    # Truncated models keep the training total: the curve stops below 1.
    cut = compactness(model.truncate(3))
    np.testing.assert_allclose(cut.numpy(), curve.numpy()[:3], rtol=1e-12)
    assert cut[-1] < 1


def test_generalisation_equals_brute_force_refits():
    x = _population()
    fast = generalisation(x, align=None)
    assert fast.shape == (7,)
    np.testing.assert_allclose(fast.numpy(), _brute_generalisation(x, 7), rtol=1e-8)
    # build_model refits as the reference for m = 2.
    m = 2
    errs = []
    for i in range(x.shape[0]):
        fold = build_model(torch.cat([x[:i], x[i + 1 :]]), align=None, dtype=torch.float64)
        one = fold.truncate(m)
        errs.append(float((one(one.project(x[i])) - x[i]).norm(dim=-1).mean()))
    np.testing.assert_allclose(float(fast[m - 1]), np.mean(errs), rtol=1e-8)
    # Weighted (area) metric with the mass of the whole set, against the same brute force.
    tri = torch.tensor([[0, 1, 2], [1, 2, 3], [3, 4, 5], [5, 6, 7], [7, 8, 9], [9, 10, 11]])
    from torchcranio.building.build import vertex_mass

    mass = vertex_mass(x.mean(0), tri)
    fast_w = generalisation(x, max_components=4, triangles=tri, weighted=True, align=None)
    np.testing.assert_allclose(fast_w.numpy(), _brute_generalisation(x, 4, mass), rtol=1e-8)
    # The curve decreases with more components.
    assert np.all(np.diff(fast.numpy()) < 1e-12)


def test_generalisation_with_alignment_and_errors():
    x = _population()
    curve = generalisation(x, max_components=3)
    assert curve.shape == (3,) and bool((curve > 0).all())
    with pytest.raises(ParameterError, match="max_components"):
        generalisation(x, max_components=8)
    with pytest.raises(ParameterError, match="weighted"):
        generalisation(x, weighted=True)


def test_specificity_against_direct_search():
    x = _population()
    model = build_model(x, align=None, n_components=4, dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    curve = specificity(model, x, n_samples=50, generator=gen, candidates=9)
    draws = torch.randn(50, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ref = []
    for m in range(1, 5):
        samples = model(draws[:, :m])
        dist = (samples[:, None] - x[None]).norm(dim=-1).mean(-1)  # (50, S)
        ref.append(float(dist.min(1).values.mean()))
    np.testing.assert_allclose(curve.numpy(), ref, rtol=1e-10)
    # The default candidate shortlist finds the same nearest shapes here.
    short = specificity(model, x, n_samples=50, generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(short.numpy(), ref, rtol=1e-10)


def test_plot(tmp_path):
    fig = plot_model_metrics(
        torch.rand(5), torch.rand(5), torch.rand(5), path=tmp_path / "m.png", label="a"
    )
    assert len(fig.axes) == 3 and (tmp_path / "m.png").stat().st_size > 1000
    plot_model_metrics(torch.rand(5), torch.rand(5), torch.rand(5), label="b", figure=fig)
    assert len(fig.axes[0].lines) == 2
    with pytest.raises(ParameterError):
        plot_model_metrics()
