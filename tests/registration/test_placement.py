"""Landmark-free placement in any pose, and the scan's length unit (registration/placement.py).

Each scan here is of the template's own head, so that a perfect placement maps the template's
landmarks exactly onto the scan's true ones: the landmark error measures the pose alone. The
rotations are uniformly random (scipy's ``Rotation.random``), fixed seeds, small sizes.
"""

from __future__ import annotations

import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcranio.errors import ParameterError, UnitsError
from torchcranio.registration import register
from torchcranio.registration._preflight import check_register_options
from torchcranio.registration.placement import place, symmetry_frame, unit_factor


@pytest.fixture(scope="module")
def tpl():
    from torchcranio.synthetic import head_template

    return head_template(12)


def _posed(tpl, seed: int, partial=None):
    """A scan of the template head, turned by a uniformly random rotation and shifted.

    Points, true landmarks, template landmark ids, the rotation from the template's frame.
    """
    from torchcranio.synthetic.scan import scan

    sc = scan(tpl.vertices, seed=seed, partial=partial, template=tpl, atlas_size=0)
    rot = torch.from_numpy(Rotation.random(random_state=seed).as_matrix())
    shift = torch.tensor([120.0, -40.0, 300.0], dtype=torch.float64) * (seed % 3 - 1)
    names = list(tpl.landmarks)
    true = torch.stack([torch.as_tensor(sc.landmarks[n], dtype=torch.float64) for n in names])
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    return sc.vertices.double() @ rot.T + shift, true @ rot.T + shift, ids, rot @ sc.rotation


def _landmark_error(tpl, placement, ids, true) -> float:
    R, s, t, _ = placement
    moved = s * tpl.vertices.double()[ids] @ R.T + t
    return float((moved - true).norm(dim=1).mean())


@pytest.mark.parametrize("seed", [3, 8])
def test_full_head_in_any_pose_is_placed(tpl, seed):
    x, true, ids, _ = _posed(tpl, seed)
    res = place(tpl.vertices, x)
    assert torch.allclose(res.R @ res.R.T, torch.eye(3, dtype=res.R.dtype), atol=1e-8)
    assert float(torch.det(res.R)) == pytest.approx(1.0, abs=1e-8)
    assert float(res.s) == pytest.approx(1.0, abs=0.05)
    assert _landmark_error(tpl, res, ids, true) < 5.0


@pytest.mark.parametrize("seed", [5, 11])
def test_face_only_scan_in_any_pose_is_placed(tpl, seed):
    # The template's cranium has nothing to match on a face-only scan: it must not be pulled in.
    x, true, ids, _ = _posed(tpl, seed, partial="face")
    res = place(tpl.vertices, x)
    assert float(res.s) == pytest.approx(1.0, abs=0.08)
    assert _landmark_error(tpl, res, ids, true) < 5.0


def test_symmetry_frame_finds_the_mirror_plane(tpl):
    # The template is mirror-symmetric about x = 0 in its frame: turned by R, the normal is R x̂.
    x, _, _, rot = _posed(tpl, 4)
    frame, centre, residual = symmetry_frame(x)
    assert abs(float(frame[:, 0] @ rot[:, 0])) > 0.995
    assert torch.allclose(frame.T @ frame, torch.eye(3, dtype=frame.dtype), atol=1e-8)
    assert residual < 3.0  # mm: the scan's own point spacing


@pytest.mark.parametrize(("scale", "factor"), [(1.0, 1.0), (0.1, 10.0), (0.001, 1000.0)])
def test_units_are_read_from_the_size(tpl, scale, factor):
    for partial in (None, "face"):
        x, _, _, _ = _posed(tpl, 2, partial=partial)
        assert unit_factor(tpl.vertices, x * scale) == factor
    assert unit_factor(tpl.vertices, x, units="cm") == 10.0  # given units win


