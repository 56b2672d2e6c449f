"""SA-CPD (thesis §5.2): affine split, motion symmetrisation and the full iteration.

The symmetric split of an affine map, motion symmetrisation, and the full iteration on a synthetic
head with known correspondence.
"""

from __future__ import annotations

import math

import pytest
import torch

from torchcranio.errors import NumericalError, ParameterError, ShapeError
from torchcranio.registration.sacpd import asymmetry, sacpd, symmetric_affine, symmetrise_motion
from torchcranio.symmetry.topology import symmetric_topology


def _rotation(axis: int, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    R = torch.eye(3, dtype=torch.float64)
    i, j = [k for k in range(3) if k != axis]
    R[i, i], R[j, j], R[i, j], R[j, i] = c, c, -s, s
    return R


def test_symmetric_affine_recovers_a_symmetric_factorisation():
    R0 = _rotation(1, 0.3) @ _rotation(0, -0.2)
    U0 = torch.tensor([[1.1, 0.0, 0.0], [0.0, 0.9, 0.15], [0.0, 0.0, 1.05]], dtype=torch.float64)
    R, U, U_sx = symmetric_affine(R0 @ U0)
    torch.testing.assert_close(R, R0, atol=1e-12, rtol=0)
    torch.testing.assert_close(U, U0, atol=1e-12, rtol=0)
    torch.testing.assert_close(U_sx, U0, atol=1e-12, rtol=0)


def test_symmetric_affine_zeroes_only_the_x_shears():
    g = torch.Generator().manual_seed(0)
    B = torch.eye(3, dtype=torch.float64) + 0.2 * torch.randn(3, 3, generator=g).double()
    R, U, U_sx = symmetric_affine(B)
    torch.testing.assert_close(R @ U, B, atol=1e-12, rtol=0)
    torch.testing.assert_close(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    assert float(torch.linalg.det(R)) == pytest.approx(1.0)
    assert torch.equal(torch.tril(U, -1), torch.zeros(3, 3, dtype=torch.float64))
    assert float(U_sx[0, 1]) == 0.0 and float(U_sx[0, 2]) == 0.0
    torch.testing.assert_close(U_sx[1:], U[1:])
    torch.testing.assert_close(torch.diagonal(U_sx), torch.diagonal(U))
    # U_sx commutes with the reflection x → -x: symmetric shapes stay symmetric.
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(F @ U_sx @ F, U_sx)


def test_symmetric_affine_rejects_a_reflection():
    with pytest.raises(NumericalError, match="reflection"):
        symmetric_affine(torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)))


def test_motion_symmetrisation_is_the_least_squares_solution_of_eq_5_19():
    # Four vertices: a mirror pair (0, 2) and two self-symmetric ones (1, 3).
    sym = torch.tensor([2, 1, 0, 3])
    topo = symmetric_topology(sym)
    g = torch.Generator().manual_seed(1)
    v = torch.randn(4, 3, generator=g, dtype=torch.float64)
    out = symmetrise_motion(v, topo)
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    # Eq. 5.19 for the pair, solved densely: [I; F] a = [v_left; v_right].
    A = torch.cat([torch.eye(3, dtype=torch.float64), F])
    left, right = topo.left[0], topo.right[0]
    a = torch.linalg.lstsq(A, torch.cat([v[left], v[right]]).unsqueeze(1)).solution[:, 0]
    torch.testing.assert_close(out[left], a)
    torch.testing.assert_close(out[right], F @ a)  # eq. 5.18
    # Eq. 5.22: self-symmetric motion projected onto the plane.
    torch.testing.assert_close(out[1], v[1] * torch.tensor([0.0, 1.0, 1.0]).double())
    torch.testing.assert_close(symmetrise_motion(out, topo), out)  # a projection


@pytest.fixture(scope="module")
def head():
    from torchcranio.synthetic import head_template

    return head_template(8)


def _symmetric_target(v: torch.Tensor) -> torch.Tensor:
    # Anisotropic scale, a y-z shear and a smooth symmetric bulge (cos of x is even).
    u = v * torch.tensor([1.06, 0.95, 1.02], dtype=torch.float64)
    u[:, 1] += 0.05 * u[:, 2]
    u[:, 2] += 6.0 * torch.cos(u[:, 0] / 45.0) * torch.exp(-((u[:, 1] / 80.0) ** 2))
    return u


def test_sacpd_recovers_pose_and_stays_exactly_symmetric(head):
    v = head.vertices
    R0 = _rotation(1, 0.15) @ _rotation(0, 0.08)
    t0 = torch.tensor([4.0, -3.0, 6.0], dtype=torch.float64)
    truth = _symmetric_target(v)
    target = truth @ R0.T + t0
    res = sacpd(v, target, head.sym, max_iter=3, beta=0.5, lam=1.0, low_rank=30)
    size = float((v.amax(0) - v.amin(0)).norm())
    assert float(asymmetry(res.points, head.sym)) <= 1e-5 * size
    self_ids = (head.sym == torch.arange(head.n_vertices)).nonzero()[:, 0]
    assert float(res.points[self_ids, 0].abs().max()) <= 1e-5 * size
    # The rotation goes to the frames, not into the template.
    angle = torch.arccos(((torch.trace(res.R.T @ R0) - 1) / 2).clamp(-1, 1))
    assert float(angle) < math.radians(1.0)
    err = (res.on_target() - target).norm(dim=1)
    assert float(err.mean()) < 1.0
    torch.testing.assert_close(res.on_target(), res.points @ res.R.T + res.t)


def test_sacpd_slides_less_along_the_contour_than_cpd(head):
    from torchcranio.registration import cpd

    v = head.vertices
    truth = _symmetric_target(v) @ _rotation(1, 0.1).T
    sym_res = sacpd(v, truth, head.sym, max_iter=2, beta=0.5, lam=1.0, low_rank=30)
    aff = cpd.affine(v, truth)
    plain = cpd.nonrigid(aff.points, truth, beta=0.5, lam=1.0, low_rank=30, max_iter=60)
    self_ids = (head.sym == torch.arange(head.n_vertices)).nonzero()[:, 0]
    e_sym = (sym_res.on_target() - truth)[self_ids].norm(dim=1).mean()
    e_cpd = (plain.points - truth)[self_ids].norm(dim=1).mean()
    assert float(e_sym) < float(e_cpd)


def test_sacpd_batched_matches_unbatched(head):
    v = head.vertices
    target = _symmetric_target(v)
    one = sacpd(v, target, head.sym, max_iter=1, nonrigid_max_iter=10, low_rank=20)
    two = sacpd(
        torch.stack([v, v]),
        torch.stack([target, target]),
        head.sym,
        max_iter=1,
        nonrigid_max_iter=10,
        low_rank=20,
    )
    assert two.points.shape == (2, *v.shape)
    torch.testing.assert_close(two.points[1], one.points)
    torch.testing.assert_close(two.R[0], one.R)


def test_sacpd_validates_input(head):
    v = head.vertices
    with pytest.raises(ParameterError, match="not symmetric"):
        sacpd(v + torch.tensor([30.0, 0.0, 0.0], dtype=torch.float64), v, head.sym)
    with pytest.raises(ShapeError, match="sym"):
        sacpd(v[:-1], v, head.sym)
    with pytest.raises(ParameterError, match="max_iter"):
        sacpd(v, v, head.sym, max_iter=0)
    with pytest.raises(ParameterError, match="trim"):
        sacpd(v, v, head.sym, trim=0.5)
