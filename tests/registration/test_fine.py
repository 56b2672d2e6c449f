"""The fine non-rigid ICP stage.

Synthetic ground truth on small spheres, trimesh's nricp_amberg as the peer, and its place in
register().
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.registration.fine import fine_fit, flipped_triangles

trimesh = pytest.importorskip("trimesh")


def _sphere(subdivisions: int = 3, radius: float = 80.0):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torch.tensor(s.vertices, dtype=torch.float64), torch.tensor(s.faces, dtype=torch.int64)


def _smooth_warp(v: torch.Tensor) -> torch.Tensor:
    """A smooth, non-affine deformation: anisotropic scale, a bend and a 12 mm 'nose' bump."""
    u = v / v.norm(dim=1, keepdim=True)
    out = v * torch.tensor([1.05, 0.93, 1.1]) + 6.0 * torch.stack(
        [torch.sin(u[:, 1] * 2.0), torch.zeros_like(u[:, 0]), u[:, 0] ** 2], 1
    )
    bump = 12.0 * torch.exp(-(((u - torch.tensor([0.0, 0.0, 1.0])).norm(dim=1) / 0.3) ** 2))
    return out + bump.unsqueeze(1) * u


def _landmark_ids(v: torch.Tensor) -> torch.Tensor:
    dirs = torch.tensor(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=v.dtype
    )
    return (v / v.norm(dim=1, keepdim=True) @ dirs.T).argmax(0)


def test_a_registered_mesh_is_a_fixed_point():
    # A mesh already on its target (the same surface, the reference itself): every term of the
    # energy is zero there, so nothing moves.
    v, f = _sphere(2)
    out = fine_fit(v, f, v, f, schedule=(10.0, 1.0))
    torch.testing.assert_close(out.vertices, v, atol=1e-6, rtol=0)
    assert int(out.flipped.sum()) == 0


def test_no_supported_vertex_leaves_the_mesh_unchanged():
    # A partial scan whose support came out empty (a failed landmark-free placement) gives no
    # pair and holds nothing: the stage returns its input instead of failing to assemble an
    # empty system; register's QC then rejects the result.
    v, f = _sphere(2)
    none = torch.zeros(v.shape[0], dtype=torch.bool)
    out = fine_fit(v, f, _smooth_warp(v), f, schedule=(10.0, 1.0), observed=none)
    torch.testing.assert_close(out.vertices, v, atol=0, rtol=0)
    assert out.history == []


@pytest.fixture(scope="module")
def warped():
    v, f = _sphere(2)
    truth = _smooth_warp(v)
    ids = _landmark_ids(v)
    # A target triangulation of its own: the warped surface sampled at a finer sphere's points,
    # so the ground truth of each template vertex is its warped position.
    dense = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    rot = trimesh.transformations.rotation_matrix(0.3, [1.0, 2.0, 0.5])[:3, :3]
    tv = _smooth_warp(torch.tensor(dense.vertices @ rot.T, dtype=torch.float64))
    tf = torch.tensor(dense.faces, dtype=torch.int64)
    return v, f, truth, ids, tv, tf


def test_a_known_smooth_deformation_is_recovered(warped):
    from torchcranio.registration.lb_projection import lb_projection

    v, f, truth, ids, tv, tf = warped
    before = (v - truth).norm(dim=1)
    out = fine_fit(v, f, tv, tf, ids, truth[ids], reference=v)
    err = (out.vertices - truth).norm(dim=1)
    # From a start 7 mm (median) off, to under 2 mm on a sphere of 14 mm edges (measured 1.70).
    assert float(before.median()) > 6.0
    assert float(err.median()) < 2.2
    assert float(err.quantile(0.95)) < 4.5
    # The LB projection from the same start stays about as far off as it started (6.3 mm).
    lb = lb_projection(v, f, tv, target_triangles=tf).vertices
    lb_err = (lb - truth).norm(dim=1)
    assert float(err.median()) < 0.4 * float(lb_err.median())
    # The bump's top (the +z landmark is constrained, the vertices around it are not): the LB
    # projection leaves it 7 mm short, here it is reached to within about a third of an edge.
    tip = (v[:, 2] > 0.9 * 80.0) & (v[:, 2] < 80.0 - 1e-6)
    assert tip.any() and float(err[tip].max()) < 0.75 * float(lb_err[tip].max())
    # No fold, and landmarks met.
    assert int(out.flipped.sum()) == 0
    assert float((out.vertices[ids] - truth[ids]).norm(dim=1).max()) < 0.5
    assert out.history[0]["stiffness"] > out.history[-1]["stiffness"]


def test_a_slid_start_is_put_back(warped):
    # A start that lies on the target surface but has slid along it (a rotation about z of the
    # true correspondence, 6° ≈ 8 mm at the equator): nearest-point errors are zero, and only
    # the stiffness term and the landmarks can undo the slide. The point-to-plane step lets it.
    v, f, truth, ids, tv, tf = warped
    c, s = np.cos(0.1), np.sin(0.1)
    rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=v.dtype)
    slid = _smooth_warp(v @ rot.T)
    before = (slid - truth).norm(dim=1)
    plane = fine_fit(slid, f, tv, tf, ids, truth[ids], reference=v)
    normal = fine_fit(slid, f, tv, tf, ids, truth[ids], reference=v, step="normal")
    err_plane = (plane.vertices - truth).norm(dim=1)
    err_normal = (normal.vertices - truth).norm(dim=1)
    assert float(before.median()) > 5.0  # measured 7.1
    assert float(err_plane.median()) < 0.5 * float(before.median())  # measured 2.1
    assert float(err_plane.median()) < 0.85 * float(err_normal.median())  # measured 2.1 / 3.0


def test_no_more_folds_than_the_start(warped):
    # A noisy start with some folded triangles: the fine stage leaves no more folds.
    v, f, truth, ids, tv, tf = warped
    g = torch.Generator().manual_seed(0)
    start = truth + 8.0 * torch.randn(truth.shape, generator=g, dtype=truth.dtype)
    folds = int(flipped_triangles(start, v, f).sum())
    out = fine_fit(start, f, tv, tf, ids, truth[ids], reference=v)
    assert folds > 0
    assert int(out.flipped.sum()) <= folds
    assert int(out.flipped.sum()) == 0


def test_better_than_nricp_amberg_on_a_small_case(warped):
    # trimesh's Amberg NICP (point-to-point, per-vertex affine stiffness) from the same start
    # with the same landmarks: the true correspondence error is lower here.
    from trimesh.registration import nricp_amberg

    v, f, truth, ids, tv, tf = warped
    source = trimesh.Trimesh(v.numpy(), f.numpy(), process=False)
    target = trimesh.Trimesh(tv.numpy(), tf.numpy(), process=False)
    peer = torch.as_tensor(
        nricp_amberg(
            source, target, source_landmarks=ids.numpy(), target_positions=truth[ids].numpy()
        )
    )
    ours = fine_fit(v, f, tv, tf, ids, truth[ids], reference=v).vertices
    e_peer = float((peer - truth).norm(dim=1).median())
    e_ours = float((ours - truth).norm(dim=1).median())
    assert e_peer < 4.0  # the peer works on this case too (measured 2.94)
    assert e_ours < 0.8 * e_peer  # measured 1.70


def test_point_cloud_target_without_triangles(warped):
    v, f, truth, ids, tv, _ = warped
    out = fine_fit(v, f, tv, None, ids, truth[ids], reference=v)
    assert float((out.vertices - truth).norm(dim=1).median()) < 2.6  # measured 2.10


def test_fine_fit_rejects_bad_arguments(warped):
    v, f, truth, ids, tv, tf = warped
    with pytest.raises(ParameterError, match="schedule"):
        fine_fit(v, f, tv, tf, schedule=())
    with pytest.raises(ParameterError, match="schedule"):
        fine_fit(v, f, tv, tf, schedule=(10.0, -1.0))
    with pytest.raises(ParameterError, match="step"):
        fine_fit(v, f, tv, tf, step="affine")
    with pytest.raises(ParameterError, match="give both"):
        fine_fit(v, f, tv, tf, landmark_ids=ids)
    with pytest.raises(ShapeError, match="landmark_targets"):
        fine_fit(v, f, tv, tf, ids, truth[:2])
    with pytest.raises(ShapeError, match="reference"):
        fine_fit(v, f, tv, tf, reference=v[:10])
    with pytest.raises(ParameterError, match="iterations"):
        fine_fit(v, f, tv, tf, iterations=0)


def test_register_runs_the_fine_stage_by_default():
    from torchcranio.metrics.correspondence import true_correspondence_error
    from torchcranio.registration import register
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    pop = population(1, seed=3, resolution=8)
    tpl = pop.template
    sc = scan(pop.vertices[0], seed=2, template=tpl)
    kw = {"method": "cpd_lb", "cpd_nonrigid": False}
    fine = register(tpl, sc, **kw)  # the default
    coarse = register(tpl, sc, fine=False, **kw)
    assert "fine" in fine.timings and "fine" not in coarse.timings
    torch.testing.assert_close(fine.stages["projected"], coarse.vertices)
    assert fine.qc["fine_flipped"] == 0

    def tce(res):
        return float(
            true_correspondence_error(
                res.vertices, tpl.triangles, sc.vertices, sc.source_triangle,
                sc.source_barycentric, reduction="median",
            )
        )  # fmt: skip

    assert tce(fine) < 0.8 * tce(coarse)
    with pytest.raises(ParameterError, match="fine"):
        register(tpl, sc, fine="yes", **kw)
    with pytest.raises(ParameterError, match="unknown options"):
        register(tpl, sc, fine={"stifness": 3.0}, **kw)


def test_fine_registration_meets_held_out_landmarks():
    # A full head with only the five landmarks a face scanner's software marks: registration
    # with the fine stage lands the 21 landmarks that were not given (cranium, ears,
    # chin, mouth) within 2 mm median, meets the given ones within 1 mm, and halves the true
    # correspondence error of the coarse stages.
    from torchcranio.metrics.correspondence import true_correspondence_error
    from torchcranio.registration import register
    from torchcranio.synthetic import LANDMARK_NAMES, population
    from torchcranio.synthetic.scan import scan

    given = ("exocanthion_l", "exocanthion_r", "endocanthion_l", "endocanthion_r", "pronasale")
    held = [n for n in LANDMARK_NAMES if n not in given]
    pop = population(1, seed=23, resolution=8)
    tpl = pop.template
    sc = scan(pop.vertices[0], seed=0, template=tpl, atlas_size=0)
    ids = torch.tensor([tpl.landmarks[n] for n in given])
    pos = torch.stack([sc.landmarks[n] for n in given])
    res = register(tpl, sc, ids, pos, method="cpd_lb", fine=True)

    def tce(v):
        return float(
            true_correspondence_error(
                v, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
            ).median()
        )

    hid = torch.tensor([tpl.landmarks[n] for n in held])
    out = (res.vertices[hid] - torch.stack([sc.landmarks[n] for n in held])).norm(dim=1)
    assert float(out.median()) <= 2.0
    assert float((res.vertices[ids] - pos).norm(dim=1).max()) <= 1.0
    assert tce(res.vertices) <= 1.8
    assert tce(res.vertices) <= 0.5 * tce(res.stages["projected"])


def test_fine_stage_does_not_depend_on_the_thread_count():
    # The coarse result differs by ~1e-11 mm between thread counts; with face normals (which
    # jump across scan edges) the fine stage turned that into ~0.2 mm. Blended vertex normals
    # keep it continuous, which the pipeline's executors and resume checks (1e-8 mm) rely on.
    from torchcranio.registration import register
    from torchcranio.synthetic import head_template, population
    from torchcranio.synthetic.scan import scan

    tpl = head_template(8)
    sc = scan(population(1, seed=3, resolution=8).vertices[0], seed=1, noise=0.1, density=12)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = register(tpl, sc, method="cpd_lb").vertices
        torch.set_num_threads(2)
        two = register(tpl, sc, method="cpd_lb").vertices
    finally:
        torch.set_num_threads(before)
    torch.testing.assert_close(one, two, rtol=0, atol=1e-8)


def test_fine_stage_starts_from_the_gp_plane_fit_on_a_whole_scan():
    # The GP point-to-plane start (gp_prior=True, opt-in) is recorded and already beats the LB
    # projection; the default and a point cloud (no surface to fit) start from the projection.
    from torchcranio.metrics.correspondence import true_correspondence_error
    from torchcranio.registration import register
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    pop = population(1, seed=3, resolution=8)
    tpl = pop.template
    sc = scan(pop.vertices[0], seed=2, template=tpl)

    def tce(v):
        return float(
            true_correspondence_error(
                v, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
            ).median()
        )

    on = register(tpl, sc, method="cpd_lb", fine={"gp_prior": True})
    off = register(tpl, sc, method="cpd_lb")
    assert "gp_plane" in on.stages and "gp_plane" not in off.stages
    assert tce(on.stages["gp_plane"]) < 0.7 * tce(on.stages["projected"])
    assert tce(on.vertices) <= tce(off.vertices) + 0.05
    names = list(sc.landmarks)[:8]
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    pos = torch.stack([sc.landmarks[n] for n in names])
    cloud = register(tpl, sc.vertices, ids, pos, method="cpd_lb", fine={"gp_prior": True})
    assert "gp_plane" not in cloud.stages


def test_gp_start_scales_its_pair_variance_with_the_template_size(monkeypatch):
    # The GP start's pair variance is gp_noise per pair of a GP_NOISE_VERTICES-vertex template,
    # scaled by V / GP_NOISE_VERTICES (the data term per unit of surface); a bad one is refused.
    from torchcranio.registration import gp_plane, register
    from torchcranio.registration.fine import GP_NOISE, GP_NOISE_VERTICES
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    seen = []
    real = gp_plane.gp_plane_fit

    def spy(*args, **kwargs):
        seen.append(kwargs["noise"])
        return real(*args, **kwargs)

    monkeypatch.setattr(gp_plane, "gp_plane_fit", spy)
    pop = population(1, seed=3, resolution=8)
    tpl = pop.template
    sc = scan(pop.vertices[0], seed=2, template=tpl)
    register(tpl, sc, method="cpd_lb", fine={"gp_prior": True})
    register(tpl, sc, method="cpd_lb", fine={"gp_prior": True, "gp_noise": 2.0})
    v = tpl.n_vertices
    assert v != GP_NOISE_VERTICES
    assert seen == pytest.approx([GP_NOISE * v / GP_NOISE_VERTICES, 2.0 * v / GP_NOISE_VERTICES])
    for bad in (0.0, -1.0, True, "4"):
        with pytest.raises(ParameterError, match="gp_noise"):
            register(tpl, sc, method="cpd_lb", fine={"gp_prior": True, "gp_noise": bad})


def test_an_open_template_ends_the_schedule_softer(monkeypatch):
    # A closed head gets DEFAULT_SCHEDULE (its landmark-free check is calibrated on that fit),
    # an open face patch OPEN_SCHEDULE, and a schedule given is kept either way.
    from torchcranio.registration import fine, register
    from torchcranio.structures import Mesh
    from torchcranio.synthetic import head_template
    from torchcranio.synthetic.scan import scan

    seen = []
    real = fine.fine_fit

    def spy(*args, **kwargs):
        seen.append(tuple(kwargs["schedule"]))
        return real(*args, **kwargs)

    monkeypatch.setattr(fine, "fine_fit", spy)
    tpl = head_template(8)
    keep = torch.zeros(tpl.n_vertices, dtype=torch.bool)
    for name in ("face", "eyes", "nose", "mouth"):
        keep[tpl.regions[name]] = True
    sub = torch.cumsum(keep.long(), 0) - 1
    patch = Mesh(tpl.vertices[keep], sub[tpl.triangles[keep[tpl.triangles].all(1)]])
    sc = scan(tpl.vertices, seed=1, template=tpl, atlas_size=0)
    lms = {n: i for n, i in tpl.landmarks.items() if bool(keep[i])}
    ids = torch.tensor([int(sub[i]) for i in lms.values()])
    pos = torch.stack([torch.as_tensor(sc.landmarks[n]) for n in lms])
    register(tpl, sc, method="cpd_lb")
    register(patch, sc, ids, pos, method="cpd_lb")
    register(patch, sc, ids, pos, method="cpd_lb", fine={"schedule": (10.0, 1.0)})
    assert seen == [fine.DEFAULT_SCHEDULE, fine.OPEN_SCHEDULE, (10.0, 1.0)]
    assert fine.OPEN_SCHEDULE[-1] < fine.DEFAULT_SCHEDULE[-1]
