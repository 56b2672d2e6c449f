"""2D and 3D landmark fitting: synthetic ground truth, eos-py as the peer, edge cases, autograd."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchcranio.camera import axis_angle_to_matrix
from torchcranio.errors import (
    DegenerateInputError,
    ModelError,
    NonFiniteError,
    ParameterError,
    ShapeError,
)
from torchcranio.fitting import fit_landmarks_2d, fit_landmarks_3d

IDS = torch.arange(0, 300, 7)[:40]  # 40 landmarks spread over the random head


def _check_convention(model, fit, x, ids, w=None) -> None:
    """The documented convention reproduces the fitted points and the RMS error."""
    X = model(fit.coeffs)[:, ids]
    proj = fit.s[:, None, None] * (X @ fit.R.transpose(1, 2))[..., :2] + fit.t[:, None]
    torch.testing.assert_close(proj, fit.points)
    d2 = (proj - x).square().sum(-1)
    w = torch.ones_like(d2) if w is None else w.expand_as(d2)
    rms = ((torch.nan_to_num(d2) * w).sum(-1) / w.sum(-1)).sqrt()
    torch.testing.assert_close(rms, fit.reprojection_error)


def test_noise_free_2d_recovery(make_model, make_2d) -> None:
    model = make_model()
    x, c, R, s, t = make_2d(model, IDS, 6)
    fit = fit_landmarks_2d(model, x, IDS, prior=0.0)
    assert fit.converged.all()
    torch.testing.assert_close(fit.coeffs, c, atol=1e-4, rtol=0)
    torch.testing.assert_close(fit.R, R, atol=1e-4, rtol=0)
    torch.testing.assert_close(fit.s, s, atol=1e-4, rtol=0)
    torch.testing.assert_close(fit.t, t, atol=1e-4, rtol=0)
    assert float(fit.reprojection_error.max()) < 1e-6
    _check_convention(model, fit, x, IDS)


@pytest.mark.parametrize("yaw", [80.0, -80.0])
def test_extreme_yaw(make_model, make_2d, yaw: float) -> None:
    model = make_model()
    angles = torch.tensor([[0.1, math.radians(yaw), -0.05], [-0.1, math.radians(yaw), 0.1]])
    x, c, R, s, t = make_2d(model, IDS, 2, angles=angles)
    fit = fit_landmarks_2d(model, x, IDS, prior=0.0, max_iter=10)
    torch.testing.assert_close(fit.coeffs, c, atol=1e-4, rtol=0)
    torch.testing.assert_close(fit.R, R, atol=1e-4, rtol=0)


def test_noise_free_3d_recovery(make_model) -> None:
    model = make_model()
    g = torch.Generator().manual_seed(4)
    c = torch.randn(5, model.n_components, generator=g, dtype=torch.float64)
    R = axis_angle_to_matrix(torch.randn(5, 3, generator=g, dtype=torch.float64))
    s = 0.5 + torch.rand(5, generator=g, dtype=torch.float64)
    t = torch.randn(5, 3, generator=g, dtype=torch.float64) * 20
    X = model(c)[:, IDS]
    pts = s[:, None, None] * X @ R.transpose(1, 2) + t[:, None]
    fit = fit_landmarks_3d(model, pts, IDS, prior=0.0)
    assert fit.converged.all()
    for got, want in ((fit.coeffs, c), (fit.R, R), (fit.s, s), (fit.t, t)):
        torch.testing.assert_close(got, want, atol=1e-4, rtol=0)
    rigid = fit_landmarks_3d(model, X @ R.transpose(1, 2) + t[:, None], IDS, prior=0.0, scale=False)
    torch.testing.assert_close(rigid.coeffs, c, atol=1e-4, rtol=0)
    torch.testing.assert_close(rigid.s, torch.ones(5, dtype=torch.float64))
    assert float(rigid.rms_error.max()) < 1e-6


def test_unbatched_matches_batched(make_model, make_2d) -> None:
    model = make_model()
    x, *_ = make_2d(model, IDS, 3, noise=1.0)
    batch = fit_landmarks_2d(model, x, IDS)
    one = fit_landmarks_2d(model, x[1], IDS)
    assert one.coeffs.shape == (model.n_components,) and one.R.shape == (3, 3)
    torch.testing.assert_close(one.coeffs, batch.coeffs[1], atol=1e-8, rtol=0)
    torch.testing.assert_close(one.t, batch.t[1], atol=1e-8, rtol=0)


def test_missing_landmarks_equal_dropping_them(make_model, make_2d) -> None:
    model = make_model()
    x, *_ = make_2d(model, IDS, 3, noise=0.5)
    g = torch.Generator().manual_seed(9)
    w = (torch.rand(3, len(IDS), generator=g) > 0.3).double()
    x_nan = torch.where(w[..., None] > 0, x, torch.full_like(x, float("nan")))
    fit = fit_landmarks_2d(model, x_nan, IDS, weights=w, prior=2.0, max_iter=10)
    _check_convention(model, fit, x_nan, IDS, w)
    for i in range(3):
        keep = w[i] > 0
        ref = fit_landmarks_2d(model, x[i, keep], IDS[keep], prior=2.0, max_iter=10)
        torch.testing.assert_close(fit.coeffs[i], ref.coeffs, atol=1e-6, rtol=0)
        torch.testing.assert_close(fit.R[i], ref.R, atol=1e-8, rtol=0)
    # Shared (L,) weights take the precomputed-Gram path: same answer as (B, L) weights.
    shared = fit_landmarks_2d(model, x_nan[:1], IDS, weights=w[0], prior=2.0, max_iter=10)
    torch.testing.assert_close(shared.coeffs[0], fit.coeffs[0], atol=1e-6, rtol=0)


def _eos_model(model):
    eos = pytest.importorskip("eos")
    k, n, _ = model.components.shape
    basis = model.components.detach().reshape(k, 3 * n).T.numpy().astype(np.float32)
    pca = eos.morphablemodel.PcaModel(
        model.mean.detach().reshape(-1).numpy().astype(np.float32),
        basis,
        (model.stddev.detach() ** 2).numpy().astype(np.float32),
        [[0, 1, 2]],
    )
    return eos, pca


def _eos_fit(eos, pca, model, x, ids, lam: float, n_alt: int):
    """Run eos's linear pipeline: camera from the current shape, then linear shape, n_alt times."""
    img = [np.asarray(p, dtype=np.float32).reshape(2, 1) for p in x]
    c = np.zeros(model.n_components)
    mean = model.mean.detach().numpy()[ids]
    basis = (model.components.detach() * model.stddev.detach()[:, None, None]).numpy()[:, ids]
    for _ in range(n_alt):
        X = mean + np.einsum("k,knd->nd", c, basis)
        mp = [np.asarray([*p, 1.0], dtype=np.float32).reshape(4, 1) for p in X]
        cam = eos.fitting.estimate_orthographic_projection_linear(img, mp, False, 0)
        P = np.zeros((3, 4), dtype=np.float32)
        P[:2, :3] = cam.s * np.asarray(cam.R)[:2]
        P[:2, 3] = cam.s * np.array([cam.tx, cam.ty])
        P[2, 3] = 1.0
        c = np.asarray(
            eos.fitting.fit_shape_to_landmarks_linear(
                pca,
                P,
                img,
                [int(i) for i in ids],
                np.array([], dtype=np.float32),
                lam,
                None,
                1.0,
                0.0,
            )
        )
    X = mean + np.einsum("k,knd->nd", c, basis)
    R, s, t = np.asarray(cam.R), cam.s, cam.s * np.array([cam.tx, cam.ty])
    proj = s * (X @ R.T)[:, :2] + t
    rms = float(np.sqrt(((proj - x) ** 2).sum(-1).mean()))
    return c, R, s, t, rms


