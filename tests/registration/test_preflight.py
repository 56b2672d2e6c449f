"""Inputs that used to register without a word and leave landmark errors of 100 mm.

Collinear landmarks, triangles all [0, 0, 0], a 5-point scan, unmatched landmark names, and CPD on
valid float32 data far from the origin or at tiny scales.
"""

from __future__ import annotations

import pytest
import torch

import torchcranio as tc
from torchcranio.camera import axis_angle_to_matrix
from torchcranio.errors import DegenerateInputError, MeshError, ParameterError
from torchcranio.registration import cpd, register
from torchcranio.registration._preflight import MIN_SCAN_POINTS, check_register_options
from torchcranio.synthetic import head_template, population, scan

RES = 8


@pytest.fixture(scope="module")
def case():
    tpl = head_template(RES)
    pop = population(1, seed=3, resolution=RES)
    s = scan(pop.vertices[0], seed=10, noise=0.2, density=12)
    return tpl, s


def _shared(tpl, s):
    names = [n for n in tpl.landmarks if n in s.landmarks]
    return {n: tpl.landmarks[n] for n in names}, {n: s.landmarks[n] for n in names}


def test_collinear_scan_landmarks(case):
    tpl, s = case
    tl, sl = _shared(tpl, s)
    line = {n: torch.tensor([float(i), 2.0 * i, 0.5 * i]) for i, n in enumerate(sl)}
    with pytest.raises(DegenerateInputError, match="scan_landmarks: .*collinear"):
        register(tpl, s, tl, line, method="cpd_lb")
    same = {n: s.landmarks["nasion"] for n in sl}
    with pytest.raises(DegenerateInputError, match="scan_landmarks: all .* coincide"):
        register(tpl, s, tl, same, method="cpd_lb")


def test_scan_triangles_all_zero_area(case):
    tpl, s = case
    bad = tc.Mesh(s.vertices, torch.zeros_like(s.triangles), s.landmarks)
    with pytest.raises(MeshError, match=r"scan.triangles: .* zero area"):
        register(tpl, bad, method="cpd_lb")


def test_tiny_and_flat_scans(case):
    tpl, s = case
    five = tc.Mesh(s.vertices[:5], torch.tensor([[0, 1, 2], [2, 3, 4]]), s.landmarks)
    with pytest.raises(DegenerateInputError, match=f"scan: 5 points.*at least {MIN_SCAN_POINTS}"):
        register(tpl, five, method="cpd_lb")
    flat = s.vertices.clone()
    flat[:, 2] = 0.0
    with pytest.raises(DegenerateInputError, match="scan: .* on one plane"):
        register(tpl, flat, method="cpd_lb")


def test_landmarks_far_from_the_scan_or_in_other_units(case):
    tpl, s = case
    tl, sl = _shared(tpl, s)
    with pytest.raises(DegenerateInputError, match="bounding box"):
        register(tpl, s, tl, {n: p + 5000.0 for n, p in sl.items()}, method="cpd_lb")
    centre = s.vertices.mean(0)
    metres = {n: centre + (p - centre) / 1000.0 for n, p in sl.items()}
    with pytest.raises(DegenerateInputError, match="other units"):
        register(tpl, s, tl, metres, method="cpd_lb")


def test_landmark_mappings_without_shared_names(case):
    tpl, s = case
    with pytest.raises(ParameterError, match="no landmark name is shared"):
        register(tpl, s, {"a": 1, "b": 2, "c": 3}, {"x": [0.0, 0.0, 0.0]}, method="cpd_lb")
    tl, sl = _shared(tpl, s)
    sl["nasion"] = [1.0, 2.0]
    with pytest.raises(tc.ShapeError, match=r"scan_landmarks\['nasion'\]"):
        register(tpl, s, tl, sl, method="cpd_lb")


def test_valid_scan_still_registers(case):
    tpl, s = case
    res = register(tpl, s, method="cpd_lb")
    assert res.qc["landmark_error"] < 6.0


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"beta": -1}, "options.beta"),
        ({"w": 1.0}, "options.w"),
        ({"max_points": 5}, "options.max_points"),
        ({"project_onto": "mesh"}, "options.project_onto"),
        ({"adapt": "yes"}, "options.adapt"),
        ({"seed": 1.5}, "options.seed"),
        ({"parts": {"nose": "nasion"}}, "options.parts"),
    ],
)
def test_option_table(options, match):
    with pytest.raises(ParameterError, match=match):
        check_register_options(options)
    check_register_options({"beta": 2.0, "w": 0.1, "max_points": None, "seed": 3})


# -- CPD normalisation in float64 -------------------------------------------------------------
def _pair(dtype=torch.float64):
    g = torch.Generator().manual_seed(0)
    y = torch.randn(200, 3, generator=g, dtype=torch.float64)
    R = axis_angle_to_matrix(torch.tensor([0.2, 0.1, -0.1], dtype=torch.float64))
    x = 1.3 * y @ R.T + torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    return y, x, R


@pytest.mark.parametrize(("scale", "offset"), [(1e-8, 0.0), (1.0, 1e6), (100.0, 1e6)])
def test_cpd_float32_far_from_origin_or_tiny(scale, offset):
    y, x, R = _pair()
    ys, xs = (y * scale + offset).float(), (x * scale + offset).float()
    res = cpd.rigid(ys, xs)
    # Reference: the same motion recovered at unit scale; float32 resolves ~1e-7 of the
    # coordinates' magnitude (|offset| dominates when there is one).
    torch.testing.assert_close(res.R.double(), R, rtol=0, atol=5e-3 if offset else 1e-5)
    resolution = 1.2e-7 * max(abs(offset), scale) * 64
    err = (res.points.double() - xs.double()).abs().max()
    assert float(err) <= max(resolution, 1e-4 * scale)
    nr = cpd.nonrigid(ys, xs)
    assert bool(torch.isfinite(nr.points).all())


def test_cpd_coincident_points_name_the_argument():
    y, _, _ = _pair()
    with pytest.raises(DegenerateInputError, match="^source: all 10 points coincide"):
        cpd.rigid(torch.ones(10, 3), y)
    with pytest.raises(DegenerateInputError, match="^target: all 10 points coincide"):
        cpd.affine(y, torch.full((10, 3), 1e6))
