"""LinearModel and ShapeTextureModel against numpy / closed-form references."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.stats
import torch

from torchcranio import (
    LinearModel,
    ModelError,
    NonFiniteError,
    ParameterError,
    ShapeError,
    ShapeTextureModel,
    TorchcranioError,
)
from torchcranio.models.linear import orthonormalise, orthonormality_error


def random_model(
    n: int = 12,
    k: int = 5,
    d: int = 3,
    weighted: bool = False,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
) -> LinearModel:
    """A model with a random basis orthonormal in the (optionally weighted) metric."""
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(n, d)) * 10
    q, _ = np.linalg.qr(rng.normal(size=(n * d, k)))
    weights = rng.uniform(0.5, 2.0, size=n) if weighted else None
    if weighted:
        # Ψ = W^{-1/2} Q is orthonormal in the metric W (thesis eq. 4.6).
        q = q / np.sqrt(np.repeat(weights, d))[:, None]
    comps = q.T.reshape(k, n, d)
    sd = np.sort(rng.uniform(0.5, 5.0, size=k))[::-1].copy()
    return LinearModel(mean, comps, sd, weights=weights, dtype=dtype)


def dense_basis(model: LinearModel) -> np.ndarray:
    """Φ = Ψ Σ as an (N·D, K) numpy array."""
    k = model.n_components
    return (model.components.detach().reshape(k, -1).T * model.stddev.detach()).numpy()


def test_decode_matches_numpy_and_pads_missing_coefficients():
    model = random_model()
    rng = np.random.default_rng(1)
    b = rng.normal(size=(4, 3))
    out = model(torch.from_numpy(b))
    ref = model.mean.numpy().ravel() + np.pad(b, ((0, 0), (0, 2))) @ dense_basis(model).T
    assert out.shape == (4, 12, 3)
    np.testing.assert_allclose(out.numpy().reshape(4, -1), ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(model(torch.from_numpy(b[0])).numpy(), out[0].numpy())


def test_parameters_frozen_trainable_state_dict_and_dtypes():
    model = random_model(dtype=torch.float32)
    assert model.mean.dtype == torch.float32 and model.components.dtype == torch.float32
    assert not any(p.requires_grad for p in model.parameters())
    model.requires_grad_(True)
    loss = model(torch.ones(2, 5)).square().sum()
    loss.backward()
    assert model.components.grad is not None and model.components.grad.abs().sum() > 0
    twin = random_model(seed=7, dtype=torch.float32)
    twin.load_state_dict(model.state_dict())
    torch.testing.assert_close(twin(torch.ones(1, 5)), model(torch.ones(1, 5)).detach())
    dbl = model.double()
    assert dbl(torch.ones(1, 5)).dtype == torch.float64


def test_construction_errors_are_typed():
    mean, comps, sd = torch.zeros(4, 3), torch.zeros(2, 4, 3), torch.ones(2)
    with pytest.raises(ModelError, match="components"):
        LinearModel(mean, torch.zeros(2, 5, 3), sd)
    with pytest.raises(ModelError, match="stddev"):
        LinearModel(mean, comps, torch.ones(3))
    with pytest.raises(ModelError, match="stddev"):
        LinearModel(mean, comps, torch.tensor([1.0, -1.0]))
    with pytest.raises(NonFiniteError, match="mean"):
        LinearModel(torch.full((4, 3), float("nan")), comps, sd)
    with pytest.raises(ModelError, match="1-based"):
        LinearModel(mean, comps, sd, triangles=[[1, 2, 4]])
    with pytest.raises(ModelError, match="weights"):
        LinearModel(mean, comps, sd, weights=torch.ones(3))
    with pytest.raises(ModelError, match="landmarks"):
        LinearModel(mean, comps, sd, landmarks={"nasion": 9})
    with pytest.raises(ShapeError, match="mean"):
        LinearModel(torch.zeros(4), comps, sd)


def test_call_errors_are_typed():
    model = random_model()
    with pytest.raises(ShapeError, match="only 5 components"):
        model(torch.zeros(2, 6))
    with pytest.raises(NonFiniteError, match="coeffs"):
        model(torch.tensor([[float("nan"), 0.0]]))
    with pytest.raises(ShapeError, match="coeffs"):
        model(torch.zeros(2, 2, 2))
    with pytest.raises(ShapeError, match="points"):
        model.project(torch.zeros(2, 11, 3))
    with pytest.raises(ParameterError, match="vertex_ids"):
        model.project(torch.zeros(2, 3, 3), vertex_ids=[0, 1, 12])
    with pytest.raises(TorchcranioError):
        model.truncate(0)


@pytest.mark.parametrize("weighted", [False, True])
def test_project_recovers_coefficients(weighted):
    model = random_model(weighted=weighted)
    assert orthonormality_error(model.components, model.weights) < 1e-12
    b = torch.randn(6, 5, dtype=torch.float64)
    torch.testing.assert_close(model.project(model(b)), b, rtol=1e-10, atol=1e-10)
    ids = torch.tensor([0, 2, 3, 5, 7, 8])  # 18 coordinates ≥ 5 components
    torch.testing.assert_close(
        model.project(model(b)[:, ids], vertex_ids=ids), b, rtol=1e-9, atol=1e-9
    )
    # A full (B, N, D) set with vertex_ids selects the part itself.
    torch.testing.assert_close(model.project(model(b), vertex_ids=ids), b, rtol=1e-9, atol=1e-9)


def test_project_matches_weighted_ridge_closed_form():
    model = random_model(weighted=True)
    rng = np.random.default_rng(2)
    x = rng.normal(size=(3, 12, 3)) * 5
    w_user = rng.uniform(0, 1, size=12)
    ids = np.array([1, 3, 4, 6, 9, 10, 11])
    prior = 0.7
    got = model.project(
        torch.from_numpy(x[:, ids]),
        weights=torch.from_numpy(w_user[ids]),
        vertex_ids=ids,
        prior=prior,
    ).numpy()
    phi = dense_basis(model).reshape(12, 3, 5)[ids].reshape(-1, 5)
    wc = np.repeat(model.weights.numpy()[ids] * w_user[ids], 3)
    r = (x[:, ids] - model.mean.numpy()[ids]).reshape(3, -1)
    lhs = phi.T @ (wc[:, None] * phi) + prior * np.eye(5)
    ref = np.linalg.solve(lhs, ((r * wc) @ phi).T).T
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-9)

    # Per-shape weights (B, n) equal separate calls.
    wb = rng.uniform(0.1, 1, size=(3, 7))
    batch = model.project(torch.from_numpy(x[:, ids]), weights=torch.from_numpy(wb), vertex_ids=ids)
    for i in range(3):
        one = model.project(
            torch.from_numpy(x[i, ids]), weights=torch.from_numpy(wb[i]), vertex_ids=ids
        )
        torch.testing.assert_close(batch[i], one, rtol=1e-10, atol=1e-10)


def test_reconstruct_partial_equals_gaussian_conditioning():
    model = random_model()
    phi = dense_basis(model)
    cov = phi @ phi.T
    mu = model.mean.numpy().ravel()
    ids = np.array([0, 1, 4, 5])
    obs = np.concatenate([np.arange(3 * i, 3 * i + 3) for i in ids])
    rng = np.random.default_rng(3)
    y = rng.normal(size=(2, 4, 3)) * 3 + model.mean.numpy()[ids]
    for noise in (0.5, 1e-3):
        got = model.reconstruct_partial(torch.from_numpy(y), ids, noise=noise).numpy()
        gain = cov[:, obs] @ np.linalg.inv(cov[np.ix_(obs, obs)] + noise * np.eye(len(obs)))
        ref = mu + (y.reshape(2, -1) - mu[obs]) @ gain.T
        np.testing.assert_allclose(got.reshape(2, -1), ref, rtol=1e-8, atol=1e-8)
    # Noise-free and underdetermined (6 coordinates < 5 components is not; take 1 vertex):
    one = np.array([3])
    got0 = model.reconstruct_partial(torch.from_numpy(y[:, :1]), one, noise=0.0).numpy()
    b_min_norm = np.linalg.pinv(phi[3 * 3 : 3 * 3 + 3]) @ (y[:, 0] - mu[9:12]).T
    np.testing.assert_allclose(got0.reshape(2, -1), mu + (phi @ b_min_norm).T, atol=1e-8)


@pytest.mark.parametrize("weighted", [False, True])
def test_flexibility_modes_solve_eq_4_11(weighted):
    model = random_model(n=10, k=6, weighted=weighted)
    fixed = np.array([0, 1, 2, 3, 4])
    free = np.array([5, 6, 7, 8, 9])
    flex = model.flexibility_modes(torch.from_numpy(fixed), k=3)
    assert flex.modes.shape == (3, 10, 3) and flex.magnitudes.shape == (3,)
    psi = model.components.numpy().reshape(6, 10, 3)
    mass = model.weights.numpy() if weighted else np.ones(10)
    a = np.einsum("inc,n,jnc->ij", psi[:, free], mass[free], psi[:, free])
    b = np.einsum("inc,n,jnc->ij", psi[:, fixed], mass[fixed], psi[:, fixed])
    ref = scipy.linalg.eigh(a, b, eigvals_only=True)[::-1][:3]
    np.testing.assert_allclose(flex.magnitudes.numpy(), ref, rtol=1e-8)
    # Each mode is one SD from the mean and its displacement ratio is its magnitude.
    for i in range(3):
        mode = flex.modes[i].numpy()
        coeffs = model.project(model.mean + flex.modes[i])
        np.testing.assert_allclose(float(coeffs.norm()), 1.0, rtol=1e-9)
        e_free = (mass[free, None] * mode[free] ** 2).sum()
        e_fixed = (mass[fixed, None] * mode[fixed] ** 2).sum()
        np.testing.assert_allclose(e_free / e_fixed, ref[i], rtol=1e-7)


def test_flexibility_mode_finds_a_component_that_leaves_the_part_fixed():
    rng = np.random.default_rng(4)
    n, d = 8, 3
    q, _ = np.linalg.qr(rng.normal(size=(n * d, 4)))
    comps = q.T.reshape(4, n, d)
    comps[2, :4] = 0.0  # component 2 moves only vertices 4..7
    comps[2] /= np.linalg.norm(comps[2])
    comps, sd = orthonormalise(torch.from_numpy(comps), torch.tensor([4.0, 3.0, 2.0, 1.0]))
    model = LinearModel(np.zeros((n, d)), comps, sd, dtype=torch.float64)
    flex = model.flexibility_modes(torch.arange(4), k=1)
    assert flex.magnitudes[0] > 1e8
    assert float(flex.modes[0, :4].abs().max()) < 1e-6
    assert float(flex.modes[0, 4:].abs().max()) > 0.1


def test_sample_moments_log_prob_and_mahalanobis():
    model = random_model(n=4, k=3)
    gen = torch.Generator().manual_seed(5)
    x = model.sample(40000, generator=gen).reshape(40000, -1).numpy()
    phi = dense_basis(model)
    np.testing.assert_allclose(x.mean(0), model.mean.numpy().ravel(), atol=0.1)
    np.testing.assert_allclose(np.cov(x.T), phi @ phi.T, atol=0.5)
    again = model.sample(40000, generator=torch.Generator().manual_seed(5))
    np.testing.assert_allclose(again.reshape(40000, -1).numpy(), x)

    b = torch.randn(5, 3, dtype=torch.float64)
    ref = scipy.stats.multivariate_normal(np.zeros(3), np.eye(3)).logpdf(b.numpy())
    np.testing.assert_allclose(model.log_prob(b).numpy(), ref, rtol=1e-12)
    np.testing.assert_allclose(
        float(model.log_prob(b[0, :2])),
        -0.5 * float(b[0, :2] @ b[0, :2]) - math.log(2 * math.pi),
        rtol=1e-12,
    )
    torch.testing.assert_close(model.mahalanobis(b), b.norm(dim=1))
    torch.testing.assert_close(model.mahalanobis(model(b)), b.norm(dim=1))
    torch.testing.assert_close(model.mahalanobis(model(b[0])), b[0].norm())


def test_truncate_and_subset_marginal():
    model = random_model(weighted=True)
    model.landmarks = {"a": 2, "b": 9}
    tri = torch.tensor([[0, 1, 2], [2, 3, 9], [1, 2, 3]])
    model = LinearModel(
        model.mean,
        model.components,
        model.stddev,
        triangles=tri,
        landmarks={"a": 2, "b": 9},
        weights=model.weights,
        dtype=torch.float64,
    )
    t = model.truncate(2)
    assert t.n_components == 2
    torch.testing.assert_close(t(torch.ones(1, 2)), model(torch.ones(1, 2)))

    ids = torch.tensor([3, 0, 1, 2])
    sub = model.subset(ids)
    phi = dense_basis(model).reshape(12, 3, 5)[ids.numpy()].reshape(-1, 5)
    phi_sub = dense_basis(sub)
    np.testing.assert_allclose(phi_sub @ phi_sub.T, phi @ phi.T, atol=1e-10)
    assert orthonormality_error(sub.components, sub.weights) < 1e-10
    assert np.all(np.diff(sub.stddev.numpy()) <= 0)
    torch.testing.assert_close(sub.mean, model.mean[ids])
    assert sub.landmarks == {"a": 3}
    assert sub.triangles.tolist() == [[1, 2, 3], [2, 3, 0]]


def test_orthonormalise_keeps_covariance():
    rng = np.random.default_rng(6)
    comps = torch.from_numpy(rng.normal(size=(4, 5, 3)))
    sd = torch.tensor([3.0, 2.0, 1.0, 0.5], dtype=torch.float64)
    assert orthonormality_error(comps) > 0.1
    new, new_sd = orthonormalise(comps, sd)
    assert orthonormality_error(new) < 1e-10
    c0 = (comps.reshape(4, -1).T * sd) @ (comps.reshape(4, -1).T * sd).T
    c1 = (new.reshape(4, -1).T * new_sd) @ (new.reshape(4, -1).T * new_sd).T
    torch.testing.assert_close(c0, c1)


def test_shape_texture_model():
    shape = random_model(k=4)
    tex = random_model(k=2, seed=3)
    st = ShapeTextureModel(shape, tex)
    v, c = st(torch.ones(2, 4, dtype=torch.float64), torch.ones(2, 2, dtype=torch.float64))
    torch.testing.assert_close(v, shape(torch.ones(2, 4)))
    torch.testing.assert_close(c, tex(torch.ones(2, 2)))
    v, c = st(torch.ones(3, 4, dtype=torch.float64))
    torch.testing.assert_close(c, tex.mean.expand(3, 12, 3))
    with pytest.raises(ModelError, match="vertices"):
        ShapeTextureModel(shape, random_model(n=5))
    with pytest.raises(ShapeError, match="texture_coeffs"):
        st(torch.ones(2, 4), torch.ones(3, 2))


def test_cached_packed_basis_follows_parameter_changes():
    from torchcranio.models.linear import decode

    model = random_model()
    b = torch.randn(3, 4, dtype=torch.float64)
    ref = decode(b, model.mean, model.components, model.stddev)
    torch.testing.assert_close(model(b), ref, rtol=1e-12, atol=1e-12)
    with torch.no_grad():
        model.mean += 1.0
        model.components[0] *= 2.0
    expected = ref + 1.0 + b[:, :1, None] * model.stddev[0] * model.components[0] / 2.0
    torch.testing.assert_close(model(b), expected, rtol=1e-12, atol=1e-12)
    # Gradients reach coefficients through the cached path, and parameters once trainable.
    c = b.clone().requires_grad_(True)
    model(c).sum().backward()
    torch.testing.assert_close(
        c.grad, (model.components.sum((1, 2)) * model.stddev)[:4].expand(3, 4)
    )


def test_surrey_face_model_round_trips(shared_dir, tmp_path):
    """A real PCA face model (SFM, 3448 vertices, 63 components) from ../shared."""
    from torchcranio import load, save
    from torchcranio.export import OnnxModel, to_onnx

    data = np.load(shared_dir / "data" / "sfm" / "sfm_shape_3448.npz")
    model = LinearModel(
        data["mean"], data["components"], np.sqrt(data["eigenvalues"]), triangles=data["triangles"]
    )
    assert orthonormality_error(model.components) < 1e-5
    gen = torch.Generator().manual_seed(1)
    b = torch.randn(4, 63, generator=gen)
    faces = model(b)
    ref = data["mean"] + np.einsum(
        "bk,knd->bnd", b.numpy() * np.sqrt(data["eigenvalues"]), data["components"]
    )
    np.testing.assert_allclose(faces.numpy(), ref, atol=2e-3)  # float32, coordinates ~100 mm
    torch.testing.assert_close(model.project(faces), b, atol=2e-3, rtol=0)
    # Whole face from its first 845 vertices: a model sample is recovered (the mean is ~5 mm off).
    part = torch.arange(845)
    recon = model.reconstruct_partial(faces[:, :845], part, noise=1e-2)
    assert float((recon - faces).norm(dim=-1).mean()) < 0.01
    back = load(save(model, tmp_path / "sfm.safetensors"))
    torch.testing.assert_close(back.components, model.components, rtol=0, atol=0)
    runner = OnnxModel(to_onnx(model, tmp_path / "sfm.onnx"))
    out = runner(b)
    assert float((out - faces).abs().max() / faces.abs().max()) <= 1e-5
