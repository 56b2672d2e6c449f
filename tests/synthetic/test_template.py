"""Template head: symmetry, validity, landmarks, regions and proportions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchcranio import Mesh, ParameterError
from torchcranio.synthetic import LANDMARK_NAMES, REGION_NAMES, HeadTemplate, head_template


@pytest.fixture(scope="module")
def default():
    return head_template()


@pytest.fixture(scope="module")
def small():
    return head_template(16)


def _edges(f: np.ndarray):
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def test_default_size_and_type(default):
    assert isinstance(default, HeadTemplate) and isinstance(default, Mesh)
    assert 5000 <= default.n_vertices <= 12000
    assert default.vertices.dtype == torch.float64 and default.triangles.dtype == torch.int64


@pytest.mark.parametrize("res", [16, 30])
def test_exact_mirror_symmetry(res, default, small):
    t = default if res == 30 else small
    v, sym = t.vertices, t.sym
    assert torch.equal(sym[sym], torch.arange(t.n_vertices))
    self_ = sym == torch.arange(t.n_vertices)
    assert bool((v[self_, 0] == 0).all()) and int(self_.sum()) > 50
    assert torch.equal(v[sym], v * torch.tensor([-1.0, 1.0, 1.0], dtype=v.dtype))
    # The triangle set maps onto itself.
    f = t.triangles.numpy()
    a = {tuple(x) for x in np.sort(f, 1)}
    b = {tuple(x) for x in np.sort(sym.numpy()[f], 1)}
    assert a == b


def test_symmetry_index_sets(small):
    left, self_, right = small.symmetry_index_sets()
    assert torch.equal(small.sym[left], right)
    assert left.numel() + self_.numel() + right.numel() == small.n_vertices
    assert bool((small.vertices[left, 0] > 0).all())


@pytest.mark.parametrize("res", [16, 30])
def test_mesh_validity(res, default, small):
    t = default if res == 30 else small
    v, f = t.vertices.numpy(), t.triangles.numpy()
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_winding_consistent
    assert np.rad2deg(mesh.face_angles.min()) > 3.0  # no degenerate or needle triangles
    assert mesh.area_faces.min() > 1e-2
    # Outward orientation: signed volume of the mesh closed at the neck is positive, and the
    # normals point away from the ray centre (no flipped faces anywhere).
    c = t.centre.numpy()
    n = mesh.face_normals
    assert bool(((n * (mesh.triangles_center - c)).sum(1) > 0).all())
    # Edges: every edge is shared by two faces except one boundary loop at the neck.
    edges, count = _edges(f)
    assert count.max() == 2
    boundary = edges[count == 1]
    bv = np.unique(boundary)
    assert len(bv) == len(boundary)  # one vertex-simple loop: as many vertices as edges
    assert v[bv, 1].max() < -100.0 and mesh.euler_number == 1


def test_landmarks_and_regions(small):
    assert tuple(small.landmarks) == LANDMARK_NAMES
    sym = small.sym
    for name, i in small.landmarks.items():
        assert 0 <= i < small.n_vertices
        if name.endswith("_l"):
            assert small.landmarks[name[:-2] + "_r"] == int(sym[i])
            assert small.vertices[i, 0] > 0
        elif not name.endswith("_r"):
            assert int(sym[i]) == i  # midline landmarks lie on the symmetry plane
    assert tuple(small.regions) == REGION_NAMES
    lab = small.region_of()
    assert bool((lab >= 0).all())
    assert sum(r.numel() for r in small.regions.values()) == small.n_vertices
    ear_l, ear_r = small.regions["ear_l"], small.regions["ear_r"]
    assert torch.equal(torch.sort(sym[ear_l]).values, ear_r)
    for name in ("superaurale_l", "subaurale_l"):
        assert small.landmarks[name] in set(ear_l.tolist())


def _dist(t, a, b):
    return float((t.vertices[t.landmarks[a]] - t.vertices[t.landmarks[b]]).norm())


def test_adult_proportions(default):
    # Farkas (1994) adult means, sexes pooled, with a few standard deviations of slack.
    assert 180 < _dist(default, "glabella", "opisthocranion") < 200
    assert 140 < _dist(default, "eurion_l", "eurion_r") < 158
    assert 108 < _dist(default, "nasion", "gnathion") < 128
    assert 45 < _dist(default, "nasion", "subnasale") < 60
    assert 28 < _dist(default, "alare_l", "alare_r") < 40
    assert 28 < _dist(default, "endocanthion_l", "endocanthion_r") < 38
    assert 82 < _dist(default, "exocanthion_l", "exocanthion_r") < 100
    assert 44 < _dist(default, "cheilion_l", "cheilion_r") < 60
    assert 52 < _dist(default, "superaurale_l", "subaurale_l") < 72
    v = default.vertices
    assert float(v[default.landmarks["pronasale"], 2]) == pytest.approx(float(v[:, 2].max()))
    assert float(v[default.landmarks["vertex"], 1]) == pytest.approx(float(v[:, 1].max()))


def test_ears_stand_off_the_scalp(small):
    # A pinna, not a bump: the ear region reaches well beyond the skull's breadth.
    ear = small.vertices[small.regions["ear_l"]]
    assert float(ear[:, 0].max()) - float(small.vertices[small.landmarks["eurion_l"], 0]) > 8.0


def test_cached_copies_are_independent():
    a = head_template(12)
    a.vertices[:] = 0
    b = head_template(12)
    assert float(b.vertices.abs().max()) > 50


@pytest.mark.parametrize("bad", [0, 3.5, "big", 500])
def test_bad_resolution(bad):
    with pytest.raises(ParameterError, match="resolution"):
        head_template(bad)
