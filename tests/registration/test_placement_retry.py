"""Landmark-free registration tried again from the turned placements (registration/_retry.py).

A head the placement keeps back to front is registered again from the placement turned half a
turn, and the better two-sided fit is kept; a registration still that loose fails QC
(``landmark_free_p95``); a right registration is neither retried nor flagged. Fixed seeds,
template resolution 12.
"""

from __future__ import annotations

import math

import pytest
import torch

import torchcranio.registration._retry as retry
import torchcranio.registration.placement as placement
from torchcranio.registration import CPDLB, register
from torchcranio.registration.qc import QC_LIMITS, verdict
from torchcranio.structures import Mesh
from torchcranio.synthetic import head_template, population
from torchcranio.synthetic.scan import scan

FACE = ["face", "eyes", "nose", "mouth"]


@pytest.fixture(scope="module")
def tpl():
    return head_template(12)


def _error(res, tpl, sc, names) -> float:
    ids = torch.tensor([tpl.landmarks[k] for k in names])
    want = torch.stack([torch.as_tensor(sc.landmarks[k]).double() for k in names])
    return float((res.vertices.double()[ids] - want).norm(dim=1).mean())


@pytest.fixture(scope="module")
def adult(tpl):
    """An adult (42.6 years), whole head, upright."""
    pop = population(200, seed=92_000, resolution=12)
    sc = scan(pop.vertices[120], seed=92_120, template=tpl, atlas_size=0)
    return sc, Mesh(sc.vertices, sc.triangles)


@pytest.fixture
def back_to_front(tpl, adult, monkeypatch):
    """The adult, with a placement that hands the head on back to front.

    The placement puts this head the right way round; it once kept it back to front (before it
    left out the scan beyond the template's neck rim), which is what the retry is for. Here the
    placement it finds is turned half a turn about the template's vertical axis (y) before the
    registration goes on from it.
    """
    found = placement.place

    def turned(template, scan, **kw):
        p = found(template, scan, **kw)
        c = template.mean(0)
        q = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=p.R.dtype))
        R, s = p.R @ q, float(p.s)
        t = p.t + s * (c - c @ q) @ p.R.T
        return placement.Placement(R, p.s, t, p.score)

    monkeypatch.setattr(placement, "place", turned)
    return adult


def test_a_head_placed_back_to_front_is_registered_again_the_right_way_round(tpl, back_to_front):
    sc, mesh = back_to_front
    res = register(tpl, mesh, method=CPDLB(seed=120))
    assert _error(res, tpl, sc, list(tpl.landmarks)) < 5.0  # back to front: about 167 mm
    assert res.qc["placement_retried"] == 1.0
    assert res.qc["placement_kept"] == 1.0  # the turned placement's registration
    assert res.qc["landmark_free_p95"] < QC_LIMITS["max_landmark_free_p95"]
    assert res.qc["placement_other_p95"] > 1.5  # the first, back-to-front registration
    assert res.qc["placement_margin"] > 3.0
    assert res.qc["passed"], res.qc["failures"]
    assert res.timings["placement_retry"] > 0.0


def test_a_registration_still_back_to_front_fails_qc(tpl, back_to_front, monkeypatch):
    sc, mesh = back_to_front
    monkeypatch.setattr(retry, "RETRY_P95", math.inf)  # no retry: the first placement stays
    res = register(tpl, mesh, method=CPDLB(seed=120))
    assert _error(res, tpl, sc, list(tpl.landmarks)) > 100.0
    assert res.qc["scan_to_surface_p95"] < QC_LIMITS["max_scan_to_surface_p95"]  # not enough
    assert not res.qc["passed"]
    assert any(f.startswith("landmark_free_p95") for f in res.qc["failures"])
    assert res.qc["landmark_free_p95"] > 1.5
    assert res.qc["placement_retried"] == 0.0


def test_the_adult_is_placed_the_right_way_round(tpl, adult):
    sc, mesh = adult
    res = register(tpl, mesh, method=CPDLB(seed=120))
    assert _error(res, tpl, sc, list(tpl.landmarks)) < 2.0
    assert res.qc["placement_retried"] == 0.0
    assert res.qc["passed"], res.qc["failures"]


@pytest.mark.parametrize(
    ("i", "kind"), [(10, "child"), (5, "holes"), (8, "face")], ids=["child", "holes", "face"]
)
def test_a_right_registration_is_not_retried_nor_flagged(tpl, i, kind):
    pop = population(12, seed=97_000, resolution=12)
    extra = {"holes": {"holes": ("top", "chin", "ears")}, "face": {"partial": "face"}}
    sc = scan(pop.vertices[i], seed=97_000 + i, template=tpl, atlas_size=0, **extra.get(kind, {}))
    if kind == "child":
        assert float(pop.age[i]) < 12.0
    res = register(tpl, Mesh(sc.vertices, sc.triangles), method=CPDLB(seed=i),
                   template_region=FACE if kind == "face" else None)  # fmt: skip
    names = list(tpl.landmarks)
    if kind == "face":
        face = set().union(*(set(tpl.regions[r].tolist()) for r in FACE))
        names = [k for k in names if int(tpl.landmarks[k]) in face]
    assert _error(res, tpl, sc, names) < 5.0
    assert res.qc["placement_retried"] == 0.0
    assert "placement_retry" not in res.timings
    if kind == "face":  # a partial scan: placed by its template_region, not checked
        assert "landmark_free_p95" not in res.qc
    else:
        assert res.qc["landmark_free_p95"] < retry.RETRY_P95
    assert res.qc["passed"], res.qc["failures"]


