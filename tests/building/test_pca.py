"""PCA and weighted PCA against numpy's SVD, scikit-learn and the weighted eigenproblem."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import torch

from torchcranio import DegenerateInputError, ParameterError, ShapeError
from torchcranio.building.pca import pca

pca_module = importlib.import_module("torchcranio.building.pca")


def _align_signs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Flip rows of b (K, P) to match the signs of a."""
    return b * np.sign((a * b).sum(1, keepdims=True))


def test_matches_numpy_svd_and_sklearn():
    sklearn = pytest.importorskip("sklearn.decomposition")
    rng = np.random.default_rng(0)
    x = rng.normal(size=(15, 20, 3)) * np.linspace(1, 5, 60).reshape(20, 3)
    res = pca(torch.from_numpy(x))
    flat = x.reshape(15, -1)
    y = flat - flat.mean(0)
    _, sv, vt = np.linalg.svd(y, full_matrices=False)
    assert res.components.shape == (14, 20, 3)
    np.testing.assert_allclose(res.stddev.numpy(), sv[:14] / np.sqrt(14), rtol=1e-10)
    comps = res.components.numpy().reshape(14, -1)
    np.testing.assert_allclose(comps, _align_signs(comps, vt[:14]), atol=1e-9)
    np.testing.assert_allclose(res.mean.numpy().ravel(), flat.mean(0), rtol=1e-12)
    np.testing.assert_allclose(res.total_variance, (sv**2).sum() / 14, rtol=1e-10)
    ref = sklearn.PCA(n_components=5).fit(flat)
    cut = pca(torch.from_numpy(x), n_components=5)
    np.testing.assert_allclose(cut.stddev.numpy() ** 2, ref.explained_variance_, rtol=1e-9)


def test_weighted_pca_solves_the_mass_metric_eigenproblem():
    rng = np.random.default_rng(1)
    s, n = 12, 9
    x = rng.normal(size=(s, n, 3))
    mass = rng.uniform(0.2, 3.0, size=n)
    res = pca(torch.from_numpy(x), weights=torch.from_numpy(mass))
    m = np.repeat(mass / mass.mean(), 3)
    y = x.reshape(s, -1) - x.reshape(s, -1).mean(0)
    # Reference: eigenvectors of M^½ C M^½, mapped back by M^-½ (orthonormal in M).
    cov = y.T @ y / (s - 1)
    evals, evecs = np.linalg.eigh(np.sqrt(m)[:, None] * cov * np.sqrt(m)[None, :])
    evals, evecs = evals[::-1][: s - 1], evecs[:, ::-1][:, : s - 1]
    np.testing.assert_allclose(res.stddev.numpy() ** 2, evals, rtol=1e-9)
    comps = res.components.numpy().reshape(s - 1, -1)
    ref = (evecs / np.sqrt(m)[:, None]).T
    np.testing.assert_allclose(comps, _align_signs(comps, ref), atol=1e-8)
    np.testing.assert_allclose((comps * m) @ comps.T, np.eye(s - 1), atol=1e-10)
    # Uniform mass is plain PCA.
    flat = pca(torch.from_numpy(x), weights=torch.full((n,), 7.0))
    plain = pca(torch.from_numpy(x))
    torch.testing.assert_close(flat.components, plain.components)


def test_gram_and_covariance_routes_agree(monkeypatch):
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.normal(size=(30, 4, 3)))  # S = 30 > P = 12: covariance route
    mass = torch.from_numpy(rng.uniform(0.5, 2, size=4))
    cov_res = pca(x, weights=mass)
    evals, _, _ = pca_module._gram_route(
        x.reshape(30, -1), x.reshape(30, -1).mean(0), mass.repeat_interleave(3) / mass.mean(), 5
    )
    np.testing.assert_allclose(cov_res.stddev.numpy() ** 2, evals[:12].numpy() / 29, rtol=1e-9)
    # Small blocks exercise the blockwise accumulation.
    monkeypatch.setattr(pca_module, "_BLOCK_VALUES", 7)
    small = pca(x[:6], weights=mass)
    monkeypatch.undo()
    big = pca(x[:6], weights=mass)
    torch.testing.assert_close(small.components, big.components)
    torch.testing.assert_close(small.stddev, big.stddev)


def test_dtype_and_errors():
    x = torch.randn(6, 10, 3)
    x64 = x.double()
    keep = x64.clone()
    pca(x64, weights=torch.rand(10) + 0.5)
    torch.testing.assert_close(x64, keep, rtol=0, atol=0)  # the input is never modified
    res = pca(x)
    assert res.components.dtype == torch.float32 and res.stddev.dtype == torch.float32
    with pytest.raises(DegenerateInputError):
        pca(torch.ones(5, 10, 3))
    with pytest.raises(ShapeError):
        pca(torch.randn(1, 10, 3))
    with pytest.raises(ShapeError, match="weights"):
        pca(x, weights=torch.ones(3))


def test_randomized_matches_exact_leading_components():
    rng = np.random.default_rng(4)
    s, n = 60, 40
    modes = rng.normal(size=(12, n * 3)) * np.logspace(1, -1, 12)[:, None]
    x = torch.from_numpy(
        (rng.normal(size=(s, 12)) @ modes + 0.01 * rng.normal(size=(s, n * 3))).reshape(s, n, 3)
    )
    mass = torch.from_numpy(rng.uniform(0.5, 2.0, size=n))
    exact = pca(x, weights=mass, n_components=5)
    fast = pca(
        x,
        weights=mass,
        n_components=5,
        method="randomized",
        generator=torch.Generator().manual_seed(0),
    )
    np.testing.assert_allclose(fast.stddev.numpy(), exact.stddev.numpy(), rtol=1e-8)
    torch.testing.assert_close(fast.components, exact.components, atol=1e-6, rtol=0)
    np.testing.assert_allclose(fast.total_variance, exact.total_variance, rtol=1e-12)
    m = np.repeat((mass / mass.mean()).numpy(), 3)
    c = fast.components.numpy().reshape(5, -1)
    np.testing.assert_allclose((c * m) @ c.T, np.eye(5), atol=1e-10)
    with pytest.raises(ParameterError, match="n_components"):
        pca(x, method="randomized")
    with pytest.raises(ParameterError, match="method"):
        pca(x, method="svd")
    cov = pca(x[:, :3], method="covariance")
    gram = pca(x[:, :3], method="gram")
    torch.testing.assert_close(cov.stddev, gram.stddev)
