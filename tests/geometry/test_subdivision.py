"""Loop subdivision against trimesh.remesh.subdivide_loop and the scheme's invariants."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from tests.geometry._geometry_meshes import MESHES
from torchcranio.errors import MeshError, ParameterError
from torchcranio.geometry import face_normals, loop_subdivide, loop_subdivision_matrix


def _match_trimesh(v, f, iterations):
    nv, nf = loop_subdivide(torch.from_numpy(v), torch.from_numpy(f), iterations)
    tv, tf = trimesh.remesh.subdivide_loop(v, f, iterations=iterations)
    nv, nf = nv.numpy(), nf.numpy()
    assert nf.shape == tf.shape and nv.shape == tv.shape
    # Both number new triangles face by face in the same pattern; only the edge order differs.
    to_ours = np.full(len(tv), -1)
    to_ours[tf.reshape(-1)] = nf.reshape(-1)
    assert np.array_equal(to_ours[tf], nf)
    return np.abs(tv - nv[to_ours]).max()


@pytest.mark.parametrize("name", ["icosphere_perturbed", "capsule", "hemisphere"])
@pytest.mark.parametrize("iterations", [1, 2])
def test_matches_trimesh(name, iterations):
    v, f = MESHES[name]
    assert _match_trimesh(v, f, iterations) < 1e-12


def test_flat_grid_boundary_rules():
    # A planar grid stays planar and its straight boundary stays straight. (trimesh differs at
    # the two grid corners that have a single triangle: it also counts the boundary vertex joined
    # through an interior edge as a boundary neighbour, so its weights there sum to 9/8.)
    v, f = MESHES["grid_obtuse"]  # an 8 × 6 grid
    nv, nf = loop_subdivide(v, f, 1)
    assert torch.all(nv[:, 2] == 0)
    lo, hi = v[:, 1].min(), v[:, 1].max()
    on_edge = np.isclose(v[:, 1], lo) | np.isclose(v[:, 1], hi)
    on_edge[[0, 5, 42, 47]] = False  # the corners are rounded off (no crease rule)
    assert np.allclose(nv[: len(v)].numpy()[on_edge, 1], v[on_edge, 1])
    # New vertices on a boundary edge are its midpoints.
    mid = nv[len(v) :].numpy()
    assert np.isclose(mid[:, 1], lo).sum() == 7 and np.isclose(mid[:, 1], hi).sum() == 7
    # Convex weights: every row sums to one.
    S, _ = loop_subdivision_matrix(f, len(v), 2)
    dense = S.to_dense()
    assert torch.allclose(dense.sum(1), torch.ones(dense.shape[0], dtype=torch.float64))
    assert (dense >= 0).all()


def test_batched_matrix_and_gradients():
    v, f = MESHES["capsule"]
    vb = torch.stack([torch.from_numpy(v), 1.5 * torch.from_numpy(v)]).requires_grad_(True)
    nv, nf = loop_subdivide(vb, f, 1)
    assert nv.shape == (
        2,
        len(v) + len(np.unique(np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), 1), axis=0)),
        3,
    )
    assert torch.allclose(nv[1], 1.5 * nv[0])
    S, f2 = loop_subdivision_matrix(f, len(v), 1)
    assert torch.equal(f2, nf)
    (g,) = torch.autograd.grad(nv[0, 0, 0], vb)
    assert torch.allclose(g[0, :, 0], S.to_dense()[0])
    # Orientation is kept: outward normals on the subdivided closed surface.
    fn = face_normals(nv[0].detach(), nf)
    centroids = nv[0].detach()[nf].mean(1)
    assert ((fn * centroids).sum(1) > 0).all()


def test_iterations_zero_and_errors():
    v, f = MESHES["grid"]
    nv, nf = loop_subdivide(v, f, 0)
    assert torch.allclose(nv, torch.from_numpy(v)) and torch.equal(nf, torch.from_numpy(f))
    with pytest.raises(ParameterError, match="iterations"):
        loop_subdivide(v, f, -1)
    # Three triangles sharing one edge.
    fan = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(MeshError, match="more than two triangles"):
        loop_subdivide(np.random.default_rng(0).normal(size=(5, 3)), fan)