def test_a_noisy_scan_may_be_retried_but_passes_by_its_margin(tpl):
    """0.5 mm noise lifts a right registration's p95 to about 1 mm: retried, kept, passed."""
    pop = population(12, seed=97_000, resolution=12)
    sc = scan(pop.vertices[1], seed=97_001, noise=0.5, template=tpl, atlas_size=0)
    res = register(tpl, Mesh(sc.vertices, sc.triangles), method=CPDLB(seed=1))
    assert _error(res, tpl, sc, list(tpl.landmarks)) < 5.0
    assert res.qc["landmark_free_p95"] > retry.RETRY_P95
    assert res.qc["placement_retried"] == 1.0 and res.qc["placement_kept"] == 0.0
    assert res.qc["placement_margin"] > QC_LIMITS["min_placement_margin"]
    assert res.qc["passed"], res.qc["failures"]


def test_a_pose_neither_way_round_fails_qc_by_its_margin(tpl):
    """A head placed 57° off (no half turn mends it): both registrations fit alike loosely."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    pop = population(100, seed=96_000, resolution=12)
    sc = scan(pop.vertices[54], seed=96_054, template=tpl, atlas_size=0)
    rot = torch.from_numpy(Rotation.random(random_state=96_054).as_matrix())
    rng = np.random.default_rng(96_054)
    d = rng.normal(size=3)
    shift = torch.from_numpy(d / np.linalg.norm(d) * 200.0 * rng.uniform() ** (1 / 3))
    res = register(tpl, Mesh(sc.vertices.double() @ rot.T + shift, sc.triangles),
                   method=CPDLB(seed=54))  # fmt: skip
    true = {k: torch.as_tensor(v).double() @ rot.T + shift for k, v in sc.landmarks.items()}
    ids = torch.tensor([tpl.landmarks[k] for k in true])
    err = float((res.vertices.double()[ids] - torch.stack(list(true.values()))).norm(dim=1).mean())
    assert err > 20.0  # wrong: the retry cannot mend it, QC must say so
    assert res.qc["placement_retried"] == 1.0
    assert res.qc["placement_margin"] < QC_LIMITS["min_placement_margin"]
    assert not res.qc["passed"]
    assert any(f.startswith("placement_margin") for f in res.qc["failures"])


def test_the_landmark_free_limit_in_the_verdict():
    ok, failures = verdict({"landmark_free_p95": 0.9 * QC_LIMITS["max_landmark_free_p95"]}, True)
    assert ok and not failures
    ok, failures = verdict({"landmark_free_p95": 2.0}, True)
    assert not ok and "back to front" in failures[0]
    assert verdict({"landmark_free_p95": 2.0}, True, {"max_landmark_free_p95": 2.5})[0]
    ok, failures = verdict({"landmark_free_p95": 0.5, "placement_margin": 1.05}, True)
    assert not ok and failures[0].startswith("placement_margin")
    assert verdict({"landmark_free_p95": 0.5, "placement_margin": 1.8}, True)[0]


def test_registration_with_landmarks_has_no_landmark_free_fact(tpl):
    sc = scan(tpl.vertices, seed=4, template=tpl, atlas_size=0)
    res = register(tpl, sc, method=CPDLB(seed=4), fine=False)
    assert "landmark_free_p95" not in res.qc
    assert "placement_retried" not in res.qc


def test_without_the_fine_stage_there_is_no_retry_nor_check(tpl, back_to_front):
    """The limits are the fine stage's: without it, right and back-to-front fits overlap."""
    _, mesh = back_to_front
    res = register(tpl, mesh, method=CPDLB(seed=120), fine=False)
    assert "landmark_free_p95" not in res.qc
    assert res.qc["placement_retried"] == 0.0


def test_openness_of_closed_and_open_surfaces(tpl):
    # Closed forms: a closed surface's area vectors cancel (0), a flat patch's add up (1), a
    # half sphere's sum to the disc it stands on over its area, pi r² / 2 pi r² = 0.5.
    import trimesh

    box = trimesh.creation.box()
    assert retry.openness(torch.as_tensor(box.vertices), torch.as_tensor(box.faces)) < 1e-12
    square = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=torch.float64)
    assert retry.openness(square, torch.tensor([[0, 1, 2], [0, 2, 3]])) == pytest.approx(1.0)
    ball = trimesh.creation.icosphere(subdivisions=4)
    upper = ball.vertices[ball.faces].mean(1)[:, 2] > 0
    half = torch.as_tensor(ball.faces[upper])
    assert retry.openness(torch.as_tensor(ball.vertices), half) == pytest.approx(0.5, abs=0.03)
    # The head template is checked and retried (its neck opening: 0.077 measured), its face part
    # is not (0.61 measured).
    assert retry.closed_template(tpl)
    face = torch.zeros(tpl.n_vertices, dtype=torch.bool)
    for name in FACE:
        face[tpl.regions[name]] = True
    new = torch.cumsum(face.long(), 0) - 1
    tri = new[tpl.triangles[face[tpl.triangles].all(1)]]
    assert not retry.closed_template(Mesh(tpl.vertices[face], tri))