def test_a_size_that_fits_no_unit_is_a_units_error(tpl):
    x, _, _, _ = _posed(tpl, 2)
    for scale in (0.02, 30.0):  # between centimetres and millimetres; far too large
        with pytest.raises(UnitsError, match="units="):
            unit_factor(tpl.vertices, x * scale, name="scan[2]")
    with pytest.raises(ParameterError, match="units"):
        unit_factor(tpl.vertices, x, units="inch")
    with pytest.raises(ParameterError, match="options.units"):
        check_register_options({"units": "feet"})


def test_register_converts_a_scan_in_metres(tpl):
    from torchcranio.synthetic.scan import scan

    sc = scan(tpl.vertices * 1.02, seed=6, template=tpl, atlas_size=0)
    lms = {n: torch.as_tensor(p) / 1000 for n, p in sc.landmarks.items()}
    kw = {"method": "cpd_lb", "cpd_nonrigid": False, "scan_landmarks": lms}
    names = list(lms)
    tpl_lms = {n: tpl.landmarks[n] for n in names}
    res = register(tpl, sc.vertices / 1000, template_landmarks=tpl_lms, **kw)
    assert res.qc["scan_to_mm"] == 1000.0
    # The same scan given in millimetres is the reference: the result is in millimetres.
    kw["scan_landmarks"] = {n: torch.as_tensor(p) for n, p in sc.landmarks.items()}
    ref = register(tpl, sc.vertices, template_landmarks=tpl_lms, **kw)
    assert ref.qc["scan_to_mm"] == 1.0
    assert torch.allclose(res.vertices, ref.vertices, atol=1e-3)
    kw["scan_landmarks"] = {n: torch.as_tensor(p) / 50 for n, p in sc.landmarks.items()}
    with pytest.raises(UnitsError, match="fits no unit"):
        register(tpl, sc.vertices / 50, template_landmarks=tpl_lms, **kw)


@pytest.mark.parametrize("seed", [4, 9])
def test_symmetry_frame_of_a_face_only_scan(tpl, seed):
    # A face-only scan can be as tall as it is wide: its principal axes then mix and the mirror
    # normal lies between two of them. The diagonal candidates still find it.
    x, _, _, rot = _posed(tpl, seed, partial="face")
    frame, _, residual = symmetry_frame(x)
    assert abs(float(frame[:, 0] @ rot[:, 0])) > 0.99
    assert residual < 3.0


def test_a_face_only_scan_is_placed_by_the_template_region_it_covers(tpl):
    # A face scan that the whole template fits back to front (its face matched to the smooth
    # back of the head: found by benchmarks/placement_registration.py, subject 50 of its first
    # cohort, which the README's figures no longer use). Placing only the template_region the
    # scan covers faces it the right way; register then passes QC with the landmarks met.
    import math

    from torchcranio.registration import CPDLB
    from torchcranio.registration.partial import region_mask
    from torchcranio.structures import Mesh
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    face = ["face", "eyes", "nose", "mouth"]
    pop = population(100, seed=91_000, resolution=12)
    sc = scan(pop.vertices[50], seed=91_050, partial="face", template=tpl, atlas_size=0)
    x = sc.vertices.double()

    def angle(R: torch.Tensor) -> float:  # the scan is in the head frame: R should be I
        return math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(R)) - 1) / 2))))

    assert angle(place(tpl.vertices.double(), x, seed=50).R) > 90.0
    # Not flipped (a yaw of about 25° is left, which register's rigid and non-rigid stages undo).
    assert angle(place(tpl.vertices.double()[region_mask(tpl, face)], x, seed=50).R) < 45.0
    res = register(
        tpl, Mesh(sc.vertices, sc.triangles), method=CPDLB(seed=50), template_region=face
    )
    assert res.qc["passed"], res.qc["failures"]
    names = [n for n in sc.landmarks if bool(region_mask(tpl, face)[tpl.landmarks[n]])]
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    true = torch.stack([torch.as_tensor(sc.landmarks[n]).double() for n in names])
    assert float((res.vertices.double()[ids] - true).norm(dim=1).mean()) < 5.0


