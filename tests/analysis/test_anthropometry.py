"""Anthropometric measurements against hand-computed values, trimesh and the literature."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from torchcranio import ParameterError
from torchcranio.analysis import MEASUREMENTS, growth_ratio, measurements
from torchcranio.synthetic import growth_factors, head_template, population
from torchcranio.synthetic.population import _cached_weights, grow

# A horizontal cross-section (x, z) with a notch on the right side: the tape bridges it.
OUTLINE = [(70, -90), (70, 100), (-70, 100), (-70, 10), (-60, 0), (-70, -10), (-70, -90)]
LANDMARKS = {
    "glabella": (0.0, 0.0, 100.0),
    "opisthocranion": (0.0, 0.0, -90.0),
    "eurion_l": (70.0, 0.0, 0.0),
    "eurion_r": (-70.0, 0.0, 30.0),  # not straight across: the plane must still be y = 0
    "tragion_l": (65.0, -5.0, 0.0),
    "tragion_r": (-65.0, -5.0, 0.0),
    "nasion": (0.0, -10.0, 95.0),
    "subnasale": (0.0, -50.0, 90.0),
    "gnathion": (0.0, -110.0, 80.0),
}


def _prism(half_height: float = 40.0) -> tuple[torch.Tensor, torch.Tensor]:
    n = len(OUTLINE)
    ring = np.array([(x, 0.0, z) for x, z in OUTLINE])
    bottom, top = ring + [0, -half_height, 0], ring + [0, half_height, 0]
    verts = np.concatenate([bottom, top, [[0, -half_height, 5]], [[0, half_height, 5]]])
    tri = []
    for i in range(n):
        j = (i + 1) % n
        tri += [(i, j, n + j), (i, n + j, n + i), (2 * n, j, i), (2 * n + 1, n + i, n + j)]
    return torch.tensor(verts), torch.tensor(tri)


def test_measurements_on_a_crafted_mesh_match_hand_computation():
    v, f = _prism()
    m = measurements(v, LANDMARKS, triangles=f)
    assert set(m) == set(MEASUREMENTS)
    breadth = math.hypot(140.0, 30.0)
    want = {
        "cranial_length": 190.0,
        "cranial_breadth": breadth,
        "cephalic_index": 100.0 * breadth / 190.0,
        # The section is the outline; a tape spans the notch: the bounding rectangle's perimeter.
        "head_circumference": 2 * (140.0 + 190.0),
        "upper_facial_depth": math.hypot(5.0, 95.0),
        "middle_facial_depth": math.hypot(45.0, 90.0),
        "lower_facial_depth": math.hypot(105.0, 80.0),
        "face_height": math.hypot(100.0, 15.0),
    }
    for name, value in want.items():
        assert float(m[name]) == pytest.approx(value, abs=1e-9), name


def test_vertex_indices_batches_and_errors():
    t = head_template(10)
    pop = population(3, seed=4, resolution=10)
    batched = measurements(pop.vertices, t.landmarks, triangles=t.triangles)
    for i in range(3):
        one = measurements(pop.mesh(i))  # a Mesh brings its landmarks and triangles
        for name in MEASUREMENTS:
            assert float(batched[name][i]) == pytest.approx(float(one[name]), rel=1e-12)
    # Scaling a head scales every length and keeps the index.
    big = measurements(1.1 * pop.vertices[0], t.landmarks, triangles=t.triangles)
    small = measurements(pop.vertices[0], t.landmarks, triangles=t.triangles)
    assert float(big["head_circumference"]) == pytest.approx(
        1.1 * float(small["head_circumference"])
    )
    assert float(big["cephalic_index"]) == pytest.approx(float(small["cephalic_index"]))
    marks = dict(t.landmarks)
    del marks["gnathion"]
    with pytest.raises(ParameterError, match="gnathion"):
        measurements(pop.vertices[0], marks, triangles=t.triangles)
    with pytest.raises(ParameterError, match="triangles"):
        measurements(pop.vertices[0], t.landmarks)


def test_head_circumference_matches_a_trimesh_section():
    trimesh = pytest.importorskip("trimesh")
    from scipy.spatial import ConvexHull

    t = head_template(16)
    m = measurements(t.vertices, t.landmarks, triangles=t.triangles)
    g = t.vertices[t.landmarks["glabella"]].numpy()
    op = t.vertices[t.landmarks["opisthocranion"]].numpy()
    tr = (t.vertices[t.landmarks["eurion_l"]] - t.vertices[t.landmarks["eurion_r"]]).numpy()
    u = (op - g) / np.linalg.norm(op - g)
    w = tr - (tr @ u) * u
    w /= np.linalg.norm(w)
    mesh = trimesh.Trimesh(t.vertices.numpy(), t.triangles.numpy(), process=False)
    segs = trimesh.intersections.mesh_plane(mesh, np.cross(u, w), g)
    pts = segs.reshape(-1, 3)
    # The g–op plane cuts the template in one loop, so every section point counts.
    plane = np.stack([(pts - g) @ u, (pts - g) @ w], 1)
    hull = ConvexHull(plane)
    ring = plane[hull.vertices]
    ref = np.linalg.norm(ring - np.roll(ring, -1, 0), axis=1).sum()
    assert float(m["head_circumference"]) == pytest.approx(ref, rel=1e-9)


def test_growth_ratio_is_eq_4_14():
    assert growth_ratio(160.0, 190.0) == pytest.approx(0.1875)
    r = growth_ratio({"a": 3.0, "b": 5.0}, {"a": 4.0, "b": 7.0, "c": 1.0})
    assert r == pytest.approx({"a": 1 / 3, "b": 0.4})
    torch.testing.assert_close(
        growth_ratio(torch.tensor([2.0, 4.0]), torch.tensor([3.0, 5.0])),
        torch.tensor([0.5, 0.25], dtype=torch.float64),
    )
    with pytest.raises(ParameterError):
        growth_ratio(0.0, 1.0)


def test_synthetic_truth_growth_matches_the_generating_factors():
    # Growth scales each vertex about the origin by its own factor; the eurions are mirror
    # images with one factor s, so eu–eu grows exactly by s(20) / s(0) - 1 (eq. 4.14).
    t = head_template(12)
    w = _cached_weights(12)
    f = growth_factors([0.0, 20.0], [1, 1])
    heads = grow(t.vertices.numpy()[None].repeat(2, 0), w, f)
    scale = grow(np.ones((2, t.n_vertices, 3)), w, f)[:, t.landmarks["eurion_l"], 0]
    m = measurements(torch.from_numpy(heads), t.landmarks, triangles=t.triangles)
    got = growth_ratio(m["cranial_breadth"][0], m["cranial_breadth"][1])
    assert float(got) == pytest.approx(scale[1] / scale[0] - 1, rel=1e-9)
    assert 0.15 < float(got) < 0.3  # the cranium's growth (thesis: about 19 % in length)


def _literature(shared_dir) -> dict[str, tuple[float, float]]:
    text = (shared_dir / "data" / "anthropometry.md").read_text()
    rows = {}
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[2].startswith("≈"):
            men, women = (float(re.sub(r"[^0-9.]", "", c)) for c in cells[2:])
            rows[cells[0]] = (men, women)
    return rows


def test_adult_heads_match_the_anthropometric_literature(shared_dir):
    # Adult means (Farkas 1994, ../shared/data/anthropometry.md), SDs of roughly 3–7 mm: the
    # synthetic population's mean adult of each sex lies within 2 × 7 mm of each length and
    # within 5 % of the head circumference.
    lit = _literature(shared_dir)
    names = {
        "head length": "cranial_length",
        "head breadth": "cranial_breadth",
        "face height": "face_height",
        "head circumference": "head_circumference",
    }
    assert set(names) <= set(lit)
    t = head_template(16)
    w = _cached_weights(16)
    for col, sex in ((0, 1), (1, 0)):
        adult = grow(t.vertices.numpy()[None], w, growth_factors([40.0], [sex]))
        m = measurements(torch.from_numpy(adult[0]), t.landmarks, triangles=t.triangles)
        for label, key in names.items():
            want = lit[label][col]
            tol = 0.05 * want if key == "head_circumference" else 14.0
            assert abs(float(m[key]) - want) < tol, (label, sex, float(m[key]), want)
