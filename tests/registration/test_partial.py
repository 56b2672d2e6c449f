"""Partial scans: support detection, fills, hard landmarks and the QC verdict (thesis §4.4.2).

Face-only scans come from ``synthetic.scan(..., partial="face")`` with the five landmarks a face
scanner's software gives (the eye corners and the nose tip); head sizes are compared with the
subject's own in the head frame.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.registration import register
from torchcranio.registration.partial import (
    continue_deformation,
    region_mask,
    support_mask,
    unsupported_area,
)
from torchcranio.registration.qc import head_sizes

FACE_LANDMARKS = ("exocanthion_l", "exocanthion_r", "endocanthion_l", "endocanthion_r", "pronasale")
FACE_REGIONS = ["face", "eyes", "nose", "mouth"]


@pytest.fixture(scope="module")
def face_subject():
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    pop = population(1, seed=1, resolution=8)
    tpl = pop.template
    sc = scan(pop.vertices[0], seed=0, template=tpl, partial="face", atlas_size=0)
    kept = {n: sc.landmarks[n] for n in FACE_LANDMARKS}
    sc.landmarks.clear()
    sc.landmarks.update(kept)
    return pop, tpl, sc


@pytest.fixture(scope="module")
def face_model(face_subject):
    from torchcranio.building.build import build_model
    from torchcranio.synthetic import population

    train = population(40, seed=100, resolution=8)  # other subjects than the scanned one
    return build_model(train.vertices, triangles=face_subject[1].triangles, dtype=torch.float64)


def _size_errors(pop, tpl, sc, res) -> dict[str, float]:
    v = (res.vertices - sc.translation) @ sc.rotation  # back to the head frame
    got, truth = head_sizes(v, tpl.landmarks), head_sizes(pop.vertices[0], tpl.landmarks)
    return {k: abs(got[k] / truth[k] - 1) for k in truth}


def test_support_of_a_face_scan_is_the_face(face_subject):
    pop, tpl, sc = face_subject
    posed = pop.vertices[0] @ sc.rotation.T + sc.translation  # the truth, in the scan's frame
    mask = support_mask(posed, tpl.triangles, sc.vertices, sc.triangles)
    face = region_mask(tpl, FACE_REGIONS)
    assert float(mask[tpl.regions["nose"]].double().mean()) > 0.9
    assert float(mask[tpl.regions["cranium"]].double().mean()) < 0.1
    assert not bool(mask[tpl.regions["ear_l"]].any() or mask[tpl.regions["neck"]].any())
    assert float(mask[face].double().mean()) > 0.6


@pytest.mark.slow
def test_face_only_scan_keeps_the_head_size(face_subject, face_model):
    pop, tpl, sc = face_subject
    res = {}
    for fill in ("template", "model", None):
        res[fill] = register(tpl, sc, method="cpd_lb", fill=fill, model=face_model)
    tmpl, model = (
        _size_errors(pop, tpl, sc, res["template"]),
        _size_errors(pop, tpl, sc, res["model"]),
    )
    # The bounds: 10 % with the template's continuation, 5 % with the model's
    # conditional mean (this subject: 5.0 % and 2.2 %; with pose and shape alternated instead of
    # fitted jointly the model missed the height by ~8 %).
    assert max(tmpl.values()) <= 0.10, tmpl
    assert max(model.values()) <= 0.05, model
    # Without a fill the head folds onto the face, and QC says so.
    assert _size_errors(pop, tpl, sc, res[None])["head_length"] > 0.3
    bad = res[None].qc
    assert bad["passed"] is False
    assert any("supported_fraction" in r for r in bad["failures"])
    assert any("head_length" in r for r in bad["failures"])
    for fill in ("template", "model"):
        good = res[fill]
        assert good.qc["passed"], good.qc["failures"]
        assert good.observed.shape == (tpl.n_vertices,) and good.observed.dtype == torch.bool
        assert not bool(good.observed[tpl.regions["cranium"]].double().mean() > 0.1)
        # Two-sided: the face is reached, not just lain on.
        assert good.qc["scan_to_surface_p95"] <= 1.5
        assert good.qc["landmark_residual_max"] <= 1.0


@pytest.mark.slow
def test_face_only_head_size_bounds_on_a_second_subject(face_subject, face_model):
    # A second fixed subject for the same bounds. Not every subject meets them (the rates over
    # fresh subjects are in benchmarks/partial_scans.py and the README): the registration's
    # error on the face carries into the cranium. This guards the fills against regressions.
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    tpl = face_subject[1]
    pop = population(1, seed=4, resolution=8)
    sc = scan(pop.vertices[0], seed=0, template=tpl, partial="face", atlas_size=0)
    kept = {n: sc.landmarks[n] for n in FACE_LANDMARKS}
    sc.landmarks.clear()
    sc.landmarks.update(kept)
    tmpl = _size_errors(pop, tpl, sc, register(tpl, sc, method="cpd_lb", fill="template"))
    model = _size_errors(
        pop, tpl, sc, register(tpl, sc, method="cpd_lb", fill="model", model=face_model)
    )
    assert max(tmpl.values()) <= 0.10, tmpl  # measured 9.2 %
    assert max(model.values()) <= 0.05, model  # measured 0.9 %


@pytest.mark.slow
def test_template_region_restricts_the_fit(face_subject):
    pop, tpl, sc = face_subject
    res = register(tpl, sc, method="cpd_lb", template_region=FACE_REGIONS)
    region = region_mask(tpl, FACE_REGIONS)
    assert not bool((res.observed & ~region).any())
    assert max(_size_errors(pop, tpl, sc, res).values()) <= 0.10


@pytest.fixture(scope="module")
def full_scan():
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    pop = population(1, seed=1, resolution=8)
    return pop, pop.template, scan(pop.vertices[0], seed=0, template=pop.template, atlas_size=0)


@pytest.mark.slow
def test_given_landmarks_are_met_unless_soft(full_scan):
    pop, tpl, sc = full_scan
    names = list(tpl.landmarks)
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    pos = torch.stack([sc.landmarks[n] for n in names])
    kw = {"method": "cpd_lb", "cpd_nonrigid": False}
    hard = register(tpl, sc, **kw)
    free = register(tpl, sc, landmark_weight=0.0, **kw)
    soft = register(tpl, sc, landmark_weight=1.0, **kw)
    err = {k: (r.vertices[ids] - pos).norm(dim=1) for k, r in
           (("hard", hard), ("free", free), ("soft", soft))}  # fmt: skip
    assert float(err["hard"].max()) <= 1.0
    assert float(err["free"].max()) > 1.0  # the constraint is what meets them
    assert float(err["hard"].mean()) < float(err["soft"].mean()) < float(err["free"].mean())
    assert hard.qc["landmark_residual_max"] == pytest.approx(float(err["hard"].max()))
    # A clean full scan is supported nearly everywhere and passes QC.
    assert hard.qc["supported_fraction"] > 0.9
    assert hard.qc["passed"], hard.qc["failures"]


def test_continuation_is_the_constrained_least_squares_solution():
    igl = pytest.importorskip("igl")
    from torchcranio.synthetic import head_template

    tpl = head_template(6)
    v, f = tpl.vertices.double(), tpl.triangles
    fixed = v[:, 2] > 0  # the front half
    rng = np.random.default_rng(0)
    moved = v + torch.from_numpy(rng.normal(0, 2.0, v.shape)) * fixed[:, None]
    out = continue_deformation(v, moved, f, fixed)
    torch.testing.assert_close(out[fixed], moved[fixed])
    # Reference: min ‖L d‖² over the free rows, by dense least squares with libigl's Laplacian.
    lap = igl.cotmatrix(v.numpy(), f.numpy()).toarray()
    fx, fr = fixed.numpy(), ~fixed.numpy()
    d_fixed = (moved - v).numpy()[fx]
    d_free = np.linalg.lstsq(lap[:, fr], -lap[:, fx] @ d_fixed, rcond=None)[0]
    np.testing.assert_allclose(out.numpy()[fr] - v.numpy()[fr], d_free, atol=1e-6)


def test_partial_options_are_checked(face_subject):
    _, tpl, sc = face_subject
    with pytest.raises(ParameterError, match="fill"):
        register(tpl, sc, fill="mean")
    with pytest.raises(ParameterError, match="model"):
        register(tpl, sc, fill="model")
    with pytest.raises(ParameterError, match="template_region"):
        register(tpl, sc, template_region=["forehead"])
    with pytest.raises(ParameterError, match="landmark_weight"):
        register(tpl, sc, landmark_weight=-1.0)
    with pytest.raises(ParameterError, match="qc_limits"):
        register(tpl, sc, qc_limits={"max_npe": 1.0})


@pytest.mark.parametrize("seed", [23, 27])
def test_a_full_head_is_supported_over_its_cranium(seed):
    # Heads whose cranium lies 10-20 mm from where the face landmarks' similarity puts the
    # template's: a 10 mm support bound left up to a third of the cranium to the fill, which
    # slides there. The scan's rim, not the distance, says what a scan lacks.
    from torchcranio.registration.register import _similarity
    from torchcranio.synthetic import LANDMARK_NAMES, population
    from torchcranio.synthetic.scan import scan

    pop = population(1, seed=seed, resolution=8)
    tpl = pop.template
    sc = scan(pop.vertices[0], seed=0, template=tpl, atlas_size=0)
    names = LANDMARK_NAMES[:12]
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    R, s, t = _similarity(tpl.vertices, ids, torch.stack([sc.landmarks[n] for n in names]))
    mask = support_mask(s * tpl.vertices @ R.T + t, tpl.triangles, sc.vertices, sc.triangles)
    assert float(mask[tpl.regions["cranium"]].double().mean()) >= 0.98
    assert float(mask.double().mean()) >= 0.95
    # What is left is the neck's cut rim.
    assert float(mask[tpl.regions["neck"]].double().mean()) < 1.0


def test_model_fill_recovers_a_shape_in_the_model_span():
    # Ground truth by construction: a shape the model spans exactly, turned and shifted; given its
    # face (noise-free conditioning), the fill returns the whole head in the scan's pose.
    from scipy.spatial.transform import Rotation

    from torchcranio.building.build import build_model
    from torchcranio.registration.partial import model_fill
    from torchcranio.synthetic import population

    train = population(12, seed=300, resolution=8)
    tpl = train.template
    model = build_model(train.vertices, triangles=tpl.triangles, dtype=torch.float64)
    shape = model(torch.linspace(-1.5, 1.5, model.n_components, dtype=torch.float64))
    rot = torch.from_numpy(Rotation.from_rotvec([0.2, -0.4, 0.1]).as_matrix())
    posed = shape @ rot.T + torch.tensor([5.0, -3.0, 12.0], dtype=torch.float64)
    face = region_mask(tpl, FACE_REGIONS)
    out = model_fill(posed, tpl.triangles, face, model, noise=1e-9)
    assert float((out - posed).norm(dim=1).max()) < 1e-6
    # The default noise shrinks towards the mean but keeps the given part where it is.
    out = model_fill(posed, tpl.triangles, face, model)
    inner = face.clone()
    from torchcranio.geometry import edges

    e = edges(tpl.triangles)
    inner[e[face[e[:, 0]] != face[e[:, 1]]].reshape(-1)] = False
    assert torch.allclose(out[inner], posed[inner], atol=1e-9)


def _aligned_support(tpl, sc, names):
    """The template after the landmark similarity, and the scan's coarse support there."""
    from torchcranio.registration.register import _similarity

    ids = torch.tensor([tpl.landmarks[n] for n in names])
    R, s, t = _similarity(tpl.vertices, ids, torch.stack([sc.landmarks[n] for n in names]))
    aligned = s * tpl.vertices @ R.T + t
    return aligned, support_mask(aligned, tpl.triangles, sc.vertices, sc.triangles)


