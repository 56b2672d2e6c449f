"""Merging the ear model into the head model (thesis §6.2).

The joint template (watertight where the head was, consistent winding, exactly symmetric), the seam
gap after eq. 6.7, and the merged linear model's native files and ONNX export.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

import torchcranio
from torchcranio import LinearModel
from torchcranio.building import build_model
from torchcranio.building.ear import initial_ear_model
from torchcranio.building.merge import MERGE_METHODS, joint_template
from torchcranio.synthetic import ear_collection, head_template, population


@pytest.fixture(scope="module")
def models():
    h = head_template(12)
    heads = population(12, seed=4, resolution=12)
    base = build_model(heads.vertices, h.triangles, n_components=4)
    head = LinearModel(
        base.mean,
        base.components,
        base.stddev,
        triangles=h.triangles,
        landmarks=h.landmarks,
        sym=h.sym,
        dtype=torch.float64,
    )
    c = ear_collection(5, n_train=2, n_test=2, n_pairs=1, spacing=1.2)
    ear = initial_ear_model(c.meshes, c.triangles, c.landmark_ids).truncate(4)
    return h, head, ear


def test_joint_template_is_watertight_where_the_head_was_and_symmetric(models):
    h, head, ear = models
    j = joint_template(head.mean, h.triangles, h.sym, h.regions["ear_r"], ear.mean, ear.triangles)
    m = trimesh.Trimesh(j.vertices.numpy(), j.triangles.numpy(), process=False)
    plain = trimesh.Trimesh(h.vertices.numpy(), h.triangles.numpy(), process=False)
    assert m.is_winding_consistent
    assert m.euler_number == plain.euler_number  # no new hole, no handle
    # Boundary edges: only the head's own (the neck); the ear holes are closed.
    assert len(trimesh.grouping.group_rows(m.edges_sorted, require_count=1)) == len(
        trimesh.grouping.group_rows(plain.edges_sorted, require_count=1)
    )
    x, s = j.vertices.numpy(), j.sym.numpy()
    sym_template = joint_template(
        h.vertices, h.triangles, h.sym, h.regions["ear_r"], ear.mean, ear.triangles
    )
    xs, ss = sym_template.vertices.numpy(), sym_template.sym.numpy()
    np.testing.assert_allclose(xs[ss] * [-1, 1, 1], xs, atol=1e-9)  # symmetric head: exact
    assert np.array_equal(s[s], np.arange(len(x)))
    # eq. 6.6: the seam ring belongs to both the head part and the ear part.
    seam = set(j.seam_ids["right"].tolist())
    assert seam <= set(range(j.head_ids.numel())) and seam <= set(j.part_ids["right"].tolist())


def test_merged_model_seam_gap_files_and_onnx(models, tmp_path):
    h, head, ear = models
    merged, report = torchcranio.merge_ear_model(
        head, ear, ear_region=h.regions["ear_r"], n_samples=40, return_report=True
    )
    joint = joint_template(
        head.mean, h.triangles, h.sym, h.regions["ear_r"], ear.mean, ear.triangles
    )
    assert isinstance(merged, LinearModel) and torch.equal(merged.triangles, joint.triangles)
    assert report.seam_gap_mm <= 0.05 < report.rigid_gap_mm
    # Smooth across the seam: the band's dihedral angles within the plain head's distribution.
    assert report.seam_dihedral_deg < report.head_dihedral_deg
    # The ear beyond the edited region is held at its rigid position.
    assert report.ear_change_mm <= 0.2
    assert report.generalisation_mm - report.training_mm <= 0.1
    assert len(merged.metadata["ear_landmark_ids"]["left"]) == 55
    path = torchcranio.save(merged, tmp_path / "merged.safetensors")
    back = torchcranio.load(path)
    torch.testing.assert_close(back.mean, merged.mean)
    torch.testing.assert_close(back.components, merged.components)
    assert torch.equal(back.triangles, merged.triangles) and torch.equal(back.sym, merged.sym)
    from torchcranio.export import OnnxModel, to_onnx

    runner = OnnxModel(to_onnx(merged, tmp_path / "merged.onnx"))
    c = torch.randn(3, merged.n_components, dtype=merged.dtype)
    got, ref = np.asarray(runner(c), np.float64), merged(c).numpy()
    assert np.abs(got - ref).max() / np.abs(ref).max() <= 1e-5


def test_point_to_plane_icp_recovers_a_known_rigid_motion():
    from torchcranio.building.ear_alignment import _axis_angle, point_to_plane_icp
    from torchcranio.geometry.normals import vertex_normals
    from torchcranio.synthetic import ear_template

    t = ear_template(2.0)
    v = t.vertices.double()
    n = vertex_normals(v, t.triangles).numpy()
    v = v.numpy()
    R_true = _axis_angle(np.array([[0.06, -0.04, 0.05]]))[0]
    t_true = np.array([1.5, -1.0, 0.8])
    src = (v - t_true) @ R_true  # R_true @ src + t_true = v, vertex for vertex
    rng = np.random.default_rng(0)
    outliers = src[: len(v) // 8] + 15.0 * rng.standard_normal((len(v) // 8, 3))
    R, tr = point_to_plane_icp(np.concatenate([src, outliers])[None], v[None], n[None], trim=0.8)
    np.testing.assert_allclose(R[0], R_true, atol=1e-9)
    np.testing.assert_allclose(tr[0], t_true, atol=1e-8)


def test_merge_methods_and_icp_alignment(models):
    from torchcranio.building.ear_alignment import _axis_angle
    from torchcranio.building.merge import Merger

    h, head, ear = models
    hm, em = head.mean.detach().double().numpy(), ear.mean.detach().double().numpy()
    j = joint_template(hm, h.triangles, h.sym, h.regions["ear_r"], em, ear.triangles)
    hf, hs = h.triangles.numpy(), h.sym.numpy()
    with torch.no_grad():
        heads = head(torch.randn(2, 4, generator=torch.Generator().manual_seed(1)).double())
        ears = ear(torch.randn(2, 4, generator=torch.Generator().manual_seed(2)).double())
    heads, ears = heads.numpy(), ears.numpy()
    out = {m: Merger(j, hm, em, hf, hs, method=m).merge(heads, ears) for m in MERGE_METHODS}
    far = j.ear_ids["right"].numpy()
    far = far[Merger(j, hm, em, hf, hs).ring_distance[far] > 2]

    def change(r):
        return np.linalg.norm(r["edited"][:, far] - r["rigid"][:, far], axis=-1).max()

    # Smoothing only leaves the rigid gap; both edits close it; only the free-form edit
    # reshapes the ear away from the seam.
    np.testing.assert_allclose(out["smoothing"]["gap"], out["smoothing"]["rigid_gap"])
    assert out["smoothing"]["gap"].max() > 1.0
    assert out["seam"]["gap"].max() <= 0.05 and out["free_form"]["gap"].max() <= 0.05
    assert change(out["seam"]) <= 1e-3 and change(out["free_form"]) > 0.2
    # ICP alignment: the template ear on the template head is a fixed point, and a rigidly
    # moved head carries the ear along by the same motion (closed form).
    icp = Merger(j, hm, em, hf, hs, alignment="icp")
    parts, _ = icp.place(em[None], hm[None])
    np.testing.assert_allclose(parts[0, : icp.n_ear], j.vertices[j.ear_ids["right"]], atol=1e-8)
    G = _axis_angle(np.array([[0.05, 0.08, -0.03]]))[0]
    g_t = np.array([2.0, -1.0, 3.0])
    moved, _ = icp.place(em[None], (hm @ G.T + g_t)[None])
    np.testing.assert_allclose(moved[0], parts[0] @ G.T + g_t, atol=1e-6)


def _strip_and_band_angles(x, joint, ring):
    """Dihedral angles (degrees, trimesh) at the strip's edges and on the seam band."""
    f = joint.triangles.numpy()
    m = trimesh.Trimesh(x, f, process=False)
    ang = np.rad2deg(m.face_adjacency_angles)
    nh = joint.head_ids.numel()
    strip = (f < nh).any(1) & (f >= nh).any(1)  # a head vertex and an ear vertex
    at_strip = strip[m.face_adjacency].any(1)
    band = (ring[m.face_adjacency_edges] <= 2).all(1)
    return ang[at_strip], ang[band]


