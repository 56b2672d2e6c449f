"""Mesh checks and repairs on meshes with known, planted problems (trimesh as a cross-check)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from tests.geometry._geometry_meshes import MESHES
from torchcranio import Mesh
from torchcranio.errors import MeshError, ParameterError
from torchcranio.geometry import check_mesh, face_normals


def _normals(v, f):
    return face_normals(torch.as_tensor(v, dtype=torch.float64), torch.as_tensor(f)).numpy()


@pytest.mark.parametrize("name", ["icosphere_perturbed", "hemisphere", "grid_obtuse", "capsule"])
def test_clean_meshes_pass(name):
    v, f = MESHES[name]
    r = check_mesh((v, f), strict=True)
    assert r.ok and r.repairable and r.problems() == []
    assert r.n_components == 1
    tm = trimesh.Trimesh(v, f, process=False)
    assert r.boundary_edges == len(trimesh.grouping.group_rows(tm.edges_sorted, require_count=1))
    fixed = check_mesh((v, f), fix=True)
    assert torch.equal(fixed.mesh.triangles, torch.from_numpy(f))
    assert torch.equal(fixed.vertex_map, torch.arange(len(v)))


def test_duplicate_and_unreferenced_vertices():
    v, f = MESHES["icosphere_perturbed"]
    soup_v = np.concatenate([v[f].reshape(-1, 3), np.ones((2, 3)) * 9.0])  # + 2 unused vertices
    soup_f = np.arange(3 * len(f)).reshape(-1, 3)
    r = check_mesh((soup_v, soup_f), fix=True)
    # trimesh's merge finds the same number of distinct referenced vertices.
    ref = trimesh.Trimesh(soup_v, soup_f, process=False)
    ref.merge_vertices()
    ref.remove_unreferenced_vertices()
    assert r.duplicate_vertices == len(soup_v) - len(v) - 2 + 1  # the two unused coincide
    assert r.unreferenced_vertices == 1
    assert r.mesh.n_vertices == len(ref.vertices) == len(v)
    assert r.flipped_triangles == 0 and r.degenerate_triangles == 0
    assert int((r.vertex_map == -1).sum()) == 2
    np.testing.assert_allclose(
        r.mesh.vertices.numpy()[r.vertex_map[: 3 * len(f)].numpy()], soup_v[: 3 * len(f)]
    )
    # Near-duplicates merge only with a tolerance.
    jitter = soup_v + np.random.default_rng(0).normal(scale=1e-7, size=soup_v.shape)
    assert check_mesh((jitter, soup_f)).duplicate_vertices == 0
    assert check_mesh((jitter, soup_f), tol=1e-5).duplicate_vertices == len(soup_v) - len(v) - 1


def test_degenerate_duplicate_and_flipped_triangles():
    v, f = MESHES["icosphere_perturbed"]
    rng = np.random.default_rng(1)
    flipped = rng.choice(len(f), 10, replace=False)
    bad = f.copy()
    bad[flipped] = bad[flipped][:, ::-1]
    v2 = np.concatenate([v, [[0.5, 0.5, 0.5], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]])
    extra = np.array([[0, 0, 1], [len(v), len(v) + 1, len(v) + 2]])  # repeated index, collinear
    dup = np.concatenate([f[:3], f[3:5, ::-1]])  # exact and reversed repeats
    all_f = np.concatenate([bad, extra, dup])
    r = check_mesh((v2, all_f))
    assert (r.flipped_triangles, r.degenerate_triangles, r.duplicate_triangles) == (10, 2, 5)
    assert not r.ok and r.repairable
    with pytest.raises(MeshError, match="10 flipped triangles"):
        r.raise_if_invalid()
    fixed = check_mesh((v2, all_f), fix=True, strict=True)
    assert fixed.mesh.n_triangles == len(f) and fixed.mesh.n_vertices == len(v)
    assert torch.equal(fixed.triangle_map, torch.arange(len(f)))
    # The repaired orientation is the original, outward one.
    np.testing.assert_allclose(
        _normals(fixed.mesh.vertices, fixed.mesh.triangles), _normals(v, f), atol=1e-12
    )
    assert trimesh.Trimesh(
        fixed.mesh.vertices.numpy(), fixed.mesh.triangles.numpy()
    ).is_winding_consistent
    assert check_mesh(fixed.mesh).ok


def test_inside_out_closed_and_open_meshes():
    v, f = MESHES["capsule"]
    r = check_mesh((v, f[:, ::-1].copy()), fix=True)
    assert r.flipped_triangles == len(f)
    np.testing.assert_allclose(
        _normals(r.mesh.vertices, r.mesh.triangles), _normals(v, f), atol=1e-12
    )
    # Open mesh: the minority orientation is the flipped one.
    v, f = MESHES["hemisphere"]
    bad = f.copy()
    bad[:7] = bad[:7, ::-1]
    r = check_mesh((v, bad), fix=True)
    assert r.flipped_triangles == 7
    np.testing.assert_allclose(
        _normals(r.mesh.vertices, r.mesh.triangles), _normals(v, f), atol=1e-12
    )


def test_non_manifold_and_non_orientable():
    v, f = MESHES["grid"]
    v2 = np.concatenate([v, [[0.5, 0.0, 1.0]]])
    fin = np.concatenate([f, [[0, 7, len(v)]]])  # a third triangle on the diagonal (0, 7)
    r = check_mesh((v2, fin))
    assert r.non_manifold_edges == 1 and not r.repairable
    with pytest.raises(MeshError, match="non manifold edges"):
        check_mesh((v2, fin), fix=True, strict=True)
    # A Möbius strip cannot be oriented consistently.
    n = 12
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = []
    for s in (-0.3, 0.3):
        ring.append(
            np.stack(
                [
                    (1 + s * np.cos(t / 2)) * np.cos(t),
                    (1 + s * np.cos(t / 2)) * np.sin(t),
                    s * np.sin(t / 2),
                ],
                1,
            )
        )
    mv = np.concatenate(ring)
    mf = []
    for i in range(n):
        j = (i + 1) % n
        a, b = i, i + n
        c, d = (j, j + n) if j else (n, 0)  # the half twist swaps the two rims
        mf += [[a, c, b], [b, c, d]]
    r = check_mesh((mv, np.array(mf)))
    assert r.non_orientable_edges >= 1
    assert not trimesh.Trimesh(mv, mf, process=False).is_winding_consistent


def test_landmarks_and_regions_follow_the_repair():
    v, f = MESHES["grid"]
    v2 = np.concatenate([np.zeros((1, 3)) + 50, v])  # an unused vertex in front
    mesh = Mesh(
        torch.from_numpy(v2),
        torch.from_numpy(f + 1),
        landmarks={"tip": 10, "gone": 0},
        regions={"r": torch.tensor([0, 1, 2])},
    )
    r = check_mesh(mesh, fix=True)
    assert r.mesh.landmarks == {"tip": 9}
    assert r.mesh.regions["r"].tolist() == [0, 1]
    with pytest.raises(ParameterError, match="tol"):
        check_mesh(mesh, tol=-1.0)