@pytest.fixture(scope="module")
def head_1423():
    from torchcranio.synthetic import population

    pop = population(1, seed=61, resolution=12)
    assert pop.template.n_vertices == 1423
    return pop


@pytest.mark.parametrize(
    "kind, whole",
    [("whole", True), ("ears", True), ("face", False), ("left", False), ("front", False)],
)
def test_whole_scans_are_told_from_partial_ones(head_1423, kind, whole):
    # Gaps near supported vertices (the neck's cut rim, holes behind the ears) leave a whole head;
    # a face or a half-head leaves a large region far from any supported vertex.
    from torchcranio.registration.register import _WHOLE_SCAN_FAR_AREA, _is_whole_scan
    from torchcranio.synthetic import LANDMARK_NAMES
    from torchcranio.synthetic.scan import scan

    tpl = head_1423.template
    kw = {"holes": ("ears",)} if kind == "ears" else {} if kind == "whole" else {"partial": kind}
    sc = scan(head_1423.vertices[0], seed=0, template=tpl, atlas_size=0, **kw)
    names = FACE_LANDMARKS if kind == "face" else LANDMARK_NAMES[:12]
    aligned, mask = _aligned_support(tpl, sc, names)
    far = unsupported_area(aligned, tpl.triangles, mask)
    assert _is_whole_scan(aligned, tpl.triangles, mask) is whole
    if whole:  # well inside the limit
        assert far < 0.25 * _WHOLE_SCAN_FAR_AREA
    else:  # a half-head lacks about 0.3-0.45 of the surface so, a face scan 0.6-0.75
        assert far > (0.55 if kind == "face" else 0.28)
    if kind == "ears":  # the former rule (a supported-vertex fraction of 0.95) said partial
        assert float(mask.double().mean()) < 0.95


