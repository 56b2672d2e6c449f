"""The GP deformation model (thesis §4.3.1, eq. 4.2-4.3).

Kernel, KL basis against scipy's dense eigendecomposition, posterior against closed-form Gaussian
conditioning, GP fit, adapt='posterior'.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sl
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.registration.gpmm import (
    DeformationKernel,
    gp_fit,
    gp_posterior,
    gp_regression,
    kernel_matrix,
    kl_basis,
    scalar_kernel,
)


@pytest.fixture(scope="module")
def small():
    from torchcranio.synthetic import head_template

    tpl = head_template(6)  # 357 vertices
    kernel = DeformationKernel()
    amp = kernel.vertex_amplitudes(tpl.vertices, tpl.regions)
    dense = scalar_kernel(tpl.vertices, tpl.vertices, kernel.scales, amp, amp).numpy()
    return tpl, kernel, amp, dense


@pytest.fixture(scope="module")
def dense_eigh(small):
    val, vec = sl.eigh(small[3])
    return val[::-1], vec[:, ::-1]


@pytest.fixture(scope="module")
def basis40(small):
    tpl, kernel, _, _ = small
    return kl_basis(tpl.vertices, kernel, 40, tpl.regions, n_inducing=357)


def _observations(tpl):
    names = ["pronasale", "nasion", "vertex", "opisthocranion", "tragion_l", "cheilion_r"]
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    g = torch.Generator().manual_seed(3)
    disp = 4.0 * torch.randn(len(names), 3, generator=g, dtype=torch.float64)
    noise = torch.tensor([0.5, 1.0, 2.0, 1.0, 0.3, 1.5], dtype=torch.float64)
    return ids, disp, noise


def _condition(k_full: np.ndarray, ids: np.ndarray, y: np.ndarray, noise: np.ndarray):
    """Textbook Gaussian conditioning on the (3V, 3V) kernel: mean and covariance."""
    rows = (3 * ids[:, None] + np.arange(3)[None, :]).reshape(-1)
    k_ll = k_full[np.ix_(rows, rows)] + np.diag(np.repeat(noise, 3))
    k_al = k_full[:, rows]
    gain = sl.solve(k_ll, k_al.T, assume_a="pos").T
    return gain @ y.reshape(-1), k_full - gain @ k_al.T


def test_kernel_is_the_sum_of_weighted_gaussians(small):
    tpl, kernel, amp, dense = small
    v = tpl.vertices.numpy()
    a = amp.numpy()
    i, j = 5, 200
    d2 = float(((v[i] - v[j]) ** 2).sum())
    expect = sum(a[s, i] * a[s, j] * np.exp(-d2 / sig**2) for s, sig in enumerate(kernel.scales))
    assert dense[i, j] == pytest.approx(expect, rel=1e-12)
    k3 = kernel_matrix(
        tpl.vertices[:20], tpl.vertices[:20], kernel.scales, amp[:, :20], amp[:, :20]
    )
    block = k3.reshape(20, 3, 20, 3)[3, :, 7, :].numpy()
    np.testing.assert_allclose(block, dense[3, 7] * np.eye(3), rtol=0, atol=1e-12)
    # Region weights: the nose has more fine-scale amplitude than the cranium.
    nose, cranium = tpl.regions["nose"], tpl.regions["cranium"]
    assert float(amp[2, nose].mean()) > 1.3 * float(amp[2, cranium].mean())
    assert np.linalg.eigvalsh(dense).min() > -1e-9 * np.abs(dense).max()


def test_three_d_kernel_spectrum_is_the_scalar_one_three_times(small):
    tpl, kernel, amp, _ = small
    sub = torch.arange(0, 357, 7)
    k3 = kernel_matrix(
        tpl.vertices[sub], tpl.vertices[sub], kernel.scales, amp[:, sub], amp[:, sub]
    )
    k1 = scalar_kernel(
        tpl.vertices[sub], tpl.vertices[sub], kernel.scales, amp[:, sub], amp[:, sub]
    )
    e3 = sl.eigh(k3.numpy(), eigvals_only=True)[::-1]
    e1 = sl.eigh(k1.numpy(), eigvals_only=True)[::-1]
    np.testing.assert_allclose(e3[:30], np.repeat(e1[:10], 3), rtol=1e-9, atol=1e-9 * e1[0])


@pytest.mark.parametrize(
    ("method", "n_inducing", "r", "rtol"),
    [("nystrom", 357, 30, 1e-10), ("lanczos", None, 10, 1e-9), ("nystrom", 250, 30, 3e-3)],
)
def test_kl_basis_matches_scipy_eigh(small, dense_eigh, method, n_inducing, r, rtol):
    tpl, kernel, _, dense = small
    ref_val, ref_vec = dense_eigh
    basis = kl_basis(tpl.vertices, kernel, r, tpl.regions, method=method, n_inducing=n_inducing)
    lam, phi = basis.eigenvalues.numpy(), basis.eigenvectors.numpy()
    np.testing.assert_allclose(lam, ref_val[:r], rtol=rtol, atol=0)
    np.testing.assert_allclose(phi.T @ phi, np.eye(r), atol=1e-10)
    # Leading eigenvectors agree up to sign; all are near-eigenvectors of the dense kernel.
    for j in range(5):
        assert abs(float(phi[:, j] @ ref_vec[:, j])) == pytest.approx(1.0, abs=10 * rtol)
    resid = np.linalg.norm(dense @ phi - phi * lam, axis=0) / lam
    assert resid.max() < 200 * rtol


def test_low_rank_posterior_is_gaussian_conditioning(small):
    tpl, kernel, _, _ = small
    ids, disp, noise = _observations(tpl)
    basis = kl_basis(tpl.vertices, kernel, 60, tpl.regions, n_inducing=357)
    phi, lam = basis.eigenvectors.numpy(), basis.eigenvalues.numpy()
    # The GP whose kernel is the low-rank Φ Λ Φᵀ ⊗ I_3, conditioned densely.
    k_r = np.kron((phi * lam) @ phi.T, np.eye(3))
    mean, cov = _condition(k_r, ids.numpy(), disp.numpy(), noise.numpy())
    post = gp_posterior(basis.eigenvectors, basis.eigenvalues, ids, disp, noise)
    np.testing.assert_allclose(post.mean.numpy().reshape(-1), mean, rtol=0, atol=1e-8)
    pv, pl = post.eigenvectors.numpy(), post.eigenvalues.numpy()
    cov_lr = np.kron((pv * pl) @ pv.T, np.eye(3))
    np.testing.assert_allclose(cov_lr, cov, rtol=0, atol=1e-8)
    # Coefficient form: mean = Φ D M, covariance = Φ D C D Φᵀ.
    d = np.sqrt(lam)
    np.testing.assert_allclose(
        phi @ (d[:, None] * post.coeff_mean.numpy()), post.mean.numpy(), atol=1e-9
    )


def test_exact_regression_is_gaussian_conditioning_of_the_full_kernel(small):
    tpl, kernel, amp, dense = small
    ids, disp, noise = _observations(tpl)
    mean, _ = _condition(np.kron(dense, np.eye(3)), ids.numpy(), disp.numpy(), noise.numpy())
    out = gp_regression(tpl.vertices, ids, disp, kernel, tpl.regions, noise)
    np.testing.assert_allclose(out.numpy().reshape(-1), mean, rtol=0, atol=1e-8)
    # The full-rank KL posterior reaches the same mean up to the dropped (≤ 1e-12 λ_max) modes.
    basis = kl_basis(tpl.vertices, kernel, 357, tpl.regions, n_inducing=357)
    post = gp_posterior(basis.eigenvectors, basis.eigenvalues, ids, disp, noise)
    np.testing.assert_allclose(post.mean.numpy().reshape(-1), mean, rtol=0, atol=1e-5)
    # Small noise: the observed vertices move by their displacements.
    tight = gp_regression(tpl.vertices, ids, disp, kernel, tpl.regions, 1e-6)
    np.testing.assert_allclose(tight[ids].numpy(), disp.numpy(), atol=1e-4)


def test_gp_fit_with_exact_pairs_is_the_regularised_least_squares_solution(small, basis40):
    # A small deformation of a coarse template: every vertex's nearest scan point is its own
    # displaced position (and back), so the fit is one ridge regression with known pairs.
    tpl, _, _, _ = small
    basis = basis40
    psi = basis.eigenvectors * basis.eigenvalues.sqrt()
    g = torch.Generator().manual_seed(0)
    coeff = 0.1 * torch.randn(40, 3, generator=g, dtype=torch.float64)
    true = tpl.vertices + psi @ coeff
    ids = torch.tensor([tpl.landmarks[n] for n in ("pronasale", "vertex", "tragion_l")])
    noise, lm_noise = 0.5, 0.1
    fit = gp_fit(tpl.vertices, true, basis, ids, true[ids], noise=noise, landmark_noise=lm_noise,
                 iterations=2, trim=None, max_points=None)  # fmt: skip
    p, y = psi.numpy(), (true - tpl.vertices).numpy()
    a = np.vstack([p / np.sqrt(noise), p / np.sqrt(noise), p[ids.numpy()] / np.sqrt(lm_noise)])
    b = np.vstack([y / np.sqrt(noise), y / np.sqrt(noise), y[ids.numpy()] / np.sqrt(lm_noise)])
    ridge = np.linalg.lstsq(np.vstack([a, np.eye(40)]), np.vstack([b, np.zeros((40, 3))]))[0]
    np.testing.assert_allclose(fit.coefficients.numpy(), ridge, rtol=0, atol=1e-8)
    assert float((fit.vertices - true).norm(dim=1).max()) < 0.05


def test_gp_fit_brings_the_template_onto_a_scan(small, basis40):
    from torchcranio.geometry.distance import point_to_surface
    from torchcranio.synthetic.scan import scan

    tpl, _, _, _ = small
    basis = basis40
    g = torch.Generator().manual_seed(1)
    coeff = 0.3 * torch.randn(40, 3, generator=g, dtype=torch.float64)
    true = tpl.vertices + (basis.eigenvectors * basis.eigenvalues.sqrt()) @ coeff
    sc = scan(true, seed=1, template=tpl)
    pts = (sc.vertices - sc.translation) @ sc.rotation  # back to the template's frame
    fit = gp_fit(tpl.vertices, pts, basis, noise=1.0, iterations=10)

    def to_surface(v: torch.Tensor) -> float:
        return float(point_to_surface(v, true, tpl.triangles).distance.mean())

    assert to_surface(tpl.vertices) > 2.0
    assert to_surface(fit.vertices) < 0.3 * to_surface(tpl.vertices)


def test_gpmm_rejects_bad_arguments(small):
    tpl, kernel, _, _ = small
    with pytest.raises(ParameterError, match="scales"):
        DeformationKernel(scales=(10.0, 5.0), amplitudes=(1.0,))
    with pytest.raises(ParameterError, match="region_weights"):
        DeformationKernel(region_weights={"nose": (1.0,)})
    with pytest.raises(ParameterError, match="method"):
        kl_basis(tpl.vertices, kernel, 10, method="svd")
    with pytest.raises(ParameterError, match="rank"):
        kl_basis(tpl.vertices, kernel, 0)
    basis = kl_basis(tpl.vertices, kernel, 10, n_inducing=200)
    with pytest.raises(ParameterError, match="noise"):
        gp_posterior(basis.eigenvectors, basis.eigenvalues, [0, 1], torch.zeros(2, 3), -1.0)
    with pytest.raises(ShapeError, match="displacements"):
        gp_posterior(basis.eigenvectors, basis.eigenvalues, [0, 1], torch.zeros(3, 3))


# --------------------------------------------------------------------------------------------
# register(adapt=...) and the GP fit stage


def test_adapt_option_values():
    from torchcranio.registration._preflight import check_register_options
    from torchcranio.registration.adaptive_template import adapt_method

    assert adapt_method(True) == "lb" and adapt_method("lb") == "lb"
    assert adapt_method(False) is None and adapt_method(None) is None
    assert adapt_method("posterior") == "posterior"
    with pytest.raises(ParameterError, match="adapt"):
        adapt_method("gp")
    check_register_options({"adapt": "posterior", "gp_fit": True})
    with pytest.raises(ParameterError, match="options.adapt"):
        check_register_options({"adapt": 1})
    with pytest.raises(ParameterError, match="options.gp_fit"):
        check_register_options({"gp_fit": "yes"})


def test_posterior_template_meets_the_landmarks():
    from torchcranio.registration.adaptive_template import posterior_template
    from torchcranio.synthetic import population

    pop = population(1, seed=7, resolution=8)
    tpl = pop.template
    names = list(tpl.landmarks)
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    truth = pop.vertices[0]
    out = posterior_template(tpl.vertices, ids, truth[ids], tpl.regions, noise=0.01)
    before = (tpl.vertices[ids] - truth[ids]).norm(dim=1)
    after = (out.vertices[ids] - truth[ids]).norm(dim=1)
    assert float(after.max()) < 0.05 * float(before.max())
    # Between the landmarks the subject's shape is predicted better than by the template.
    err0 = float((tpl.vertices - truth).norm(dim=1).median())
    err1 = float((out.vertices - truth).norm(dim=1).median())
    assert err1 < 0.8 * err0


@pytest.mark.slow
def test_register_with_posterior_adaptation_and_gp_fit():
    from torchcranio.registration import register
    from torchcranio.synthetic import head_template
    from torchcranio.synthetic.scan import scan

    tpl = head_template(6)
    sc = scan(tpl.vertices * 1.05, seed=2, template=tpl)
    kw = {"method": "icpd", "max_loops": 1}
    res = register(tpl, sc, adapt="posterior", gp_fit=True, **kw)
    assert {"adapt", "gp_fit", "icpd"} <= set(res.timings)
    assert set(res.stages) >= {"aligned", "adapted", "gp_fit", "deformed"}
    assert res.qc["nearest_point_error"] < 1.0
    same = register(tpl, sc, adapt=True, **kw)
    lb = register(tpl, sc, adapt="lb", **kw)
    torch.testing.assert_close(same.vertices, lb.vertices)
    with pytest.raises(ParameterError, match="gp_fit"):
        register(tpl, sc, method="cpd_lb", gp_fit=True)
    with pytest.raises(ParameterError, match="adapt"):
        register(tpl, sc, adapt="gpmm")
