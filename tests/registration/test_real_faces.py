"""Real faces (the facefuns composites in ../shared, one vertex layout; skipped without them).

The composites share a vertex layout, so the true correspondence between two of them is known:
the registration of the template to face A, carried to face B through A's barycentric
coordinates, must land where the registration to B put the same vertices. The faces are in the
head frame; they carry no landmarks, so both tests also exercise the landmark-free placement.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "benchmarks" / "real_faces.py"
FACES = ROOT / ".." / "shared" / "data" / "real" / "facefuns_composites.npz"


@pytest.fixture(scope="module")
def bench():
    path = FACES
    if not path.exists():
        pytest.skip("no real faces in ../shared")
    spec = importlib.util.spec_from_file_location("real_faces", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod, mod.load_faces(path)


def test_a_real_face_turned_upside_down_is_placed(bench):
    # m36 was once placed upside down (178 deg): the right pose ranked below flipped ones in the
    # coarse search and was dropped before the refinement. Turned by a random rotation here.
    from scipy.spatial.transform import Rotation

    from torchcranio.registration.placement import place

    mod, faces = bench
    v, _, lms = mod.face_template(16)
    moved, keep = mod.place(v, lms["pronasale"], faces["m36"], 15.0)
    rot = torch.from_numpy(Rotation.random(random_state=36).as_matrix())
    x = faces["m36"][keep][::4] @ rot.T
    res = place(moved, x, final_points=1000)
    cos = (float(torch.trace(res.R @ rot.T)) - 1) / 2
    # measured 5.3 deg: the composites' head frame is pitched against the template's
    assert math.degrees(math.acos(max(-1.0, min(1.0, cos)))) < 10.0
    assert float(res.s) == pytest.approx(1.0, abs=0.1)  # measured 1.02


@pytest.mark.slow
def test_real_face_true_correspondence_error(bench):
    mod, faces = bench
    f = faces["triangles"]
    v, t, lms = mod.face_template(24)
    tip = lms["pronasale"]
    ra, _ = mod.register_face(v, t, tip, faces["f66"], f, "cpd_lb", 15.0)
    rb, _ = mod.register_face(v, t, tip, faces["m18"], f, "cpd_lb", 15.0)
    coarse, ok_c = mod.carried_error(
        ra.stages["projected"], rb.stages["projected"], faces["f66"], faces["m18"], f
    )
    fine, ok = mod.carried_error(ra.vertices, rb.vertices, faces["f66"], faces["m18"], f)
    assert float(ok.double().mean()) > 0.85  # measured 0.94
    # An open face template is not retried from a turned placement, nor failed by its margin: a
    # face fits the wrong way up about as well (f18: within 6 %), so that margin failed right ones.
    for res in (ra, rb):
        assert res.qc["passed"], res.qc["failures"]
        assert res.qc["placement_retried"] == 0.0 and "landmark_free_p95" not in res.qc
    # Measured (f66 -> m18, resolution 24, landmark-free): median 1.93 -> 1.53 mm with the fine
    # stage, p90 4.57 -> 2.74 mm: on the line of the 1.5 / 3 mm targets (met on 35 of the 132
    # ordered pairs; benchmarks/real_faces.py and the README).
    assert float(fine[ok].median()) <= 1.6
    assert float(fine[ok].quantile(0.9)) <= 3.0
    assert float(fine[ok].median()) < 0.8 * float(coarse[ok_c].median())