def test_stitching_strip_does_not_fold_between_loops_of_different_density():
    # A 1 531-vertex ear on a 3 950-vertex head: 146 boundary vertices against a 61-vertex
    # ring, where a greedy zipper folded the strip back over the ear (p95 on the band 170°).
    from torchcranio.building.merge import Merger
    from torchcranio.synthetic import ear_template

    h, e = head_template(20), ear_template(1.2)
    j = joint_template(h.vertices, h.triangles, h.sym, h.regions["ear_r"], e.vertices, e.triangles)
    hv, hf = h.vertices.double().numpy(), h.triangles.numpy()
    ring = Merger(j, hv, e.vertices.double().numpy(), hf, h.sym.numpy()).ring_distance
    strip, band = _strip_and_band_angles(j.vertices.numpy(), j, ring)
    head = np.rad2deg(trimesh.Trimesh(hv, hf, process=False).face_adjacency_angles)
    # Per side: the loop's edges, the ring's and one diagonal a strip triangle.
    assert len(strip) == 2 * 2 * (len(j.ear_loop) + j.seam_ids["right"].numel())
    assert strip.max() < 90.0  # no strip triangle folds against its neighbours
    assert np.percentile(band, 95) <= np.percentile(head, 95)
    m = trimesh.Trimesh(j.vertices.numpy(), j.triangles.numpy(), process=False)
    assert m.is_winding_consistent
    assert m.euler_number == trimesh.Trimesh(hv, hf, process=False).euler_number


