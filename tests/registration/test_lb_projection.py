"""LB mesh editing and LB-regularised projection (thesis eq. 4.1, 4.4) against dense references."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError
from torchcranio.registration.lb_projection import laplacian_editing, lb_projection


def _sphere(subdivisions: int = 2, radius: float = 50.0):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torch.tensor(m.vertices), torch.tensor(m.faces, dtype=torch.int64)


def _dense_reference(v, f, ids, pos, lam):
    """Dense lstsq of [λL; S] X = [λ L X0; C] with libigl's cotangent matrix."""
    igl = pytest.importorskip("igl")
    L = igl.cotmatrix(v.numpy(), f.numpy()).toarray()
    S = np.zeros((len(ids), len(v)))
    S[np.arange(len(ids)), ids.numpy()] = 1.0
    A = np.vstack([lam * L, S])
    b = np.vstack([lam * L @ v.numpy(), pos.numpy()])
    return np.linalg.lstsq(A, b, rcond=None)[0]


@pytest.mark.parametrize("lam", [0.1, 1.0, 10.0])
def test_editing_matches_dense_least_squares(lam):
    v, f = _sphere(2)
    g = torch.Generator().manual_seed(1)
    ids = torch.randperm(v.shape[0], generator=g)[:15]
    pos = v[ids] + 5.0 * torch.randn(15, 3, generator=g, dtype=torch.float64)
    out = laplacian_editing(v, f, ids, pos, stiffness=lam)
    ref = _dense_reference(v, f, ids, pos, lam)
    np.testing.assert_allclose(out.numpy(), ref, atol=1e-8)


def test_editing_translation_is_exact():
    # L annihilates constants: moving every handle by t moves the whole mesh by t.
    v, f = _sphere(2)
    ids = torch.arange(0, v.shape[0], 7)
    t = torch.tensor([3.0, -2.0, 7.5], dtype=torch.float64)
    out = laplacian_editing(v, f, ids, v[ids] + t, stiffness=2.0)
    torch.testing.assert_close(out, v + t, atol=1e-9, rtol=0)


def test_editing_stiffness_limits():
    v, f = _sphere(2)
    ids = torch.tensor([0, 5, 17, 40])
    pos = v[ids] + torch.tensor([0.0, 0.0, 10.0], dtype=torch.float64) * torch.tensor(
        [[1.0], [-1.0], [0.5], [0.0]], dtype=torch.float64
    )
    soft = laplacian_editing(v, f, ids, pos, stiffness=1e-4)
    stiff = laplacian_editing(v, f, ids, pos, stiffness=1e4)
    # λ → 0: the handles reach their targets; λ → ∞: the shape is kept (up to a translation).
    assert (soft[ids] - pos).norm(dim=1).max() < 1e-3
    shift = (stiff - v).mean(0)
    assert (stiff - v - shift).norm(dim=1).max() < 1e-2


def test_editing_validates_input():
    v, f = _sphere(1)
    with pytest.raises(ParameterError, match="stiffness"):
        laplacian_editing(v, f, torch.tensor([0]), v[:1], stiffness=0.0)
    with pytest.raises(ShapeError, match="constraint_positions"):
        laplacian_editing(v, f, torch.tensor([0, 1]), v[:1])
    with pytest.raises(ParameterError, match="constraint_ids"):
        laplacian_editing(v, f, torch.tensor([v.shape[0]]), v[:1])


def test_projection_onto_shifted_copy_is_exact():
    # Offsets well below the vertex spacing keep every vertex its own mutual nearest neighbour.
    v, f = _sphere(2)
    t = torch.tensor([0.4, -0.3, 0.2], dtype=torch.float64)
    res = lb_projection(v, f, v + t, stiffness=1.0)
    assert bool(res.constrained.all())
    torch.testing.assert_close(res.vertices, v + t, atol=1e-9, rtol=0)


def test_projection_ignores_a_hole_and_outliers():
    v, f = _sphere(3)
    n = v / v.norm(dim=1, keepdim=True)
    target = v + 1.0 * n  # the surface inflated by 1 mm
    hole = v[:, 2] > 35.0  # a cap of the target is missing
    g = torch.Generator().manual_seed(0)
    outliers = 200.0 * torch.randn(50, 3, generator=g, dtype=torch.float64)
    x = torch.cat([target[~hole], outliers])
    res = lb_projection(v, f, x, stiffness=1.0)
    # No vertex over the hole has a mutual partner except along its rim.
    inner = v[:, 2] > 40.0
    assert not bool(res.constrained[inner].any())
    # Vertices over the hole follow their neighbours instead of collapsing onto the rim.
    err = (res.vertices - target).norm(dim=1)
    assert float(err[~hole].median()) < 0.05
    assert float(err[inner].max()) < 2.5
    # Naive nearest-neighbour projection would drag the cap's centre down to the rim.
    nn_drop = (target[inner] - x[torch.cdist(target[inner], x).argmin(1)]).norm(dim=1).max()
    assert float(nn_drop) > 10.0


def test_projection_batched_equals_unbatched():
    v, f = _sphere(2)
    g = torch.Generator().manual_seed(3)
    x = torch.stack([v * 1.01, v + 0.5 * torch.randn(v.shape, generator=g, dtype=torch.float64)])
    batch = lb_projection(torch.stack([v, v]), f, x, stiffness=0.5)
    for b in range(2):
        one = lb_projection(v, f, x[b], stiffness=0.5)
        torch.testing.assert_close(batch.vertices[b], one.vertices)
        assert torch.equal(batch.constrained[b], one.constrained)


def test_projection_without_any_pair_is_an_error():
    v, f = _sphere(1)
    with pytest.raises(DegenerateInputError, match="mutual nearest neighbour"):
        lb_projection(v, f, v + 100.0, max_distance=1.0)
