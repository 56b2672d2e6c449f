"""The Mesh container, as_mesh and the shared input checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

import torchcranio as tc
from torchcranio._checks import as_tensor, check_indices, check_points


def test_as_mesh_reads_trimesh_faces_not_corner_coordinates() -> None:
    m = trimesh.creation.icosphere(subdivisions=1)
    mesh = tc.as_mesh(m)
    assert mesh.triangles.shape == (len(m.faces), 3)
    assert torch.equal(mesh.triangles, torch.as_tensor(m.faces, dtype=torch.long))
    np.testing.assert_allclose(mesh.vertices.numpy(), m.vertices)
    back = mesh.to_trimesh()
    np.testing.assert_array_equal(back.faces, m.faces)


def test_as_mesh_accepts_tuples_and_rejects_bad_indices() -> None:
    v = torch.rand(4, 3)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    mesh = tc.as_mesh((v, f))
    assert mesh.n_vertices == 4 and mesh.n_triangles == 2
    with pytest.raises(tc.MeshError, match="1-based"):
        tc.as_mesh((v, f + 2))
    with pytest.raises(tc.ShapeError):
        tc.as_mesh((v[:, :2], f))
    with pytest.raises(tc.NonFiniteError):
        tc.as_mesh((torch.full((4, 3), float("nan")), f))
    with pytest.raises(tc.MeshError):
        tc.as_mesh(42)


def test_landmark_positions_mix_indices_and_positions() -> None:
    v = torch.arange(12.0).reshape(4, 3)
    mesh = tc.Mesh(v, torch.tensor([[0, 1, 2]]), landmarks={"a": 2, "b": torch.tensor([1.0, 2, 3])})
    pos = mesh.landmark_positions()
    assert torch.equal(pos, torch.tensor([[6.0, 7, 8], [1, 2, 3]]))
    with pytest.raises(tc.MeshError, match="'c'"):
        mesh.landmark_positions(["c"])


def test_checks() -> None:
    assert as_tensor(3.0, "x").shape == ()
    pts, batched = check_points(np.zeros((5, 3)), "p")
    assert pts.shape == (1, 5, 3) and not batched
    with pytest.raises(tc.ShapeError, match="p:"):
        check_points(np.zeros((5, 4)), "p")
    with pytest.raises(tc.ShapeError):
        as_tensor(["a", "b"], "s")
    with pytest.raises(tc.ParameterError, match=r"\[0, 3\)"):
        check_indices([0, 3], 3, "ids")
    assert isinstance(tc.ShapeError("x"), ValueError)
