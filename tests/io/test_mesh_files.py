"""Mesh and landmark files: round trips through trimesh, JSON and MeshLab .pp; typed failures."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio import FileFormatError, Mesh
from torchcranio.io import load_landmarks, load_mesh, save_landmarks, save_mesh

V = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10], [5, 5, 5]], dtype=float)
F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [1, 2, 4]])


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off", ".stl"])
def test_mesh_round_trip_keeps_vertex_order(tmp_path, suffix):
    path = save_mesh((V, F), tmp_path / f"m{suffix}")
    mesh = load_mesh(path, dtype=torch.float64)
    assert isinstance(mesh, Mesh)
    if suffix == ".stl":  # STL stores triangle soups: compare the triangles' corners
        np.testing.assert_allclose(mesh.vertices.numpy()[mesh.triangles.numpy()], V[F], atol=1e-5)
        return
    np.testing.assert_allclose(mesh.vertices.numpy(), V, atol=1e-6)
    np.testing.assert_array_equal(mesh.triangles.numpy(), F)


def test_vertex_colours_round_trip_in_ply(tmp_path):
    colours = np.linspace(0, 1, 15).reshape(5, 3)
    path = save_mesh((V, F), tmp_path / "c.ply", colors=colours)
    _, back = load_mesh(path, with_colors=True, dtype=torch.float64)
    np.testing.assert_allclose(back.numpy(), colours, atol=0.5 / 255 + 1e-9)


def test_mesh_failures(tmp_path):
    with pytest.raises(FileFormatError, match="no such file"):
        load_mesh(tmp_path / "none.obj")
    (tmp_path / "empty.obj").write_text("")
    with pytest.raises(FileFormatError, match="empty"):
        load_mesh(tmp_path / "empty.obj")
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n\x00\x01")
    with pytest.raises(FileFormatError, match="junk.ply"):
        load_mesh(tmp_path / "junk.ply")
    with pytest.raises(FileFormatError, match="suffix"):
        save_mesh((V, F), tmp_path / "m.xyz")


@pytest.mark.parametrize("suffix", [".json", ".pp"])
def test_landmark_round_trip(tmp_path, suffix):
    marks = {"nasion": torch.tensor([0.5, 20.25, 95.0]), "pronasale": [1.0, -3.0, 110.125]}
    back = load_landmarks(save_landmarks(marks, tmp_path / f"l{suffix}"))
    assert list(back) == ["nasion", "pronasale"]
    np.testing.assert_array_equal(back["pronasale"].numpy(), [1.0, -3.0, 110.125])


def test_landmark_variants_and_failures(tmp_path):
    (tmp_path / "a.json").write_text('{"landmarks": [{"id": "n", "coordinates": [1, 2, 3]}]}')
    assert load_landmarks(tmp_path / "a.json")["n"].tolist() == [1.0, 2.0, 3.0]
    (tmp_path / "b.json").write_text('{"n": 12, "m": {"x": 1, "y": 2, "z": 3}}')
    got = load_landmarks(tmp_path / "b.json")
    assert got["n"] == 12 and got["m"].tolist() == [1.0, 2.0, 3.0]
    pp = (
        '<?xml version="1.0"?><PickedPoints><point x="1" y="2" z="3" active="1" name="a"/>'
        '<point x="4" y="5" z="6" active="0" name="off"/></PickedPoints>'
    )
    (tmp_path / "c.pp").write_text(pp)
    assert list(load_landmarks(tmp_path / "c.pp")) == ["a"]
    (tmp_path / "bad.json").write_text('{"n": [1, 2]}')
    with pytest.raises(FileFormatError, match="bad.json"):
        load_landmarks(tmp_path / "bad.json")
    (tmp_path / "bad.pp").write_text("<PickedPoints><point x='a'")
    with pytest.raises(FileFormatError, match="bad.pp"):
        load_landmarks(tmp_path / "bad.pp")
    (tmp_path / "nan.json").write_text('{"n": [1, NaN, 2]}')
    with pytest.raises(FileFormatError, match="NaN"):
        load_landmarks(tmp_path / "nan.json")
