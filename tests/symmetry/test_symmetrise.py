"""Point-set symmetrisation (thesis §5.4.3, §5.5.4): invariance, limits and the bent nose."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.symmetry.faces import grid_face
from torchcranio.errors import ParameterError
from torchcranio.geometry import cotangent_laplacian, to_scipy_sparse
from torchcranio.symmetry.symmetrise import symmetrise
from torchcranio.symmetry.topology import reflect, symmetrise_average


def _bend_nose(v: torch.Tensor, phi: float) -> torch.Tensor:
    """Tilt the nose sideways: rotate about the vertical axis by an angle fading away from it."""
    x, y, z = v.unbind(-1)
    a = phi * torch.exp(-(x**2) / (2 * 12.0**2)) / (1 + torch.exp(-(y + 10.0) / 6.0))
    c, s = torch.cos(a), torch.sin(a)
    return torch.stack([c * x + s * z, y, -s * x + c * z], -1)


def _geodesic_pair_distances(v, tri, pairs):
    """Exact geodesic distance between the members of each pair (libigl)."""
    igl = pytest.importorskip("igl")
    vn, fn = v.numpy(), tri.numpy().astype(np.int64)
    out = []
    for i, j in pairs:
        none = np.array([], dtype=np.int64)
        d = igl.exact_geodesic(vn, fn, np.array([i]), none, np.array([j]), none)
        out.append(float(np.ravel(d)[0]))
    return np.array(out)


@pytest.mark.parametrize("rotation_invariant", [False, True])
@pytest.mark.parametrize("laplacian", ["subject", "mean"])
def test_symmetric_mesh_is_unchanged(rotation_invariant, laplacian):
    v, tri, sym = grid_face(15)
    out = symmetrise(v, sym, tri, rotation_invariant=rotation_invariant, laplacian=laplacian)
    torch.testing.assert_close(out, v, atol=1e-9, rtol=0)


def test_zero_smoothness_is_averaging_and_output_is_symmetric():
    v, tri, sym = grid_face(15)
    g = torch.Generator().manual_seed(0)
    noisy = v + torch.randn(v.shape, generator=g, dtype=torch.float64)
    torch.testing.assert_close(
        symmetrise(noisy, sym, tri, smoothness=0.0), symmetrise_average(noisy, sym)
    )
    out = symmetrise(noisy[None].repeat(2, 1, 1), sym, tri)
    assert out.shape == (2, *v.shape)
    torch.testing.assert_close(reflect(out, sym), out, atol=1e-10, rtol=0)


def test_linear_variant_solves_the_stated_least_squares_problem():
    """Independent reference: the dense 3N-variable problem min ‖Tu − x‖² + λ‖L(Tu) − Lx‖²."""
    v, tri, sym = grid_face(9)
    g = torch.Generator().manual_seed(3)
    x = v + 0.5 * torch.randn(v.shape, generator=g, dtype=torch.float64)
    lam = 7.0
    out = symmetrise(x, sym, tri, smoothness=lam, rotation_invariant=False)
    lap = to_scipy_sparse(cotangent_laplacian(x, tri)).toarray()
    n = v.shape[0]
    # Symmetric meshes as the null space of (I - reflection) over vec(X).
    refl = np.zeros((3 * n, 3 * n))
    for i, j in enumerate(sym.tolist()):
        for c, sgn in enumerate((-1.0, 1.0, 1.0)):
            refl[3 * i + c, 3 * j + c] = sgn
    basis = np.linalg.svd(np.eye(3 * n) - refl)[2][np.linalg.matrix_rank(np.eye(3 * n) - refl) :].T
    big_l = np.kron(lap, np.eye(3))
    a = np.vstack([basis, np.sqrt(lam) * big_l @ basis])
    xv = x.numpy().reshape(-1)
    b = np.concatenate([xv, np.sqrt(lam) * big_l @ xv])
    ref = basis @ np.linalg.lstsq(a, b, rcond=None)[0]
    np.testing.assert_allclose(out.numpy().reshape(-1), ref, atol=1e-8)


def test_bent_nose_keeps_its_width_better_than_averaging():
    """Thesis §5.5.4: symmetric-pair distances change less than with linear averaging."""
    v, tri, sym = grid_face(31)
    bent = _bend_nose(v, 0.3)
    avg = symmetrise_average(bent, sym)
    ours = symmetrise(bent, sym, tri)
    left = torch.nonzero(v[:, 0] > 0).flatten()
    nose = left[(v[left, 0] < 15) & (v[left, 1] > -10)]
    pairs = list(zip(nose.tolist(), sym[nose].tolist()))

    def euclid(m):
        return (m[nose] - m[sym[nose]]).norm(dim=1).numpy()

    e_avg = np.abs(euclid(avg) - euclid(bent)).mean()
    e_ours = np.abs(euclid(ours) - euclid(bent)).mean()
    assert e_ours < 0.92 * e_avg, (e_ours, e_avg)
    sub = pairs[:: max(1, len(pairs) // 25)]
    g_bent = _geodesic_pair_distances(bent, tri, sub)
    g_avg = np.abs(_geodesic_pair_distances(avg, tri, sub) - g_bent).mean()
    g_ours = np.abs(_geodesic_pair_distances(ours, tri, sub) - g_bent).mean()
    assert g_ours < g_avg, (g_ours, g_avg)
    # And the result is closer to the unbent (true symmetric) nose.
    assert (ours - v)[nose].norm(dim=1).mean() < (avg - v)[nose].norm(dim=1).mean()


def test_bad_arguments():
    v, tri, sym = grid_face(5)
    with pytest.raises(ParameterError, match="smoothness"):
        symmetrise(v, sym, tri, smoothness=-1.0)
    with pytest.raises(ParameterError, match="laplacian"):
        symmetrise(v, sym, tri, laplacian="template")
