"""SA-GPA (thesis §5.4.4): closed-form angle against brute force, recovery of known motions."""

from __future__ import annotations

import math

import pytest
import torch

from tests.symmetry.faces import grid_face
from torchcranio.errors import ShapeError
from torchcranio.symmetry.sagpa import rotation_x, sa_gpa, x_rotation_angle
from torchcranio.symmetry.topology import reflect


def test_closed_form_angle_matches_a_dense_search():
    g = torch.Generator().manual_seed(0)
    src = torch.randn(1, 30, 3, generator=g, dtype=torch.float64)
    tgt = torch.randn(30, 3, generator=g, dtype=torch.float64)
    theta = x_rotation_angle(src, tgt)[0]
    grid = torch.linspace(-math.pi, math.pi, 20001, dtype=torch.float64)
    cost = ((src @ rotation_x(grid).transpose(1, 2) - tgt) ** 2).sum((1, 2))
    assert abs(float(grid[cost.argmin()] - theta)) < 1e-3


@pytest.mark.parametrize("scale", [False, True])
def test_recovers_known_rotations_translations_and_scales(scale):
    v, _, sym = grid_face(13)
    g = torch.Generator().manual_seed(1)
    s = 6
    theta = (torch.rand(s, generator=g, dtype=torch.float64) - 0.5) * 1.2
    sc = 1 + 0.2 * torch.rand(s, generator=g, dtype=torch.float64) if scale else torch.ones(s)
    t = torch.randn(s, 3, generator=g, dtype=torch.float64) * 10
    t[:, 0] = 0
    shapes = sc.double()[:, None, None] * (v @ rotation_x(theta).transpose(1, 2)) + t[:, None]
    res = sa_gpa(shapes, scale=scale)
    assert res.converged
    # All aligned copies coincide and stay exactly symmetric about x = 0.
    torch.testing.assert_close(
        res.aligned, res.aligned[:1].expand_as(res.aligned), atol=1e-8, rtol=0
    )
    torch.testing.assert_close(reflect(res.aligned, sym), res.aligned, atol=1e-9, rtol=0)
    # The reported motion reproduces the aligned meshes.
    redo = res.scale[:, None, None] * (shapes @ res.rotation.transpose(1, 2))
    torch.testing.assert_close(redo + res.translation[:, None], res.aligned, atol=1e-9, rtol=0)
    # Relative motions are the generating ones (the gauge follows the first mesh).
    torch.testing.assert_close(
        res.theta + theta, (res.theta + theta)[:1].expand(s), atol=1e-8, rtol=0
    )
    assert bool((res.translation[:, 0] == 0).all())


def test_rejects_unbatched_input():
    with pytest.raises(ShapeError, match="batch"):
        sa_gpa(torch.zeros(5, 3))