@pytest.mark.parametrize("n_alt", [1, 3])
def test_linear_stage_matches_eos(make_model, make_2d, n_alt: int) -> None:
    model = make_model()
    eos, pca = _eos_model(model)
    x, *_ = make_2d(model, IDS, 3, noise=2.0)
    lam = 4.0
    fit = fit_landmarks_2d(model, x, IDS, prior=lam, max_iter=0, n_alternations=n_alt)
    for i in range(3):
        c, R, s, t, _ = _eos_fit(eos, pca, model, x[i].numpy(), IDS.numpy(), lam, n_alt)
        # eos computes in float32: agreement to its precision.
        np.testing.assert_allclose(fit.coeffs[i].numpy(), c, atol=2e-3)
        np.testing.assert_allclose(fit.R[i].numpy(), R, atol=1e-4)
        np.testing.assert_allclose(float(fit.s[i]), s, rtol=1e-4)
        np.testing.assert_allclose(fit.t[i].numpy(), t, atol=5e-2)


def test_refined_error_not_worse_than_eos(make_model, make_2d) -> None:
    model = make_model()
    eos, pca = _eos_model(model)
    x, *_ = make_2d(model, IDS, 4, noise=2.0, seed=5)
    lam = 1.0
    fit = fit_landmarks_2d(model, x, IDS, prior=lam)
    for i in range(4):
        c, R, s, t, rms = _eos_fit(eos, pca, model, x[i].numpy(), IDS.numpy(), lam, 5)
        assert float(fit.reprojection_error[i]) <= rms + 1e-6
        # Same energy, so ours is also lower in the energy eos minimises.
        e_eos = len(IDS) * rms**2 + lam * float((c**2).sum())
        assert float(fit.energy[i]) <= e_eos + 1e-6


