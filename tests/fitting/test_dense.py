"""Dense (ICP) fitting to scans: exact recovery from vertex subsets, trimming of outliers."""

from __future__ import annotations

import pytest
import torch

from torchcranio.camera import axis_angle_to_matrix
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.fitting import fit_dense, pad_scans


def _scans(model, sizes, seed=3, noise=0.0, outliers=0):
    g = torch.Generator().manual_seed(seed)
    b = len(sizes)
    dt = model.dtype
    c = torch.randn(b, model.n_components, generator=g, dtype=dt)
    R = axis_angle_to_matrix((torch.rand(b, 3, generator=g, dtype=dt) * 2 - 1) * 0.08)
    t = torch.randn(b, 3, generator=g, dtype=dt) * 3
    V = model(c) @ R.transpose(1, 2) + t[:, None]
    scans = []
    for i, m in enumerate(sizes):
        sel = torch.randperm(model.n_vertices, generator=g)[:m]
        pts = V[i, sel] + noise * torch.randn(m, 3, generator=g, dtype=dt)
        if outliers:
            far = torch.randn(outliers, 3, generator=g, dtype=dt) * 30 + 150
            pts = torch.cat([pts, far])
        scans.append(pts)
    return scans, c, R, t


def test_recovers_shape_and_pose_from_scans_of_different_sizes(make_model) -> None:
    model = make_model(n=200, k=6)
    scans, c, R, t = _scans(model, [200, 170, 140])
    fit = fit_dense(model, scans, prior=0.0, trim=0.0, scale=False, n_iter=40)
    assert fit.converged.all()
    torch.testing.assert_close(fit.coeffs, c, atol=1e-4, rtol=0)
    torch.testing.assert_close(fit.R, R, atol=1e-4, rtol=0)
    torch.testing.assert_close(fit.t, t, atol=1e-4, rtol=0)
    assert float(fit.rms_error.max()) < 1e-6
    assert fit.vertices.shape == (3, 200, 3)
    assert fit.inliers.sum(1).tolist() == [200, 170, 140]


def test_trimming_rejects_outliers(make_model) -> None:
    model = make_model(n=200, k=6)
    scans, c, R, t = _scans(model, [180, 160], noise=0.2, outliers=15)
    trimmed = fit_dense(model, scans, prior=0.01, trim=0.12, n_iter=40)
    plain = fit_dense(model, scans, prior=0.01, trim=0.0, n_iter=40)
    err_trim = float((trimmed.coeffs - c).abs().max())
    err_plain = float((plain.coeffs - c).abs().max())
    assert err_trim < 0.05
    assert err_trim < err_plain / 5
    # The outliers (appended last) are the points that were dropped.
    assert not trimmed.inliers[0, 180:195].any()


def test_landmark_start_handles_a_large_rotation(make_model) -> None:
    model = make_model(n=200, k=6)
    g = torch.Generator().manual_seed(8)
    c = torch.randn(1, 6, generator=g, dtype=torch.float64)
    R = axis_angle_to_matrix(torch.tensor([[0.0, 1.2, 0.3]], dtype=torch.float64))
    V = model(c) @ R.transpose(1, 2) + 10.0
    ids = torch.arange(0, 200, 20)
    fit = fit_dense(model, V, landmarks=V[:, ids], landmark_ids=ids, prior=0.0, n_iter=20)
    torch.testing.assert_close(fit.coeffs, c, atol=1e-4, rtol=0)
    torch.testing.assert_close(fit.R, R, atol=1e-4, rtol=0)


def test_gradients_reach_the_scan(make_model) -> None:
    model = make_model(n=100, k=4)
    scans, *_ = _scans(model, [100], noise=0.3)
    pts = scans[0].clone().requires_grad_(True)
    fit = fit_dense(model, [pts], prior=0.1, n_iter=5)
    fit.coeffs.sum().backward()
    assert pts.grad is not None and torch.isfinite(pts.grad).all() and pts.grad.abs().sum() > 0


def test_pad_scans_and_errors(make_model) -> None:
    pts, mask = pad_scans([torch.zeros(3, 3), torch.ones(5, 3)])
    assert pts.shape == (2, 5, 3) and mask.sum(1).tolist() == [3, 5]
    model = make_model(n=100, k=4)
    with pytest.raises(ShapeError, match="scans"):
        fit_dense(model, [torch.zeros(4, 2)])
    with pytest.raises(ShapeError, match="scans"):
        fit_dense(model, [])
    with pytest.raises(ParameterError, match="trim"):
        fit_dense(model, [torch.randn(10, 3)], trim=1.0)
    with pytest.raises(ShapeError, match="mask"):
        fit_dense(model, torch.randn(2, 10, 3), mask=torch.ones(2, 9, dtype=torch.bool))
    with pytest.raises(ParameterError, match="landmark_ids"):
        fit_dense(model, [torch.randn(10, 3)], landmarks=torch.randn(1, 4, 3))
