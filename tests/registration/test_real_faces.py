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


@pytest.mark.parametrize("name", ["f18", "f26", "f36"])
def test_a_whole_face_mask_is_placed_where_its_cropped_face_is(bench, name):
    # The uncropped masks run on over the forehead and under the chin. The face patch once won
    # slid 17-24 mm up the forehead and grown 11-18 % on these three, and register() put it
    # there (QC passed): the search kept one translation per rotation, and the scan side's
    # score favoured the slid one. Each rotation's next valley of translation is refined too
    # now, and an open template is scored from both sides (cover=True, as register() sets it).
    from torchcranio.metrics.two_sided import boundary_vertices
    from torchcranio.registration.placement import place

    mod, faces = bench
    v, t, lms = mod.face_template(24)
    tip = lms["pronasale"]
    rim = boundary_vertices(t, v.shape[0])
    _, cropped, _ = mod.crop_scan(v, tip, faces[name], faces["triangles"], 15.0)
    right = place(v, cropped, rim=rim, cover=True)
    whole = place(v, faces[name], rim=rim, cover=True)

    def tip_apart(p) -> float:
        return float((float(p.s) * v[tip] @ p.R.T + p.t - (float(right.s) * v[tip] @ right.R.T
                                                             + right.t)).norm())  # fmt: skip

    assert tip_apart(whole) < 2.0  # measured 0.9-1.1 mm
    assert float(whole.s) == pytest.approx(float(right.s), abs=0.02)  # measured within 0.013


@pytest.mark.slow
def test_real_face_true_correspondence_error(bench):
    # Every face registered once, landmark-free; every ordered pair A -> B compared (132).
    import statistics

    mod, faces = bench
    f = faces["triangles"]
    names = [n for n in faces if n != "triangles"]
    v, t, lms = mod.face_template(24)
    reg = {n: mod.register_face(v, t, lms["pronasale"], faces[n], f, "cpd_lb", 15.0)[0]
           for n in names}  # fmt: skip
    # An open face template is not retried from a turned placement, nor failed by its margin: a
    # face fits the wrong way up about as well (f18: within 6 %), so that margin failed right ones.
    for res in reg.values():
        assert res.qc["passed"], res.qc["failures"]
        assert res.qc["placement_retried"] == 0.0 and "landmark_free_p95" not in res.qc
        assert res.qc["scan_to_surface_p95"] < 0.75  # measured 0.46-0.61 mm
    fine = mod.pair_rows(faces, reg, names, "fine")
    coarse = mod.pair_rows(faces, reg, names, "coarse")
    assert min(r[2] for r in fine.values()) > 0.85  # vertices that land on A; measured 1.00
    med = statistics.median(r[0] for r in fine.values())
    # The target, median of the pair medians <= 1.5 mm: measured 1.39 (cpd_lb alone 2.17).
    assert med <= 1.5
    assert med < 0.7 * statistics.median(r[0] for r in coarse.values())
    assert statistics.median(r[1] for r in fine.values()) <= 3.7  # p90: measured 3.53