def test_gradients_through_the_iterations(make_model, make_2d) -> None:
    model = make_model(n=60, k=3)
    ids = torch.arange(0, 60, 6)
    x, *_ = make_2d(model, ids, 1, noise=1.0)
    x = x.clone().requires_grad_(True)

    def f(pts):
        # Few iterations, so that no step sits at rounding level where finite differences
        # would flip its acceptance (the unrolled function is piecewise smooth).
        fit = fit_landmarks_2d(model, pts, ids, prior=1.0, max_iter=3, n_alternations=1, ftol=0.0)
        return fit.coeffs, fit.s, fit.t

    assert torch.autograd.gradcheck(f, (x,), atol=1e-5, rtol=1e-4, fast_mode=True)
    pts3 = (model.mean[ids] + 0.1 * torch.randn(10, 3, dtype=torch.float64)).requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda p: (
            fit_landmarks_3d(
                model, p, ids, prior=1.0, max_iter=2, n_alternations=1, ftol=0.0
            ).coeffs
        ),
        (pts3,),
        atol=1e-5,
        rtol=1e-4,
    )


def test_errors(make_model, make_2d) -> None:
    model = make_model()
    x, *_ = make_2d(model, IDS, 2)
    with pytest.raises(ShapeError, match="landmarks"):
        fit_landmarks_2d(model, x[..., :1], IDS)
    with pytest.raises(ShapeError, match="landmark_ids"):
        fit_landmarks_2d(model, x, IDS[:-1])
    with pytest.raises(ParameterError, match="landmark_ids"):
        fit_landmarks_2d(model, x, IDS + 1000)
    with pytest.raises(ShapeError, match="weights"):
        fit_landmarks_2d(model, x, IDS, weights=torch.ones(3))
    bad = x.clone()
    bad[0, 3, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="weight 0"):
        fit_landmarks_2d(model, bad, IDS)
    with pytest.raises(ParameterError, match="prior"):
        fit_landmarks_2d(model, x, IDS, prior=-1.0)
    with pytest.raises(ParameterError, match="n_components"):
        fit_landmarks_2d(model, x, IDS, n_components=model.n_components + 1)
    with pytest.raises(ParameterError, match="max_iter"):
        fit_landmarks_2d(model, x, IDS, max_iter=-1)
    with pytest.raises(DegenerateInputError, match="at least 4"):
        fit_landmarks_2d(model, x[:, :3], IDS[:3])
    with pytest.raises(DegenerateInputError, match="prior > 0"):
        fit_landmarks_2d(model, x[:, :8], IDS[:8], prior=0.0)
    with pytest.raises(ModelError):
        fit_landmarks_2d(object(), x, IDS)
    with pytest.raises(ShapeError, match="landmarks"):
        fit_landmarks_3d(model, x, IDS)


def test_old_argument_names_warn_and_give_the_same_fit(make_model, make_2d) -> None:
    model = make_model()
    x, *_ = make_2d(model, IDS, 2)
    new = fit_landmarks_2d(model, x, landmark_ids=IDS, max_iter=3)
    with pytest.warns(DeprecationWarning) as caught:
        old = fit_landmarks_2d(model, x, vertex_ids=IDS, n_iter=3)
    assert len(caught) == 2 and "use landmark_ids" in str(caught[0].message)
    torch.testing.assert_close(old.coeffs, new.coeffs, rtol=0, atol=0)
    pts = model(torch.zeros(1, model.n_components))[:, IDS]
    new3 = fit_landmarks_3d(model, landmarks=pts, landmark_ids=IDS, max_iter=2)
    with pytest.warns(DeprecationWarning) as caught:
        old3 = fit_landmarks_3d(model, points=pts, vertex_ids=IDS, n_iter=2)
    assert len(caught) == 3 and "use landmarks" in str(caught[0].message)
    torch.testing.assert_close(old3.coeffs, new3.coeffs, rtol=0, atol=0)
    with pytest.raises(TypeError, match="deprecated name"):
        fit_landmarks_3d(model, pts, IDS, n_iter=2, max_iter=2)
