"""Outline extraction against exact silhouettes of analytic solids, cropping and ear removal."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchcranio.errors import MeshError, ParameterError, ShapeError
from torchcranio.outlines.extraction import landmark_positions
from torchcranio.profiles import VIEWS, extract_profiles, flatten_ears, neck_plane, view_coordinates

AXES = np.array([70.0, 90.0, 100.0])  # ellipsoid semi-axes along x, y, z (mm)
SHIFT = np.array([3.0, -7.0, 11.0])


def _ellipse_distance(points: np.ndarray, a: float, b: float) -> np.ndarray:
    """First-order distance of 2D points from the ellipse (u/a)² + (v/b)² = 1 (exact to O(d²))."""
    f = (points[:, 0] / a) ** 2 + (points[:, 1] / b) ** 2 - 1.0
    g = np.hypot(2 * points[:, 0] / a**2, 2 * points[:, 1] / b**2)
    return np.abs(f / g)


@pytest.fixture(scope="module")
def ellipsoid():
    s = trimesh.creation.icosphere(subdivisions=5)
    return s.vertices * AXES + SHIFT, s.faces


@pytest.mark.parametrize("resolution", [0.25, 0.5])
def test_raster_outlines_match_exact_ellipsoid_silhouettes(ellipsoid, resolution):
    v, f = ellipsoid
    out = extract_profiles(v, f, resolution=resolution)
    assert set(out) == {"side", "top", "front"}
    for view, (i, j) in VIEWS.items():
        pts = out[view].numpy() - SHIFT[[i, j]]  # outlines stay in the head's own coordinates
        d = _ellipse_distance(pts, AXES[i], AXES[j])
        # The icosphere's own polygonal error is ~0.02 mm; the rest is rasterisation.
        assert d.mean() < 0.3 * resolution, (view, d.mean())
        assert d.max() < resolution, (view, d.max())
        # The outline goes all the way round at about the requested spacing (0.5 mm).
        perimeter = np.linalg.norm(np.diff(np.vstack([pts, pts[:1]]), axis=0), axis=1).sum()
        assert len(pts) == pytest.approx(perimeter / 0.5, rel=0.02)


def test_sphere_outline_radius():
    s = trimesh.creation.icosphere(subdivisions=5, radius=80.0)
    side = extract_profiles(s.vertices, s.faces, views=("side",))["side"].numpy()
    r = np.linalg.norm(side, axis=1)
    assert abs(np.median(r) - 80.0) < 0.05
    assert np.abs(r - 80.0).max() < 0.25


def test_sweep_is_less_accurate_than_raster(ellipsoid):
    v, f = ellipsoid
    raster = extract_profiles(v, f, views=("side",))["side"].numpy() - SHIFT[[2, 1]]
    sweep = extract_profiles(v, f, views=("side",), method="sweep", resolution=2.0)["side"]
    sweep = sweep.numpy() - SHIFT[[2, 1]]
    e_raster = _ellipse_distance(raster, 100.0, 90.0)
    e_sweep = _ellipse_distance(sweep, 100.0, 90.0)
    assert np.median(e_sweep) > 3 * np.median(e_raster)
    assert np.median(e_sweep) < 1.0  # but it is a silhouette all the same


def test_orientation_start_and_dtype(ellipsoid):
    v, f = ellipsoid
    out = extract_profiles(torch.as_tensor(v, dtype=torch.float32), f, views=("front",))
    p = out["front"]
    assert p.dtype == torch.float32
    x, y = p[:, 0].double().numpy(), p[:, 1].double().numpy()
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    assert area > 0  # counter-clockwise
    assert y[0] == pytest.approx(y.max())  # starts at the top


def test_batched_input_returns_a_list(ellipsoid):
    v, f = ellipsoid
    vb = np.stack([v, v * 1.1])
    out = extract_profiles(vb, f, views=("side",))
    assert isinstance(out, list) and len(out) == 2
    top = [float(o["side"][:, 1].max()) for o in out]
    assert top[1] == pytest.approx(1.1 * top[0], abs=0.3)


def test_explicit_crop_plane_cuts_the_silhouette(ellipsoid):
    v, f = ellipsoid
    cut = extract_profiles(v, f, views=("side",), crop=((0.0, SHIFT[1], 0.0), (0.0, 1.0, 0.0)))
    y = cut["side"][:, 1].numpy()
    assert y.min() == pytest.approx(SHIFT[1], abs=0.3)
    assert y.max() == pytest.approx(SHIFT[1] + 90.0, abs=0.3)


def test_neck_plane_from_landmarks():
    marks = {
        "nasion": np.array([0.0, 20.0, 95.0]),
        "pronasale": np.array([0.0, -15.0, 115.0]),
        "gnathion": np.array([0.0, -90.0, 90.0]),
        "tragion_l": np.array([80.0, 0.0, 0.0]),  # ear landmarks do not count as facial
    }
    origin, normal = neck_plane(marks, drop=0.5, slope=15.0)
    face = np.stack([marks[k] for k in ("nasion", "pronasale", "gnathion")])
    size = np.linalg.norm(face - face.mean(0), axis=1).mean()
    assert origin[1] == pytest.approx(-90.0 - 0.5 * size)
    assert origin[2] == pytest.approx(90.0)
    np.testing.assert_allclose(normal, [0.0, np.cos(np.radians(15)), np.sin(np.radians(15))])
    # Behind the face the cut rises: a point 100 mm further back must be higher to be kept.
    behind = origin + np.array([0.0, 100.0 * np.tan(np.radians(15)) - 1.0, -100.0])
    assert (behind - origin) @ normal < 0


def test_synthetic_head_crop_and_ears(heads):
    pop, outlines, truth = heads
    t = pop.template
    v = pop.vertices[0]
    marks = truth[0]
    o = outlines[0]
    # The neck is cut below the chin: nothing of the outline lies far below the gnathion.
    assert o["side"][:, 1].min() > marks["gnathion"][1] - 60.0
    assert o["side"][:, 1].min() < marks["gnathion"][1] - 10.0
    # The face is intact: the side outline reaches the nasal tip.
    assert float(o["side"][:, 0].max()) == pytest.approx(marks["pronasale"][2], abs=1.0)
    # Ears are pressed onto the scalp in the top and front views only.
    with_ears = extract_profiles(v, t.triangles, t.landmarks, remove_ears=False)
    ear = np.concatenate([t.regions["ear_l"].numpy(), t.regions["ear_r"].numpy()])
    skull = np.setdiff1d(np.arange(len(v)), ear)
    skull_width = np.abs(v.numpy()[skull, 0][v.numpy()[skull, 1] > -60]).max()
    for view in ("top", "front"):
        assert float(with_ears[view][:, 0].abs().max()) > skull_width + 2.0
        assert float(o[view][:, 0].abs().max()) < skull_width + 0.5
    np.testing.assert_allclose(with_ears["side"].numpy(), o["side"].numpy())
    flat, moved = flatten_ears(v.numpy(), marks)
    proud = ear[np.abs(v.numpy()[ear, 0]) > skull_width]  # ear parts beyond the skull's width
    assert len(proud) > 50 and np.isin(proud, moved).all()
    assert np.abs(flat[:, 0]).max() < skull_width + 0.5
    assert len(np.setdiff1d(moved, ear)) < 0.05 * len(moved)  # the rest of the head stays


def test_view_coordinates_and_landmark_inputs():
    p = torch.tensor([[1.0, 2.0, 3.0]])
    assert view_coordinates(p, "side").tolist() == [[3.0, 2.0]]
    assert view_coordinates(p, "top").tolist() == [[1.0, 3.0]]
    assert view_coordinates(p, "front").tolist() == [[1.0, 2.0]]
    v = np.arange(12.0).reshape(4, 3)
    marks = landmark_positions({"a": 2, "b": torch.tensor([1.0, 2.0, 3.0])}, v)
    np.testing.assert_allclose(marks["a"], v[2])
    np.testing.assert_allclose(marks["b"], [1.0, 2.0, 3.0])
    with pytest.raises(ParameterError, match="landmarks\\['a'\\]"):
        landmark_positions({"a": 7}, v)


def test_bad_inputs(ellipsoid):
    v, f = ellipsoid
    with pytest.raises(ParameterError, match="view"):
        extract_profiles(v, f, views=("back",))
    with pytest.raises(MeshError, match="triangles"):
        extract_profiles(v, f + len(v))
    with pytest.raises(ShapeError, match="vertices"):
        extract_profiles(v[:, :2], f)
    with pytest.raises(ParameterError, match="method"):
        extract_profiles(v, f, method="marching")
    with pytest.raises(ParameterError, match="resolution"):
        extract_profiles(v, f, resolution=0.0)


def test_simulated_scan_gives_the_same_outlines(heads):
    """A noisy re-triangulated scan with holes has the outlines of the head it scans.

    The scan has holes behind the ears and landmark positions (not indices), and is brought back
    into the head frame.
    """
    from scipy.spatial import cKDTree

    from torchcranio.synthetic import scan

    pop, outlines, _ = heads
    s = scan(pop.vertices[2], seed=4, noise=0.2, holes=("ears",))
    r, t = s.rotation.double(), s.translation.double()
    v = (s.vertices.double() - t) @ r  # undo scanner = source @ R.T + t
    marks = {n: (p.double() - t) @ r for n, p in s.landmarks.items()}
    got = extract_profiles(v, s.triangles, marks)
    for view in ("side", "top", "front"):
        ref = outlines[2][view].numpy()
        d = cKDTree(ref).query(got[view].numpy())[0]
        assert np.median(d) < 0.5, (view, np.median(d))
        assert np.percentile(d, 99) < 2.0, (view, np.percentile(d, 99))
