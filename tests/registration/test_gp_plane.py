"""The Gaussian-process point-to-plane fit against the closed-form Gaussian posterior."""

from __future__ import annotations

import math

import pytest
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry import point_to_surface, vertex_normals
from torchcranio.registration.gp_plane import gp_plane_fit
from torchcranio.registration.gpmm import template_basis
from torchcranio.synthetic import head_template


@pytest.fixture(scope="module")
def case():
    tpl = head_template(resolution=8)
    basis = template_basis(tpl.vertices, tpl.regions, rank=12)
    # A scan close enough that every pair passes the distance and angle gates.
    scan_v = tpl.vertices.double() * 1.01 + torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    return tpl, basis, scan_v


def test_one_iteration_is_the_gaussian_posterior_mean(case):
    tpl, basis, scan_v = case
    ids = torch.tensor([tpl.landmarks[n] for n in list(tpl.landmarks)[:5]])
    lm = scan_v[ids] + 0.5
    out = gp_plane_fit(tpl.vertices, tpl.triangles, scan_v, tpl.triangles, basis, ids, lm,
                       noise=4.0, landmark_noise=0.25, iterations=1, max_angle=90.0)  # fmt: skip
    # Independent: the observations y = H b + e, b ~ N(0, I), e ~ N(0, R), in the dual form
    # E[b | y] = Hᵀ (H Hᵀ + R)⁻¹ y, with the closest points from the KD-tree search.
    x0 = tpl.vertices.double()
    psi = basis.eigenvectors.double() * basis.eigenvalues.double().clamp_min(0).sqrt()
    proj = point_to_surface(x0, scan_v, tpl.triangles, method="kdtree")
    vn = vertex_normals(scan_v, tpl.triangles)
    n = (vn[tpl.triangles[proj.triangle]] * proj.barycentric.unsqueeze(-1)).sum(1)
    n = n / n.norm(dim=1, keepdim=True)
    r = psi.shape[1]
    h_plane = torch.einsum("ik,ij->ikj", psi, n).reshape(-1, 3 * r)
    y_plane = ((proj.point - x0) * n).sum(1)
    h_lm = torch.kron(psi[ids], torch.eye(3, dtype=torch.float64))
    y_lm = (lm.double() - x0[ids]).reshape(-1)
    h = torch.cat([h_plane, h_lm])
    y = torch.cat([y_plane, y_lm])
    noise = torch.cat([torch.full((h_plane.shape[0],), 4.0), torch.full((h_lm.shape[0],), 0.25)])
    b = h.T @ torch.linalg.solve(h @ h.T + torch.diag(noise.double()), y)
    torch.testing.assert_close(out.coefficients.reshape(-1), b, atol=1e-8, rtol=0)
    torch.testing.assert_close(out.vertices.double(), x0 + psi @ b.reshape(r, 3), atol=1e-7, rtol=0)


def test_fit_moves_the_template_onto_the_scan(case):
    tpl, basis, scan_v = case
    before = point_to_surface(tpl.vertices.double(), scan_v, tpl.triangles).distance.mean()
    out = gp_plane_fit(tpl.vertices, tpl.triangles, scan_v, tpl.triangles, basis, noise=0.25)
    after = point_to_surface(out.vertices.double(), scan_v, tpl.triangles).distance.mean()
    assert float(after) < 0.5 * float(before)
    assert math.isfinite(out.residual)


def test_bad_inputs_raise(case):
    tpl, basis, scan_v = case
    with pytest.raises(ParameterError, match="noise"):
        gp_plane_fit(tpl.vertices, tpl.triangles, scan_v, tpl.triangles, basis, noise=0.0)
    with pytest.raises(ParameterError, match="iterations"):
        gp_plane_fit(tpl.vertices, tpl.triangles, scan_v, tpl.triangles, basis, iterations=0)
    with pytest.raises(ShapeError, match="landmarks"):
        gp_plane_fit(tpl.vertices, tpl.triangles, scan_v, tpl.triangles, basis,
                     torch.tensor([0, 1]), torch.zeros(3, 3))  # fmt: skip
    with pytest.raises(ParameterError, match="both"):
        gp_plane_fit(tpl.vertices, tpl.triangles, scan_v, tpl.triangles, basis, torch.tensor([0]))
