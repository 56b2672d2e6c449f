"""Face and vertex normals against libigl's area-weighted per-vertex normals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.errors import ShapeError
from torchcranio.geometry import face_normals, vertex_normals

igl = pytest.importorskip("igl")


def test_vertex_normals_match_libigl(test_mesh):
    name, v, f = test_mesh
    n = vertex_normals(torch.from_numpy(v), torch.from_numpy(f))
    ref = igl.per_vertex_normals(v, f, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA)
    np.testing.assert_allclose(n.numpy(), ref, atol=1e-10, err_msg=name)


def test_face_normals_and_batching():
    from tests.geometry._geometry_meshes import MESHES

    v, f = MESHES["icosphere_perturbed"]
    fn = face_normals(torch.from_numpy(v), torch.from_numpy(f))
    np.testing.assert_allclose(fn.numpy(), igl.per_face_normals(v, f, np.zeros(3)), atol=1e-12)
    # Outward on a sphere-like closed mesh (counter-clockwise triangles).
    centroids = v[f].mean(1)
    assert (np.einsum("ij,ij->i", fn.numpy(), centroids) > 0).all()
    vb = torch.stack([torch.from_numpy(v), 2.0 * torch.from_numpy(v) + 1.0])
    nb = vertex_normals(vb, torch.from_numpy(f))
    assert nb.shape == (2, len(v), 3)
    # Scaling and translating leave the normals unchanged.
    assert torch.allclose(nb[0], nb[1], atol=1e-12)
    area2 = face_normals(torch.from_numpy(v), torch.from_numpy(f), normalized=False).norm(dim=-1)
    np.testing.assert_allclose(area2.numpy(), igl.doublearea(v, f), rtol=1e-12)


def test_isolated_vertex_and_degenerate_face_give_zero():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [2, 0, 0]])
    f = torch.tensor([[0, 1, 2], [0, 1, 4]])  # the second triangle is collinear
    n = vertex_normals(v, f)
    assert torch.isfinite(n).all()
    assert torch.equal(n[3], torch.zeros(3))
    assert torch.allclose(n[4], torch.zeros(3)) and torch.allclose(n[0], torch.tensor([0, 0, 1.0]))


def test_bad_shapes():
    with pytest.raises(ShapeError, match="vertices"):
        vertex_normals(torch.zeros(4, 2), torch.tensor([[0, 1, 2]]))
    with pytest.raises(ShapeError, match="triangles"):
        face_normals(torch.zeros(4, 3), torch.tensor([0, 1, 2]))