def test_merge_on_a_finer_head_closes_the_seam_and_smooths_the_band(models):
    from torchcranio.building.merge import Merger

    _, _, ear = models
    h = head_template(20)
    heads = population(8, seed=4, resolution=20)
    base = build_model(heads.vertices, h.triangles, n_components=3)
    head = LinearModel(base.mean, base.components, base.stddev, triangles=h.triangles,
                       sym=h.sym, dtype=torch.float64)  # fmt: skip
    hm, em = head.mean.detach().double().numpy(), ear.mean.detach().double().numpy()
    hf, hs = h.triangles.numpy(), h.sym.numpy()
    j = joint_template(hm, hf, hs, h.regions["ear_r"], em, ear.triangles)
    merger = Merger(j, hm, em, hf, hs)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        hx = head(torch.randn(8, 3, generator=g, dtype=torch.float64)).numpy()
        ex = ear(torch.randn(8, 4, generator=g, dtype=torch.float64)).numpy()
    out = merger.merge(hx, ex)
    ring = merger.ring_distance
    assert out["gap"].max() <= 0.05 < out["rigid_gap"].max()
    far = np.concatenate([j.ear_ids["right"].numpy(), j.ear_ids["left"].numpy()])
    far = far[ring[far] > 2]
    assert np.linalg.norm(out["merged"][:, far] - out["rigid"][:, far], axis=-1).max() <= 0.2
    # Where a sample's ear boundary reaches past the head's ring, the rigid alignment already
    # folds the strip; the edit and the fairing smooth the band and unfold most of it.
    merged = [_strip_and_band_angles(x, j, ring) for x in out["merged"]]
    rigid = [_strip_and_band_angles(x, j, ring) for x in out["rigid"]]
    folds = [sum(int((s > 90).sum()) for s, _ in a) for a in (merged, rigid)]
    p95 = [np.percentile(np.concatenate([b for _, b in a]), 95) for a in (merged, rigid)]
    assert folds[0] <= 0.5 * folds[1] and p95[0] < p95[1]


def test_point_to_point_icp_recovers_a_known_rigid_motion():
    from torchcranio.building.ear_alignment import _axis_angle, point_to_point_icp

    rng = np.random.default_rng(3)
    dst = rng.uniform(-20.0, 20.0, (400, 3))
    R_true = _axis_angle(np.array([[0.03, 0.05, -0.02]]))[0]
    t_true = np.array([0.4, -0.3, 0.2])
    src = (dst - t_true) @ R_true  # R_true @ src + t_true = dst, point for point
    R, t = point_to_point_icp(src, dst, trim=1.0, n_iter=60)
    np.testing.assert_allclose(R, R_true, atol=1e-9)
    np.testing.assert_allclose(t, t_true, atol=1e-9)


def test_stitch_loops_triangulates_a_flat_annulus_without_folding():
    from torchcranio.building.joint_template import stitch_loops

    # A fan inside the inner loop (17 vertices) and a ring of faces outside the outer one (6):
    # the band between them is flat, so every strip triangle faces +z like its neighbours.
    na, nh = 17, 6
    ang_a = 2 * np.pi * np.arange(na) / na
    ang_h = 2 * np.pi * (np.arange(nh) + 0.3) / nh
    pts = np.r_[[[0.0, 0.0, 0.0]], np.c_[10 * np.cos(ang_a), 10 * np.sin(ang_a), 0 * ang_a],
                np.c_[25 * np.cos(ang_h), 25 * np.sin(ang_h), 0 * ang_h],
                np.c_[40 * np.cos(ang_h), 40 * np.sin(ang_h), 0 * ang_h]]  # fmt: skip
    a, h, o = 1 + np.arange(na), 1 + na + np.arange(nh), 1 + na + nh + np.arange(nh)
    fan = np.c_[np.zeros(na, np.int64), a, np.roll(a, -1)]
    ring = np.r_[np.c_[np.roll(h, -1), h, o], np.c_[np.roll(h, -1), o, np.roll(o, -1)]]
    tris = stitch_loops(a, h, pts, np.r_[fan, ring])
    assert tris.shape == (na + nh, 3)
    normals = np.cross(pts[tris[:, 1]] - pts[tris[:, 0]], pts[tris[:, 2]] - pts[tris[:, 0]])
    assert (normals[:, 2] > 0).all()
    whole = trimesh.Trimesh(pts, np.r_[fan, ring, tris], process=False)
    assert whole.is_winding_consistent and whole.euler_number == 1  # a disc, no overlap
    # Flat and without overlaps: the areas add up to the outer hexagon's, exactly.
    np.testing.assert_allclose(whole.area, 1.5 * np.sqrt(3.0) * 40.0**2, rtol=1e-12)
