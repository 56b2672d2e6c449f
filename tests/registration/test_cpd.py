"""Coherent Point Drift against closed forms, pycpd's own data and pycpd itself."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcranio.errors import DegenerateInputError, NonFiniteError, ParameterError, ShapeError
from torchcranio.registration import cpd

DATA = Path(__file__).resolve().parents[1] / "data" / "cpd"


def _load(name: str) -> np.ndarray:
    return np.loadtxt(DATA / f"{name}.txt")


def _normalised(p: np.ndarray) -> np.ndarray:
    p = p - p.mean(0)
    return p / np.sqrt((p**2).sum(1).mean())


def _rotation(d: int, seed: int) -> torch.Tensor:
    if d == 2:
        a = 0.4 + 0.1 * seed
        return torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return torch.tensor(Rotation.from_euler("xyz", [0.3, -0.2 + 0.1 * seed, 0.5]).as_matrix())


def _cloud(n: int, d: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    # Anisotropic and off-centre, in "millimetres".
    spread = torch.tensor([30.0, 20.0, 12.0][:d], dtype=torch.float64)
    return torch.randn(n, d, generator=g, dtype=torch.float64) * spread + 50.0


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm().clamp(min=1e-30))


# --------------------------------------------------------------------------------------------
# Closed-form recovery


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("d", [2, 3])
def test_similarity_and_rigid_recovered(d: int, dtype: torch.dtype) -> None:
    y = _cloud(120, d, 1)
    r_true = _rotation(d, 0).double()
    t_true = torch.tensor([5.0, -3.0, 8.0][:d], dtype=torch.float64)
    for scale, s_true in ((True, 1.3), (False, 1.0)):
        x = s_true * y @ r_true.T + t_true
        res = cpd.rigid(y.to(dtype), x.to(dtype), scale=scale)
        assert res.R.dtype == dtype and res.points.shape == (120, d)
        assert _rel(res.R, r_true) < 1e-5
        assert abs(float(res.s) - s_true) / s_true < 1e-5
        assert _rel(res.t, t_true) < 1e-5
        assert _rel(res.points, x) < 1e-5
        assert abs(float(torch.linalg.det(res.R.double())) - 1.0) < 1e-5


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("d", [2, 3])
def test_affine_recovered(d: int, dtype: torch.dtype) -> None:
    y = _cloud(120, d, 2)
    b_true = _rotation(d, 1).double() * torch.tensor([1.2, 0.8, 1.1][:d]) + 0.1
    t_true = torch.tensor([-4.0, 2.0, 1.0][:d], dtype=torch.float64)
    x = y @ b_true.T + t_true
    res = cpd.affine(y.to(dtype), x.to(dtype))
    assert _rel(res.B, b_true) < 1e-5
    assert _rel(res.t, t_true) < 1e-5
    assert _rel(res.transform(y.to(dtype)), x) < 1e-5


def test_batched_equals_unbatched_with_padding() -> None:
    d = 3
    r_true = _rotation(d, 2).double()
    ys = [_cloud(80, d, 3), _cloud(64, d, 4)]
    xs = [1.1 * y @ r_true.T + 2.0 for y in ys]
    # Pad the second element at the front to check that masks, not positions, matter.
    src = torch.zeros(2, 80, d, dtype=torch.float64)
    tgt = torch.zeros(2, 80, d, dtype=torch.float64)
    src[0], tgt[0] = ys[0], xs[0]
    src[1, 16:], tgt[1, 10:74] = ys[1], xs[1]
    smask = torch.zeros(2, 80, dtype=torch.bool)
    tmask = torch.zeros(2, 80, dtype=torch.bool)
    smask[0], tmask[0] = True, True
    smask[1, 16:], tmask[1, 10:74] = True, True
    for fn in (cpd.rigid, cpd.affine, cpd.nonrigid):
        res_b = fn(src, tgt, source_mask=smask, target_mask=tmask)
        for i in range(2):
            res_u = fn(ys[i], xs[i])
            assert torch.allclose(res_b.points[i][smask[i]], res_u.points, atol=1e-8)
            assert int(res_b.iterations[i]) == int(res_u.iterations)
            # The padded rows are moved by the same map (and carry no kernel weight).
            moved_pad = res_b.points[i][~smask[i]]
            assert torch.allclose(moved_pad, res_u.transform(src[i][~smask[i]]), atol=1e-8)
    fish_y, fish_x = _normalised(_load("fish_source")), _normalised(_load("fish_target"))
    y2 = torch.tensor(fish_y)
    x2 = torch.tensor(fish_x)
    res_b = cpd.nonrigid(torch.stack([y2, y2 * 2.0]), torch.stack([x2, x2 * 2.0]), max_iter=20)
    res_u = cpd.nonrigid(y2 * 2.0, x2 * 2.0, max_iter=20)
    assert torch.allclose(res_b.points[1], res_u.points, atol=1e-8)
    assert torch.allclose(res_b.transform(y2 * 2.0)[1], res_u.points, atol=1e-8)


# --------------------------------------------------------------------------------------------
# pycpd's own cases: fish (2D and lifted to 3D) and bunny


def test_fish_rigid_pycpd_case() -> None:
    # pycpd's rigid test: the fish target rotated by 30° and shifted is recovered to 1e-6.
    x = _load("fish_target")
    theta = math.pi / 6.0
    r = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    t = np.array([0.5, 1.0])
    y = x @ r + t  # pycpd's row convention: Y = X R + t
    res = cpd.rigid(y, x)
    np.testing.assert_allclose(res.points.numpy(), x, atol=1e-6)
    np.testing.assert_allclose(float(res.s), 1.0, atol=1e-6)
    # y → x undoes y = x R + t, so in the column convention R_ours = R (= (Rᵀ)ᵀ).
    np.testing.assert_allclose(res.R.numpy(), r, atol=1e-6)


def test_fish_lifted_to_3d() -> None:
    x2 = _load("fish_target")
    x = np.c_[x2, np.zeros(len(x2))]
    r = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    y = x @ r + np.array([0.5, 1.0, 0.0])
    res = cpd.rigid(y, x)
    np.testing.assert_allclose(res.points.numpy(), x, atol=1e-6)
    res = cpd.affine(y + np.array([0.0, 0.0, 1e-3]) * np.arange(len(y))[:, None], x)
    np.testing.assert_allclose(res.points.numpy(), x, atol=1e-2)


def test_fish_nonrigid_pycpd_case() -> None:
    # pycpd's deformable test: the fish source deforms onto the target to one decimal.
    x, y = _load("fish_target"), _load("fish_source")
    res = cpd.nonrigid(y, x)
    np.testing.assert_array_almost_equal(res.points.numpy(), x, decimal=1)
    assert bool(res.converged)


def test_bunny_rigid_and_nonrigid() -> None:
    x, y = _load("bunny_target"), _load("bunny_source")
    res = cpd.rigid(y, x)
    np.testing.assert_allclose(res.points.numpy(), x, atol=1e-6)
    np.testing.assert_allclose(res.t.numpy(), x.mean(0) - y.mean(0), atol=1e-6)
    rot = Rotation.from_euler("xyz", [20, -10, 15], degrees=True).as_matrix()
    res = cpd.nonrigid(y @ rot.T, x, max_iter=150)
    np.testing.assert_array_almost_equal(res.points.numpy(), x, decimal=1)


# --------------------------------------------------------------------------------------------
# The same numbers as pycpd on the same inputs and settings


def _fixed(reg, iters: int) -> np.ndarray:
    reg.max_iterations = iters
    reg.tolerance = 0.0
    ty, _ = reg.register()
    return ty


def test_matches_pycpd_on_fish_and_bunny() -> None:
    pycpd = pytest.importorskip("pycpd")
    fx, fy = _normalised(_load("fish_target")), _normalised(_load("fish_source"))
    for w in (0.0, 0.2):
        ours = cpd.rigid(fy, fx, w=w, max_iter=40, tol=0.0)
        ref = _fixed(pycpd.RigidRegistration(X=fx, Y=fy, w=w), 40)
        np.testing.assert_allclose(ours.points.numpy(), ref, atol=1e-8)
        ours = cpd.affine(fy, fx, w=w, max_iter=40, tol=0.0)
        ref = _fixed(pycpd.AffineRegistration(X=fx, Y=fy, w=w), 40)
        np.testing.assert_allclose(ours.points.numpy(), ref, atol=1e-8)
        ours = cpd.nonrigid(fy, fx, w=w, beta=1.5, lam=3.0, max_iter=40, tol=0.0)
        ref_reg = pycpd.DeformableRegistration(X=fx, Y=fy, w=w, beta=1.5, alpha=3.0)
        ref = _fixed(ref_reg, 40)
        np.testing.assert_allclose(ours.points.numpy(), ref, atol=1e-8)
        assert float(ours.sigma2) == pytest.approx(ref_reg.sigma2, rel=1e-8)
    bx, by = _normalised(_load("bunny_target")), _normalised(_load("bunny_source"))
    by = by @ Rotation.from_euler("xyz", [20, -10, 15], degrees=True).as_matrix().T
    ours = cpd.nonrigid(by, bx, max_iter=15, tol=0.0, solver="cg", cg_tol=1e-12)
    ref = _fixed(pycpd.DeformableRegistration(X=bx, Y=by), 15)
    np.testing.assert_allclose(ours.points.numpy(), ref, atol=1e-7)
    # With pycpd's own stopping rule both stop within the EM tolerance of each other.
    ours = cpd.nonrigid(fy, fx)
    reg = pycpd.DeformableRegistration(X=fx, Y=fy)
    ref, _ = reg.register()
    assert int(ours.iterations) == reg.iteration
    np.testing.assert_allclose(ours.points.numpy(), ref, atol=1e-6)


def test_float32_matches_float64() -> None:
    fx, fy = _normalised(_load("fish_target")), _normalised(_load("fish_source"))
    a = cpd.nonrigid(fy, fx, max_iter=30, tol=0.0)
    b = cpd.nonrigid(fy.astype(np.float32), fx.astype(np.float32), max_iter=30, tol=0.0)
    assert b.points.dtype == torch.float32
    assert float((a.points - b.points.double()).abs().max()) < 1e-3


# --------------------------------------------------------------------------------------------
# Non-rigid specifics: solvers, low rank, the field on other points, restarting


def test_cg_equals_direct_solve() -> None:
    fx, fy = _load("fish_target"), _load("fish_source")
    fx = fx + 0.01 * np.random.default_rng(1).standard_normal(fx.shape)
    a = cpd.nonrigid(fy, fx, max_iter=25, tol=0.0, solver="direct")
    b = cpd.nonrigid(fy, fx, max_iter=25, tol=0.0, solver="cg", cg_tol=1e-10)
    assert float((a.points - b.points).abs().max()) < 1e-8
    assert float((a.W - b.W).abs().max()) < 1e-6 * float(a.W.abs().max())


def test_transform_applies_field_to_other_points() -> None:
    fx, fy = _load("fish_target"), _load("fish_source")
    res = cpd.nonrigid(fy * 40.0, fx * 40.0, max_iter=30)
    assert torch.allclose(res.transform(fy * 40.0), res.points, atol=1e-9)
    # Independent dense evaluation of s z + t + Σ_j g(z, support_j) W_j at new points.
    z = torch.tensor(fy[:20] * 40.0 + 0.7)
    d2 = ((z[:, None, :] - res.support[None]) ** 2).sum(-1)
    field = torch.exp(-d2 / (2 * float(res.width) ** 2)) @ res.W
    expect = res.s * z + res.t + field
    assert torch.allclose(res.transform(z), expect, atol=1e-9)
    # Scale invariance (pycpd issue 33): the same registration at 40x the size.
    small = cpd.nonrigid(fy, fx, max_iter=30)
    assert torch.allclose(res.points / 40.0, small.points, atol=1e-9)


@pytest.mark.parametrize("method", ["lanczos", "nystrom"])
def test_low_rank_close_to_full(method: str) -> None:
    bx, by = _load("bunny_target"), _load("bunny_source")
    by = by * 1.1 + 0.02 * np.sin(5 * by)
    full = cpd.nonrigid(by, bx, max_iter=30, tol=0.0)
    low = cpd.nonrigid(by, bx, max_iter=30, tol=0.0, low_rank=60, low_rank_method=method)
    scale = float(np.sqrt(((bx - bx.mean(0)) ** 2).sum(1).mean()))
    assert float((low.points - full.points).abs().max()) < 1e-3 * scale
    # The field that moves other points is the one that moved the source.
    assert float((low.transform(by) - low.points).abs().max()) < 1e-6 * scale


def test_low_rank_float32_stays_stable_at_small_sigma2() -> None:
    # Once σ² is small the Woodbury solve divides by λσ²; the displacement must not inherit it.
    bx, by = _load("bunny_target") * 100.0, _load("bunny_source") * 100.0
    by = by + 2.0 * np.sin(by / 5.0)
    kw = {"low_rank": 40, "low_rank_method": "nystrom", "max_iter": 60, "tol": 0.0}
    r64 = cpd.nonrigid(by, bx, **kw)
    r32 = cpd.nonrigid(by.astype(np.float32), bx.astype(np.float32), **kw)
    assert float(r64.sigma2) < 1e-4 * float(((bx - bx.mean(0)) ** 2).sum(1).mean())
    assert float((r32.points.double() - r64.points).abs().max()) < 0.05  # mm, head-sized set


def test_low_rank_kernel_eigenpairs() -> None:
    y = torch.tensor(_normalised(_load("bunny_source")))
    g = cpd.gaussian_kernel(y, y, 1.0)
    lam_ref = torch.linalg.eigvalsh(g).flip(0)[:10]
    for method, rtol in (("lanczos", 1e-8), ("nystrom", 1e-4)):
        lr = cpd.low_rank_kernel(y, 1.0, 10, method=method, landmarks=200)
        assert torch.allclose(lr.lam, lam_ref, rtol=rtol)
        assert torch.allclose(lr.q.T @ lr.q, torch.eye(10, dtype=y.dtype), atol=1e-8)


def test_restart_from_result_continues_the_same_run() -> None:
    fx, fy = _load("fish_target") * 10, _load("fish_source") * 10
    whole = cpd.nonrigid(fy, fx, max_iter=20, tol=0.0)
    first = cpd.nonrigid(fy, fx, max_iter=8, tol=0.0)
    second = cpd.nonrigid(fy, fx, max_iter=12, tol=0.0, init=first.W, sigma2=float(first.sigma2))
    assert torch.allclose(second.points, whole.points, atol=1e-9)
    rw = cpd.rigid(fy, fx * 1.5 + 1.0, max_iter=20, tol=0.0)
    r1 = cpd.rigid(fy, fx * 1.5 + 1.0, max_iter=8, tol=0.0)
    r2 = cpd.rigid(
        fy, fx * 1.5 + 1.0, max_iter=12, tol=0.0, init=(r1.R, r1.s, r1.t), sigma2=float(r1.sigma2)
    )
    assert torch.allclose(r2.points, rw.points, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Robustness: outliers, missing parts, known correspondences


def test_outliers_and_missing_parts() -> None:
    g = np.random.default_rng(0)
    x = _load("bunny_target")
    rot = Rotation.from_euler("xyz", [15, 10, -20], degrees=True).as_matrix()
    y = (x - 0.1) @ rot  # so that the true motion maps y back onto x
    lo, hi = x.min(0), x.max(0)
    outliers = g.uniform(lo - 0.1, hi + 0.1, size=(150, 3))
    res = cpd.rigid(y, np.r_[x, outliers], w=0.3)
    assert bool(res.converged)
    np.testing.assert_allclose(res.R.numpy(), rot, atol=2e-2)
    np.testing.assert_allclose(res.points.numpy(), x, atol=1e-2)
    # A missing part: a third of the target removed.
    keep = x[:, 0] < np.quantile(x[:, 0], 0.66)
    res = cpd.rigid(y, x[keep], w=0.1)
    np.testing.assert_allclose(res.R.numpy(), rot, atol=2e-2)
    res_nr = cpd.nonrigid(y, np.r_[x, outliers], w=0.3, max_iter=60)
    err = np.linalg.norm(res_nr.points.numpy() - x, axis=1)
    assert np.median(err) < 0.01


def test_prior_correspondences_resolve_a_large_rotation() -> None:
    x = _normalised(_load("fish_target"))
    a = math.radians(170)
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    y = x @ r.T
    plain = cpd.rigid(y, x)
    assert np.abs(plain.points.numpy() - x).max() > 0.1  # a symmetric-ish shape flips wrongly
    ids = np.array([0, 20, 45, 70])
    guided = cpd.rigid(y, x, prior=(ids, ids))
    np.testing.assert_allclose(guided.points.numpy(), x, atol=1e-6)
    # Non-rigid CPD must bend the whole rotation: without pairs it folds the fish (error ~3),
    # with four pairs it reaches pycpd's deformable tolerance (one decimal).
    assert np.abs(cpd.nonrigid(y, x).points.numpy() - x).max() > 1.0
    guided_nr = cpd.nonrigid(y, x, prior=(ids, ids))
    assert np.abs(guided_nr.points.numpy() - x).max() < 0.15


# --------------------------------------------------------------------------------------------
# Degenerate and bad input


def test_degenerate_and_bad_input_errors() -> None:
    y = _cloud(30, 3, 5)
    with pytest.raises(DegenerateInputError, match="coincide"):
        cpd.rigid(torch.ones(10, 3), y)
    with pytest.raises(DegenerateInputError, match="at least 3"):
        cpd.rigid(y[:2], y)
    with pytest.raises(DegenerateInputError, match="at least 4"):
        cpd.affine(y[:3], y)
    flat = y.clone()
    flat[:, 2] = 1.0
    with pytest.raises(DegenerateInputError, match="span"):
        cpd.affine(flat, y)
    bad = y.clone()
    bad[3, 1] = float("nan")
    with pytest.raises(NonFiniteError, match="target"):
        cpd.nonrigid(y, bad)
    with pytest.raises(ShapeError, match="dimension"):
        cpd.rigid(y, y[:, :2])
    with pytest.raises(ParameterError, match="w"):
        cpd.rigid(y, y, w=1.0)
    with pytest.raises(ParameterError, match="low_rank"):
        cpd.nonrigid(y, y, low_rank=30)
    with pytest.raises(ParameterError, match="beta"):
        cpd.nonrigid(y, y, beta=0.0)
    with pytest.raises(ShapeError, match="source_mask"):
        cpd.rigid(y, y, source_mask=torch.ones(29, dtype=torch.bool))
    with pytest.raises(ShapeError, match="prior"):
        cpd.rigid(y, y, prior=([0, 1], [0]))


# --------------------------------------------------------------------------------------------
# Building blocks against dense references


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_chunked_e_step_matches_dense_posterior(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(3)
    x = torch.randn(70, 3, generator=g, dtype=torch.float64)
    y = torch.randn(50, 3, generator=g, dtype=torch.float64)
    s2, w = 0.4, 0.15
    k = torch.exp(-((x[None] - y[:, None]) ** 2).sum(-1) / (2 * s2))
    c = (2 * math.pi * s2) ** 1.5 * w / (1 - w) * 50 / 70
    p = k / (k.sum(0) + c)
    post = cpd.e_step(x.to(dtype), y.to(dtype), s2, w, block=50 * 8)  # 8 columns per block
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert torch.allclose(post.p1.double(), p.sum(1), atol=tol)
    assert torch.allclose(post.pt1.double(), p.sum(0), atol=tol)
    assert torch.allclose(post.px.double(), p @ x, atol=tol)
    assert float(post.np) == pytest.approx(float(p.sum()), rel=1e-5)
    assert float(cpd.initial_sigma2(x, y)) == pytest.approx(
        float(((x[None] - y[:, None]) ** 2).sum() / (3 * 50 * 70)), rel=1e-12
    )


def test_kernel_products_and_m_steps_against_dense_solves() -> None:
    g = torch.Generator().manual_seed(4)
    y = torch.randn(120, 3, generator=g, dtype=torch.float64)
    x = torch.randn(150, 3, generator=g, dtype=torch.float64)
    dense = cpd.gaussian_kernel(y, y, 0.8)
    v = torch.randn(120, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(cpd.kernel_matmul(y, y, v, 0.8, block=120 * 7), dense @ v, atol=1e-12)
    post = cpd.e_step(x, y, 0.5, 0.0)
    f = post.px - post.p1[:, None] * y
    reg = 2.0 * 0.05
    a = post.p1[:, None] * dense + reg * torch.eye(120, dtype=torch.float64)
    w_ref = torch.linalg.solve(a, f)
    w_cg, disp = cpd.update_nonrigid(y, post, reg, dense, solver="cg", cg_tol=1e-12)
    assert torch.allclose(w_cg, w_ref, atol=1e-8 * float(w_ref.abs().max()))
    assert torch.allclose(disp, dense @ w_ref, atol=1e-9)
    # Woodbury with a low-rank kernel equals the dense solve with that same kernel.
    lr = cpd.low_rank_kernel(y, 0.8, 20, method="lanczos")
    g_low = lr.q @ torch.diag(lr.lam) @ lr.q.T
    a_low = post.p1[:, None] * g_low + reg * torch.eye(120, dtype=torch.float64)
    w_low, _ = cpd.update_nonrigid(y, post, reg, lr)
    assert torch.allclose(w_low, torch.linalg.solve(a_low, f), atol=1e-8)
    # The similarity M-step on an exact posterior is Umeyama's closed form.
    r_true = _rotation(3, 1).double()
    target = 0.7 * y @ r_true.T + 1.0
    exact = cpd.Posterior(
        p1=torch.ones(120, dtype=torch.float64),
        pt1=torch.ones(120, dtype=torch.float64),
        px=target,
        np=torch.tensor(120.0, dtype=torch.float64),
    )
    r, s, t = cpd.update_rigid(target, y, exact)
    assert torch.allclose(r, r_true, atol=1e-12) and float(s) == pytest.approx(0.7)
    b, t = cpd.update_affine(target, y, exact)
    assert torch.allclose(b, 0.7 * r_true, atol=1e-12)
