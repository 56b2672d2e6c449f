"""Simulated scans: re-meshed, posed, and with ground truth that reproduces the source surface."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from torchcranio import ParameterError, ShapeError
from torchcranio.synthetic import population
from torchcranio.synthetic.scan import scan

RES = 12


@pytest.fixture(scope="module")
def source():
    pop = population(1, seed=11, resolution=RES)
    return pop.vertices[0], pop.triangles


def _from_truth(s, src, tri):
    ok = ~s.is_outlier
    pts = (src[tri[s.source_triangle[ok]]] * s.source_barycentric[ok, :, None]).sum(1)
    return pts @ s.rotation.T + s.translation, ok


def test_clean_scan_reproduces_source_surface(source):
    src, tri = source
    s = scan(src, seed=3)
    assert s.n_vertices != src.shape[0] and s.n_triangles != tri.shape[0]
    rec, ok = _from_truth(s, src, tri)
    torch.testing.assert_close(rec, s.vertices[ok], atol=1e-9, rtol=0)
    # A proper rotation.
    r = s.rotation
    torch.testing.assert_close(r @ r.T, torch.eye(3, dtype=r.dtype), atol=1e-12, rtol=0)
    assert float(torch.det(r)) == pytest.approx(1.0)
    # The scan covers the surface: every source vertex lies near the scan and vice versa, in the
    # source frame (undoing the pose).
    back = (s.vertices - s.translation) @ s.rotation
    d1, _ = cKDTree(back.numpy()).query(src.numpy())
    mesh = trimesh.Trimesh(src.numpy(), tri.numpy(), process=False)
    _, d2, _ = trimesh.proximity.closest_point(mesh, back.numpy()[::7])
    assert np.percentile(d1, 99) < 10.0 and d2.max() < 1e-6
    # Valid triangulation.
    m = trimesh.Trimesh(s.vertices.numpy(), s.triangles.numpy(), process=False)
    assert m.is_winding_consistent and m.area_faces.min() > 0
    # Landmarks are the source landmarks moved by the pose.
    lm = population(1, seed=11, resolution=RES).template.landmarks
    for name, i in lm.items():
        torch.testing.assert_close(s.landmarks[name], src[i] @ s.rotation.T + s.translation)


def test_noise_holes_outliers_partial(source):
    src, tri = source
    clean = scan(src, seed=5)
    s = scan(src, seed=5, noise=0.4, holes=("top", "chin", "ears"), outliers=0.05, partial="left")
    assert s.n_vertices < clean.n_vertices
    n_out = int(s.is_outlier.sum())
    n_surf = s.n_vertices - n_out
    assert n_out == round(0.05 * n_surf)
    assert bool(torch.isnan(s.source_barycentric[s.is_outlier]).all())
    assert bool((s.source_triangle[s.is_outlier] == -1).all())
    assert int(s.triangles.max()) < n_surf  # outliers are isolated points
    noise = (s.vertices - s.true_vertices)[~s.is_outlier]
    assert float(noise.std()) == pytest.approx(0.4, rel=0.1)
    rec, ok = _from_truth(s, src, tri)
    torch.testing.assert_close(rec, s.true_vertices[ok], atol=1e-9, rtol=0)
    head = (s.true_vertices[~s.is_outlier] - s.translation) @ s.rotation
    assert float(head[:, 0].min()) > -40.0  # the left half only (x towards the subject's left)
    assert float(head[:, 1].max()) < float(src[:, 1].max()) - 20.0  # no top of the head


def test_seed_changes_triangulation(source):
    src, _ = source
    a, b = scan(src, seed=1, max_rotation_deg=0.0, max_translation_mm=0.0), scan(src, seed=2)
    assert not torch.equal(a.source_triangle[:100], b.source_triangle[:100])
    torch.testing.assert_close(a.rotation, torch.eye(3, dtype=a.rotation.dtype))


def test_bad_inputs(source):
    src, _ = source
    with pytest.raises(ShapeError):
        scan(src[:-5], resolution=RES)
    with pytest.raises(ParameterError, match="holes"):
        scan(src, holes=("nose",))
    with pytest.raises(ParameterError, match="partial"):
        scan(src, partial="up")
    with pytest.raises(ParameterError, match="noise"):
        scan(src, noise=-1.0)


@pytest.mark.parametrize("hole", ["top", "chin", "ears"])
def test_each_hole_removes_its_region(source, hole):
    src, _ = source
    full = scan(src, seed=8, max_rotation_deg=0.0, max_translation_mm=0.0)
    cut = scan(src, seed=8, max_rotation_deg=0.0, max_translation_mm=0.0, holes=(hole,))
    assert 0 < cut.n_vertices < full.n_vertices
    x, y, z = cut.vertices.T
    if hole == "top":
        assert float(y.max()) < float(src[:, 1].max()) - 25.0
    elif hole == "chin":
        box = (y < -85) & (y > -120) & (z > 0) & (x.abs() < 40)
        under = box & (z < 60)  # under the chin, behind the face
        assert int(under.sum()) == 0
    else:
        behind = (x.abs() > 62) & (z < -20) & (z > -50) & ((y + 2).abs() < 25)
        assert int(behind.sum()) < int(
            ((full.vertices[:, 0].abs() > 62) & (full.vertices[:, 2] < -20)).sum()
        )


def test_partial_face_is_a_frontal_face_mask(source):
    src, tri = source
    t = population(1, seed=11, resolution=RES).template
    s = scan(src, seed=3, partial="face")
    assert s.is_outlier.sum() == 0
    # Template vertices of the triangles the scan samples, by region.
    seen = np.unique(tri.numpy()[s.source_triangle.numpy()].ravel())
    cover = {k: float(np.isin(v.numpy(), seen).mean()) for k, v in t.regions.items()}
    assert min(cover["eyes"], cover["nose"], cover["mouth"]) > 0.95
    assert cover["face"] > 0.75
    assert cover["ear_l"] == 0.0 and cover["ear_r"] == 0.0
    # Coarse (RES 12) triangles at the cut touch a few cranium and neck vertices.
    assert cover["cranium"] < 0.15 and cover["neck"] < 0.25
    head = (s.true_vertices - s.translation) @ s.rotation  # back in the head frame
    lm = {n: src[i] for n, i in t.landmarks.items()}
    assert float(head[:, 2].min()) > float(lm["tragion_l"][2])  # nothing behind the ears
    assert float(head[:, 1].max()) < float(lm["vertex"][1]) - 40.0  # no top of the head
    rec, ok = _from_truth(s, src, tri)
    torch.testing.assert_close(rec, s.true_vertices[ok], atol=1e-9, rtol=0)
