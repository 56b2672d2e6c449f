"""Symmetry-plane estimation (thesis §5.4.2, eq. 5.25) against known planes and brute force."""

from __future__ import annotations

import math

import pytest
import torch

from tests.symmetry.faces import grid_face
from torchcranio.errors import DegenerateInputError
from torchcranio.symmetry.plane import align_symmetry_plane, plane_alignment, symmetry_plane
from torchcranio.symmetry.sagpa import rotation_x
from torchcranio.symmetry.topology import reflect


def _random_rotation(seed: int, scale: float = 0.4) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    w = torch.randn(3, generator=g, dtype=torch.float64) * scale
    k = torch.zeros(3, 3, dtype=torch.float64)
    k[0, 1], k[0, 2], k[1, 2] = -w[2], w[1], -w[0]
    k = k - k.T
    return torch.linalg.matrix_exp(k)


def _reflection_residual(v, sym, n, c):
    d = ((v - c) * n).sum(-1, keepdim=True)
    return ((v - 2 * d * n - v[sym]) ** 2).sum()


def test_exactly_symmetric_mesh_moved_rigidly_is_realigned_exactly():
    v, _, sym = grid_face(15)
    r = _random_rotation(1)
    t = torch.tensor([5.0, -3.0, 12.0], dtype=torch.float64)
    moved = v @ r.T + t
    normal, centre = symmetry_plane(moved, sym)
    torch.testing.assert_close(normal, r[:, 0], atol=1e-10, rtol=0)  # R maps +x to the normal
    aligned, rot, trans = align_symmetry_plane(moved, sym)
    torch.testing.assert_close(reflect(aligned, sym), aligned, atol=1e-9, rtol=0)
    torch.testing.assert_close(aligned, moved @ rot.T + trans)
    assert abs(torch.linalg.det(rot).item() - 1.0) < 1e-12


def test_plane_minimises_eq_5_25_better_than_perturbed_planes():
    v, _, sym = grid_face(15)
    g = torch.Generator().manual_seed(2)
    noisy = v + 0.8 * torch.randn(v.shape, generator=g, dtype=torch.float64)
    n, c = symmetry_plane(noisy, sym)
    best = _reflection_residual(noisy, sym, n, c)
    for k in range(20):
        dn = 0.02 * torch.randn(3, generator=g, dtype=torch.float64)
        n2 = (n + dn) / (n + dn).norm()
        c2 = c + 0.2 * torch.randn(3, generator=g, dtype=torch.float64)
        assert best <= _reflection_residual(noisy, sym, n2, c2) + 1e-9, k
    # The midpoint-only approximation of the thesis is never better on eq. 5.25.
    n3, c3 = symmetry_plane(noisy, sym, midpoints_only=True)
    assert best <= _reflection_residual(noisy, sym, n3, c3) + 1e-9


def test_plane_alignment_is_the_smallest_rotation():
    angle = 0.3
    n = torch.tensor([math.cos(angle), math.sin(angle), 0.0], dtype=torch.float64)
    r, t = plane_alignment(n, torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64))
    # A rotation about z by -angle: z is untouched.
    torch.testing.assert_close(r[2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    torch.testing.assert_close(r @ n, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    assert t[1] == 0 and t[2] == 0


def test_batched_matches_unbatched_and_rotation_about_x_is_kept():
    v, _, sym = grid_face(11)
    batch = torch.stack(
        [v @ rotation_x(torch.tensor(a, dtype=torch.float64)).T for a in (0.1, 0.5)]
    )
    aligned, _, _ = align_symmetry_plane(batch, sym)
    # Rotations about x keep the plane: nothing to undo.
    torch.testing.assert_close(aligned, batch, atol=1e-9, rtol=0)
    single, _, _ = align_symmetry_plane(batch[1], sym)
    torch.testing.assert_close(single, aligned[1])


def test_collinear_midpoints_are_rejected():
    v = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0], [2.0, 1, 0], [-2.0, 1, 0]], dtype=torch.float64)
    sym = torch.tensor([1, 0, 3, 2])
    with pytest.raises(DegenerateInputError, match="collinear"):
        symmetry_plane(v, sym, midpoints_only=True)
