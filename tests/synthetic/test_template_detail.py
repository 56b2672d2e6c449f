"""The detailed template head: planar neck, proportions, lips, nose, eyelids and ears."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from torchcranio import ParameterError
from torchcranio.synthetic import head_template
from torchcranio.synthetic._field import EYE, MOUTH, NOSE, ear_coordinates, ear_lift, head_field
from torchcranio.synthetic.template import _NECK_CUT


@pytest.fixture(scope="module")
def default():
    return head_template(style="detailed")


def _boundary_vertices(f: np.ndarray) -> np.ndarray:
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    return np.unique(edges[count == 1])


def _dist(t, a: str, b: str) -> float:
    return float(np.linalg.norm(t.vertices[t.landmarks[a]] - t.vertices[t.landmarks[b]]))


@pytest.mark.parametrize("res", [12, 30])
def test_mirror_symmetry_to_1e9(res, default):
    t = default if res == 30 else head_template(res, style="detailed")
    v = t.vertices.numpy()
    err = np.abs(v[t.sym.numpy()] * np.array([-1.0, 1.0, 1.0]) - v).max()
    assert err <= 1e-9


@pytest.mark.parametrize("res", [12, 30])
def test_neck_boundary_is_planar(res, default):
    t = default if res == 30 else head_template(res, style="detailed")
    v, f = t.vertices.numpy(), t.triangles.numpy()
    bv = _boundary_vertices(f)
    # Every boundary vertex lies on the cut plane, every other vertex above it.
    assert np.abs(v[bv, 1] - _NECK_CUT).max() <= 1e-9
    assert v[:, 1].min() >= _NECK_CUT - 1e-9
    rest = np.setdiff1d(np.arange(len(v)), bv)
    assert v[rest, 1].min() > _NECK_CUT + 0.1
    # The boundary vertices lie on the head surface (the field vanishes there).
    assert np.abs(head_field(v[bv])).max() < 1e-6
    # Boundary triangles are not slivers (the clip snaps vertices close to the plane).
    mesh = trimesh.Trimesh(v, f, process=False)
    assert np.rad2deg(mesh.face_angles.min()) > 3.0


@pytest.mark.parametrize("res", [12, 30])
def test_mesh_validity(res, default):
    # The classic template's guarantees: consistent outward winding, no flipped, degenerate or
    # needle triangles, two faces per edge except one vertex-simple loop, a disc (Euler 1).
    t = default if res == 30 else head_template(res, style="detailed")
    v, f = t.vertices.numpy(), t.triangles.numpy()
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_winding_consistent and mesh.euler_number == 1
    assert np.rad2deg(mesh.face_angles.min()) > 3.0 and mesh.area_faces.min() > 1e-2
    c = t.centre.numpy()
    assert bool(((mesh.face_normals * (mesh.triangles_center - c)).sum(1) > 0).all())
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, count = np.unique(e, axis=0, return_counts=True)
    assert count.max() == 2 and len(_boundary_vertices(f)) == int((count == 1).sum())
    assert sum(r.numel() for r in t.regions.values()) == t.n_vertices
    ear_l, ear_r = t.regions["ear_l"].numpy(), t.regions["ear_r"].numpy()
    assert np.array_equal(np.sort(t.sym.numpy()[ear_l]), ear_r)
    for name, i in t.landmarks.items():
        if name.endswith("_l"):
            assert t.landmarks[name[:-2] + "_r"] == int(t.sym[i]) and v[i, 0] > 0
        elif not name.endswith("_r"):
            assert int(t.sym[i]) == i


def test_directions_are_the_vertex_rays(default):
    v, d, c = default.vertices.numpy(), default.directions.numpy(), default.centre.numpy()
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    r = np.linalg.norm(v - c, axis=1)
    assert np.abs(c + r[:, None] * d - v).max() < 1e-9


# (measure, landmarks, women's mean, men's mean, slack): ../shared/data/anthropometry.md
# (Farkas 1994); the slack is about one standard deviation.
_FARKAS = [
    ("head length", "glabella", "opisthocranion", 188, 197, 6),
    ("head breadth", "eurion_l", "eurion_r", 145, 152, 5),
    ("face height", "nasion", "gnathion", 111, 121, 6),
    ("nose height", "nasion", "subnasale", 51, 55, 4),
    ("nose breadth", "alare_l", "alare_r", 31, 35, 3),
    ("nasal tip protrusion", "subnasale", "pronasale", 19, 20, 3),
    ("intercanthal width", "endocanthion_l", "endocanthion_r", 32, 33, 3),
    ("biocular width", "exocanthion_l", "exocanthion_r", 88, 91, 4),
    ("mouth width", "cheilion_l", "cheilion_r", 50, 54, 4),
    ("ear length", "superaurale_l", "subaurale_l", 59, 63, 4),
]


@pytest.mark.parametrize("row", _FARKAS, ids=[r[0] for r in _FARKAS])
def test_anthropometric_proportions(row, default):
    _, a, b, women, men, slack = row
    assert women - slack <= _dist(default, a, b) <= men + slack


def test_head_circumference_and_ear_breadth(default):
    v, f, lm = default.vertices.numpy(), default.triangles.numpy(), default.landmarks
    g, o = v[lm["glabella"]], v[lm["opisthocranion"]]
    normal = np.cross(o - g, [1.0, 0.0, 0.0])
    seg = trimesh.intersections.mesh_plane(trimesh.Trimesh(v, f, process=False), normal, g)
    assert 550 - 15 <= np.linalg.norm(seg[:, 0] - seg[:, 1], axis=1).sum() <= 570 + 15
    # Ear breadth (preaurale - postaurale): the pinna's extent across its long axis.
    ear = v[default.regions["ear_l"].numpy()]
    a, b = ear_coordinates(ear)[:2]
    pinna = ear[a * a + b * b < 1.0]
    across = np.cross(v[lm["superaurale_l"]] - v[lm["subaurale_l"]], [1.0, 0.0, 0.0])
    extent = np.ptp(pinna @ (across / np.linalg.norm(across)))
    assert 33 - 4 <= extent <= 35 + 4


def _midline_profile(t, y_lo: float, y_hi: float) -> tuple[np.ndarray, np.ndarray]:
    v = t.vertices.numpy()
    mid = np.flatnonzero(t.sym.numpy() == np.arange(len(v)))
    sel = mid[(v[mid, 2] > 60) & (v[mid, 1] > y_lo) & (v[mid, 1] < y_hi)]
    sel = sel[np.argsort(v[sel, 1])]
    return v[sel, 1], v[sel, 2]


def test_lips_meet_at_a_closed_mouth_line(default):
    lm, v = default.landmarks, default.vertices.numpy()
    y, z = _midline_profile(default, -70.0, -30.0)
    ls, li = v[lm["labiale_superius"]], v[lm["labiale_inferius"]]
    # The mouth line: the deepest midline point between the two lips' most prominent points.
    between = (y > li[1]) & (y < ls[1])
    assert between.sum() >= 1
    stomion_z = z[between].min()
    assert min(ls[2], li[2]) - stomion_z > 2.0  # a crease between two lips...
    assert min(ls[2], li[2]) - stomion_z < 8.0  # ...that meet: no open mouth
    assert abs(float(y[between][np.argmin(z[between])]) - MOUTH["stomion_y"]) < 3.0
    # Vermilion border: above labiale superius the skin lip falls back to the subnasale, below
    # labiale inferius the skin falls back into the mentolabial sulcus.
    sn = v[lm["subnasale"]]
    assert ls[2] - sn[2] > 2.0
    below = (y < li[1]) & (y > li[1] - 14.0)
    assert li[2] - z[below].min() > 2.0
    # The upper border is a ridge: labiale superius stands forward of the midline points 3 mm
    # above and below it (interpolated along the profile).
    zi = np.interp([ls[1] - 3.0, ls[1] + 3.0], y, z)
    assert bool((ls[2] - zi > 0.3).all())


def test_vermilion_border_curves_as_a_cupids_bow():
    # On the surface field: the upper border's height along the lip dips at the midline and
    # peaks over the philtral columns.
    from torchcranio.synthetic._field import _mouth_lines

    x = np.array([0.0, 5.5, 15.0, 24.0])
    stomion, upper, lower, _ = _mouth_lines(x)
    assert upper[1] > upper[0] + 0.5 and upper[1] > upper[2]
    assert bool((upper > stomion).all()) and bool((lower < stomion).all())
    assert upper[3] - stomion[3] < upper[0] - stomion[0]  # the lips thin towards the corners


def _underside_height(x: float, z: float) -> float:
    """Height of the nose's underside above (x, ·, z).

    Marching up from the upper lip: the first surface point after the air below the nose.
    """
    ys = np.linspace(-45.0, -10.0, 701)
    inside = head_field(np.stack([np.full_like(ys, x), ys, np.full_like(ys, z)], 1)) < 0
    air = int(np.argmax(~inside))
    return float(ys[air + int(np.argmax(inside[air:]))])


def test_nose_has_alae_columella_and_closed_nostrils(default):
    lm, v = default.landmarks, default.vertices.numpy()
    # Alae: the alare lies lateral of the tip and well behind it; the alar crease makes a dip
    # between the ala and the cheek along the horizontal line through the alare.
    al, prn = v[lm["alare_l"]], v[lm["pronasale"]]
    assert al[0] > 14.0 and prn[2] - al[2] > 12.0
    xs = np.linspace(NOSE["alare"][0] - 2.0, NOSE["alare"][0] + 10.0, 49)
    zs = np.linspace(110.0, 70.0, 801)
    front = []
    for x in xs:
        f = head_field(np.stack([np.full_like(zs, x), np.full_like(zs, NOSE["alare"][1]), zs], 1))
        front.append(zs[np.argmax(f < 0)])
    front = np.array(front)
    chord = np.linspace(front[0], front[-1], len(front))
    assert (chord - front).max() > 1.0
    # Nostrils: smooth pits in the underside, higher than the columella beside them and
    # closed (the mesh has no boundary but the neck's, tested elsewhere).
    col, ala = _underside_height(0.0, 101.0), _underside_height(NOSE["ala"][0], 101.0)
    nostril = _underside_height(6.5, 101.0)
    assert nostril - col > 2.0 and nostril - ala > 2.0
    assert nostril < prn[1] - 5.0


def test_eyelids_frame_an_almond_fissure():
    # The lids lie over the eyeball above and below an almond-shaped fissure that narrows to
    # both corners; the surface in the fissure is the eyeball's own.
    from torchcranio.synthetic._field import _lids

    (x0, y0), (x1, y1) = EYE["inner"], EYE["outer"]
    xm, ym = 0.5 * (x0 + x1), 0.5 * (y0 + y1)

    def lid(x: float, y: float) -> float:
        return float(_lids(np.array([[x, y, 80.0]]))[0])

    assert lid(xm, ym) < 0.3
    assert lid(xm, ym + EYE["open_up"] + 1.5) > 1.2
    assert lid(xm, ym - EYE["open_down"] - 1.5) > 1.0
    # Near the corners the fissure closes: points 2 mm above the chord are already on the lid.
    assert lid(x0 + 1.0, y0 + 2.5) > 1.0 and lid(x1 - 1.0, y1 + 2.5) > 1.0
    # The upper lid's crease: a fold a few millimetres above the margin.
    q = np.linspace(ym + EYE["open_up"] + 1.5, ym + EYE["open_up"] + 12.0, 60)
    t = _lids(np.stack([np.full_like(q, xm), q, np.full_like(q, 80.0)], 1))
    assert t.max() - t.min() > 0.6


def test_ears_stand_off_with_helix_antihelix_and_concha(default):
    ear = default.vertices.numpy()[default.regions["ear_l"].numpy()]
    a, b, w, _ = ear_coordinates(ear)
    s = np.hypot(a, b)
    # The pinna stands off the head it is attached to, most at the rear rim.
    lift = ear_lift(ear)
    assert lift.max() > 10.0
    assert np.median(lift[(s < 1.0) & (b > 0.5)]) > np.median(lift[(s < 1.0) & (b < -0.5)])
    # Height above the pinna plane: the concha is a bowl well below the antihelix and the
    # helix rim around it.
    concha = w[(np.hypot((a + 0.12) / 0.34, (b + 0.18) / 0.40) < 0.5)]
    antihelix = w[(s > 0.5) & (s < 0.7) & (b > 0.2)]
    helix = w[(s > 0.8) & (s < 0.95) & (a > 0.3)]
    assert concha.size and antihelix.size and helix.size
    assert antihelix.max() - concha.min() > 5.0
    assert helix.max() - concha.min() > 5.0
    # The ear reads from the front and from behind: it reaches well beyond the skull's breadth
    # in both silhouettes (the same x extent seen along z either way), and from the side it
    # spans its length and breadth.
    eurion = float(default.vertices[default.landmarks["eurion_l"], 0])
    assert ear[:, 0].max() - eurion > 8.0


def test_style_is_recorded_and_checked(default):
    assert default.style == "detailed" and default.copy().style == "detailed"
    assert head_template(12).style == "classic"
    # The styles share names but not geometry.
    classic = head_template(12)
    detailed = head_template(12, style="detailed")
    assert tuple(classic.landmarks) == tuple(detailed.landmarks)
    assert tuple(classic.regions) == tuple(detailed.regions)
    with pytest.raises(ParameterError, match="style"):
        head_template(12, style="fancy")