def test_unsupported_area_edge_cases(head_1423):
    tpl = head_1423.template
    v = tpl.vertices.double()
    everything = torch.ones(tpl.n_vertices, dtype=torch.bool)
    assert unsupported_area(v, tpl.triangles, everything) == 0.0
    assert unsupported_area(v, tpl.triangles, ~everything) == 1.0
    # Scale-free: the default distance follows the head's size.
    half = v[:, 0] > 0
    got = unsupported_area(v, tpl.triangles, half)
    assert abs(unsupported_area(2.5 * v, tpl.triangles, half) - got) < 1e-9
    assert 0.3 < got < 0.5
    with pytest.raises(ShapeError):
        unsupported_area(v, tpl.triangles, half[:-1])


@pytest.mark.slow
def test_a_whole_head_on_a_dense_template_is_whole():
    # 10 101 vertices: the ear folds' many small vertices left this whole head 0.944 of the
    # vertices supported, and the former 0.95 fraction rule sent it down the partial path. The
    # same half-head mask is as far unsupported as on the 1 423-vertex template.
    from torchcranio.registration.register import _is_whole_scan
    from torchcranio.synthetic import LANDMARK_NAMES, head_template, population
    from torchcranio.synthetic.scan import scan

    pop = population(1, seed=5003, resolution=32)
    tpl = pop.template
    assert tpl.n_vertices == 10101
    sc = scan(pop.vertices[0], seed=0, template=tpl, atlas_size=0)
    aligned, mask = _aligned_support(tpl, sc, LANDMARK_NAMES[:12])
    assert float(mask.double().mean()) < 0.95
    assert unsupported_area(aligned, tpl.triangles, mask) < 0.01
    assert _is_whole_scan(aligned, tpl.triangles, mask)
    coarse = head_template(12)
    dense, sparse = tpl.vertices.double(), coarse.vertices.double()
    a = unsupported_area(dense, tpl.triangles, dense[:, 0] > 0)
    b = unsupported_area(sparse, coarse.triangles, sparse[:, 0] > 0)
    assert abs(a - b) < 0.05