def test_a_child_head_is_not_placed_back_to_front(tpl):
    # A whole head of a girl of 8.9 years, about 0.91 of the template's size, in its own pose
    # (found by benchmarks/placement_registration.py, subject 14 of its first cohort). Searched
    # at the template's size alone, the right rotations scored below flipped ones after the
    # short ICP and were dropped: the placement came out turned by 180°, and register met the
    # landmarks 150 mm off with QC passed. The search at the scan's size ratio keeps them.
    from torchcranio.geometry.procrustes import procrustes
    from torchcranio.registration import CPDLB
    from torchcranio.registration._placement_search import _angle
    from torchcranio.structures import Mesh
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    pop = population(100, seed=91_000, resolution=12)
    sc = scan(pop.vertices[14], seed=91_014, template=tpl, atlas_size=0)
    names = list(tpl.landmarks)
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    true = torch.stack([torch.as_tensor(sc.landmarks[n]).double() for n in names])
    # The similarity that fits the landmarks best turns the template by about 24° (a child's
    # proportions differ from the adult template's): the placement is judged against it.
    oracle = procrustes(tpl.vertices.double()[ids], true, scale=True)[0].double()
    placed = place(tpl.vertices.double(), sc.vertices.double(), final_points=1000, seed=14)
    assert _angle(placed.R, oracle) < 15.0
    res = register(tpl, Mesh(sc.vertices, sc.triangles), method=CPDLB(seed=14))
    assert float((res.vertices.double()[ids] - true).norm(dim=1).mean()) < 5.0


def test_the_rim_keeps_a_face_patch_its_size_on_a_scan_that_reaches_further(tpl):
    # The face part of the template placed on a scan of its own head cut 25 mm beyond the face
    # (as a face scan reaches round to the ears and under the chin): the true scale is 1. Paired
    # with the patch's rim, the scan beyond it pulls the patch larger; left out, it does not.
    from torchcranio.geometry import nearest_neighbours
    from torchcranio.geometry.procrustes import procrustes
    from torchcranio.registration._coarse import _placed_part, _placed_rim
    from torchcranio.registration.partial import region_mask
    from torchcranio.synthetic.scan import scan

    opts = {"template_region": ["face", "eyes", "nose", "mouth"]}
    part, rim = _placed_part(tpl, opts).double(), _placed_rim(tpl, opts)
    inside = region_mask(tpl, opts["template_region"])
    assert rim.shape == (part.shape[0],) and 0 < int(rim.sum()) < part.shape[0] // 4
    sub = torch.cumsum(inside.long(), 0) - 1  # head vertex id → part vertex id
    names = [n for n in tpl.landmarks if bool(inside[tpl.landmarks[n]])]
    ids = torch.tensor([int(sub[tpl.landmarks[n]]) for n in names])
    sc = scan(tpl.vertices, seed=3, template=tpl, atlas_size=0)
    true = torch.stack([torch.as_tensor(sc.landmarks[n]).double() for n in names])
    R, s, t = procrustes(part[ids], true, scale=True)
    x = sc.vertices.double()
    x = x[nearest_neighbours(x, s * part @ R.T + t).distance <= 25.0]

    def landmark_error(p) -> float:
        return float((float(p.s) * part[ids] @ p.R.T + p.t - true).norm(dim=1).mean())

    plain, held = place(part, x, seed=3), place(part, x, seed=3, rim=rim)
    assert float(plain.s) > 1.05 and landmark_error(plain) > 5.0  # measured 1.081, 7.1 mm
    assert float(held.s) == pytest.approx(1.0, abs=0.02)  # measured 1.004
    assert landmark_error(held) < 2.0  # measured 0.96 mm


def test_a_rim_of_the_wrong_length_is_refused(tpl):
    from torchcranio.errors import ShapeError

    with pytest.raises(ShapeError, match="rim"):
        place(tpl.vertices, tpl.vertices, rim=torch.zeros(5, dtype=torch.bool))
