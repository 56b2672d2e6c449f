"""The ear augmentation loop (thesis §6.1).

Eq. 6.5 against a dense least-squares reference and its λ → 0 limit, and augmentation lowering the
test landmark error against Initial-v1/-v2.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torchcranio
from torchcranio.building.ear import augment_landmark_sets, edit_to_landmarks, pose_meshes
from torchcranio.fitting import fit_landmarks_2d
from torchcranio.geometry import CoordinateLeastSquares, cotangent_laplacian, selection_matrix
from torchcranio.synthetic import ear_collection, ear_template


@pytest.fixture(scope="module")
def template():
    return ear_template(1.2)


def _posed(template, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = torchcranio.camera.axis_angle_to_matrix(
        0.3 * torch.randn(2, 3, generator=g, dtype=torch.float64)
    )
    s = torch.tensor([2.0, 3.0], dtype=torch.float64)
    t = torch.tensor([[100.0, 120.0], [90.0, 80.0]], dtype=torch.float64)
    return pose_meshes(template.vertices.expand(2, -1, -1), R, s, t)


def _small_mesh():
    # A bumpy 9 x 9 grid (81 vertices), small enough for a dense reference solve.
    u, v = np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9))
    pts = np.c_[10 * u.ravel(), 10 * v.ravel(), 2 * np.sin(3 * u.ravel()) * np.cos(2 * v.ravel())]
    q = np.arange(81).reshape(9, 9)
    a, b, c, d = q[:-1, :-1].ravel(), q[:-1, 1:].ravel(), q[1:, 1:].ravel(), q[1:, :-1].ravel()
    tri = np.concatenate([np.c_[a, b, c], np.c_[a, c, d]])
    return torch.from_numpy(pts), torch.from_numpy(tri)


def test_eq_6_5_matches_a_dense_least_squares_reference():
    v, f = _small_mesh()
    ids = torch.tensor([0, 8, 40, 72, 80, 20, 60])
    g = torch.Generator().manual_seed(1)
    R = torchcranio.camera.axis_angle_to_matrix(
        0.3 * torch.randn(2, 3, generator=g, dtype=torch.float64)
    )
    posed = pose_meshes(
        v.expand(2, -1, -1), R, torch.tensor([2.0, 3.0]).double(), torch.zeros(2, 2).double()
    )
    x = posed[:, ids, :2] + 3.0 * torch.randn(2, ids.numel(), 2, generator=g, dtype=torch.float64)
    lam = 0.7
    out = edit_to_landmarks(posed, f, ids, x, lam)
    # Dense 3N-column system of eq. 6.5: [λ L₃; G S; anchor] X = [λ L₃ X₀; x; mean z].
    L = cotangent_laplacian(v, f).to_dense().numpy()
    n, m = L.shape[0], ids.numel()
    L3 = np.kron(L, np.eye(3))
    GS = np.zeros((2 * m, 3 * n))
    for k, i in enumerate(ids.tolist()):
        GS[2 * k, 3 * i], GS[2 * k + 1, 3 * i + 1] = 1.0, 1.0
    anchor = np.zeros((1, 3 * n))
    anchor[0, 3 * ids.numpy() + 2] = 1.0 / m
    A = np.vstack([lam * L3, GS, anchor])
    for b in range(2):
        x0 = posed[b].numpy().reshape(-1)
        rhs = np.concatenate([lam * L3 @ x0, x[b].numpy().reshape(-1), anchor @ x0])
        ref = np.linalg.lstsq(A, rhs, rcond=None)[0].reshape(n, 3)
        np.testing.assert_allclose(out[b].numpy(), ref, atol=1e-7)
    # z is only anchored, and L does not couple coordinates: z stays as posed.
    torch.testing.assert_close(out[..., 2], posed[..., 2], rtol=0, atol=1e-6)


def test_eq_6_5_meets_the_landmarks_as_lambda_goes_to_zero(template):
    posed = _posed(template, seed=2)
    ids = template.landmark_indices()
    x = posed[:, ids, :2] + 4.0 * torch.randn(2, 55, 2, generator=torch.Generator().manual_seed(3))
    errors = []
    for lam in (1.0, 0.1, 1e-3):
        out = edit_to_landmarks(posed, template.triangles, ids, x, lam)
        errors.append(float((out[:, ids, :2] - x).norm(dim=-1).max()))
    assert errors[0] > errors[1] > errors[2] and errors[2] < 1e-3


def test_coordinate_least_squares_shares_factorisations():
    t = ear_template(1.2)
    L = cotangent_laplacian(t.vertices, t.triangles)
    ids = t.landmark_indices()
    anchor = selection_matrix(ids[None], t.n_vertices, torch.full((1, 55), 1 / 55))
    solver = CoordinateLeastSquares(L, [ids, ids, anchor], lam=0.5)
    assert [c for c, _ in solver.groups] == [[0, 1], [2]]
    with pytest.raises(torchcranio.ShapeError):
        solver.solve(t.vertices[:, :2], [ids.double()] * 3)


@pytest.fixture(scope="module")
def collection():
    return ear_collection(7, n_train=60, n_test=24, n_pairs=4, spacing=1.2)


def test_augmentation_lowers_the_test_landmark_error(collection):
    c = collection
    ids = c.landmark_ids
    res = torchcranio.build_ear_model(
        c.meshes, c.train_landmarks_2d, c.triangles, c.landmark_ids, max_rounds=1
    )
    assert res.model.metadata["landmark_ids"] == ids.tolist()
    assert len(res.history) == 1 and res.history[0].n_samples == 80
    h = res.history[0]
    assert h.edited_error_px < h.fit_error_px  # editing moves the landmarks towards the marks

    def test_error(model, steps):
        out = augment_landmark_sets(
            model,
            c.test_landmarks_2d,
            ids,
            fit=fit_landmarks_2d,
            n_components=min(40, model.n_components),
            stiffness=3.0,
            denoise=steps,
            edit=steps,
        )
        return float(out.edited_error.mean())

    v2 = test_error(res.initial, False)  # Initial-v2: fitting only
    v1 = test_error(res.initial, True)  # Initial-v1: A-C with the 20-mesh model
    aug = test_error(res.model, True)
    assert aug < v1 < v2
    assert test_error(res.model, False) < v2  # also as a plain fitting prior


def test_denoise_matches_a_dense_cpd_and_lb_projection_reference():
    # With every vertex a Nyström point the kernel is exact, so the batched spectral form of
    # step (B) must equal CPD's M-step / σ² loop with the dense kernel, then the dense
    # least-squares LB projection [λL; I] X = [λ L Y; T].
    from torchcranio.building.ear import denoise_ears

    y, f = _small_mesh()
    g = torch.Generator().manual_seed(4)
    x = y + torch.randn(3, 81, 3, generator=g, dtype=torch.float64)
    beta, cpd_lam, stiff = 4.0, 2.0, 0.8
    out = denoise_ears(y, x, f, beta=beta, lam=cpd_lam, stiffness=stiff, n_iter=5, n_landmarks=81)
    G = np.exp(-torch.cdist(y, y).square().numpy() / (2 * beta**2))
    L = cotangent_laplacian(y, f).to_dense().numpy()
    A = np.vstack([stiff * L, np.eye(81)])
    for b in range(3):
        d = (x[b] - y).numpy()
        sigma2 = (d**2).sum() / (3 * 81)
        for _ in range(5):
            moved = G @ np.linalg.solve(G + cpd_lam * sigma2 * np.eye(81), d)
            sigma2 = ((d - moved) ** 2).sum() / (3 * 81)
        T = y.numpy() + moved
        ref = np.linalg.lstsq(A, np.vstack([stiff * L @ y.numpy(), T]), rcond=None)[0]
        np.testing.assert_allclose(out[b].numpy(), ref, atol=1e-6)


def test_denoise_equals_the_vertex_space_em_with_a_nystrom_kernel():
    # Fewer Nyström points than vertices: the (B, k, 3) EM loop and the basis pushed through
    # the LB projection must give what the EM loop in vertex space and the projection of every
    # mesh give (the form without sharing).
    from torchcranio.building.ear import _nystrom_basis, denoise_ears
    from torchcranio.geometry import SparseLeastSquares

    y, f = _small_mesh()
    g = torch.Generator().manual_seed(5)
    x = y + 0.5 * torch.randn(3, *y.shape, generator=g, dtype=torch.float64)
    out = denoise_ears(y, x, f, n_landmarks=30)
    Q, ev = _nystrom_basis(y, 6.0, 30, 0)
    d = x - y
    n = y.shape[0]
    sigma2 = d.square().sum((1, 2)) / (3 * n)
    coef = torch.einsum("nk,bnd->bkd", Q, d)
    for _ in range(5):
        filt = ev[None] / (ev[None] + 2.0 * sigma2[:, None])
        moved = torch.einsum("nk,bkd->bnd", Q, coef * filt[..., None])
        sigma2 = ((d - moved).square().sum((1, 2)) / (3 * n)).clamp_min(1e-12)
    solver = SparseLeastSquares(cotangent_laplacian(y, f), torch.arange(n), lam=1.0)
    ref = solver.solve(y.expand_as(x), y + moved)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-8)
