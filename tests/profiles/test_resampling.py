"""Resampling: counts, order, rays from the ellipse centre, landmarks at their layout indices."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchcranio.errors import DegenerateInputError, ParameterError
from torchcranio.profiles import SIDE_CHAIN, fit_ellipse, profile_layout, resample_profile


def _ellipse(a: float, b: float, centre=(0.0, 0.0), n: int = 3000) -> torch.Tensor:
    t = torch.linspace(0, 2 * math.pi, n + 1, dtype=torch.float64)[:-1]
    return torch.stack([centre[0] + a * t.cos(), centre[1] + b * t.sin()], 1)


def _arc_positions(points: np.ndarray, outline: np.ndarray) -> np.ndarray:
    closed = np.vstack([outline, outline[:1]])
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    idx = np.argmin(np.linalg.norm(points[:, None] - outline[None], axis=-1), axis=1)
    return s[idx]


def test_fit_ellipse_is_exact():
    t = torch.linspace(0, math.pi, 40, dtype=torch.float64)  # half an ellipse suffices
    pts = torch.stack([12 + 70 * t.cos(), -5 + 45 * t.sin()], 1)
    c, axes, _ = fit_ellipse(pts)
    np.testing.assert_allclose(c.numpy(), [12, -5], atol=1e-2)
    np.testing.assert_allclose(sorted(axes.tolist()), [45, 70], atol=1e-2)


@pytest.mark.parametrize("view", ["top", "front"])
def test_round_views_are_rays_at_equal_angles(view):
    outline = _ellipse(75.0, 95.0, centre=(4.0, -3.0))
    out = resample_profile(outline, None, n_points=90, view=view).numpy()
    assert out.shape == (90, 2)
    d = out - np.array([4.0, -3.0])
    on = (d[:, 0] / 75.0) ** 2 + (d[:, 1] / 95.0) ** 2
    np.testing.assert_allclose(on, 1.0, atol=1e-6)  # on the outline (the spline is exact here)
    angle = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    np.testing.assert_allclose(np.diff(angle), 2 * math.pi / 90, atol=1e-4)  # counter-clockwise
    assert angle[0] == pytest.approx(math.pi / 2, abs=1e-4)  # starts straight up / forwards


def test_start_landmark_sets_the_first_ray():
    outline = _ellipse(75.0, 95.0)
    start = torch.tensor([75.0 * math.cos(1.0), 95.0 * math.sin(1.0)], dtype=torch.float64)
    out = resample_profile(outline, {"pronasale": start}, n_points=60, view="top")
    np.testing.assert_allclose(out[0].numpy(), start.numpy(), atol=1e-3)


def test_side_layout_counts_and_indices():
    lay = profile_layout("side", 200)
    assert lay.n_points == 200 and lay.landmarks["nasion"] == 0
    assert sum(lay.segments) + len(lay.cranial) + 1 == 200
    idx = [lay.landmarks[n] for n in SIDE_CHAIN[:-1]]
    assert idx == sorted(idx) and idx[0] == len(lay.cranial) + 1
    assert set(lay.ellipse) <= set(lay.cranial)
    with pytest.raises(ParameterError):
        profile_layout("side", 20)
    with pytest.raises(ParameterError):
        profile_layout("side", 200, chain=("pronasale", "pogonion"))


def test_side_profiles_in_order_with_landmarks_in_place(heads):
    _, outlines, truth = heads
    lay = profile_layout("side", 160)
    for o, t in zip(outlines[:4], truth[:4]):
        raw = o["side"].numpy()
        marks = {n: torch.from_numpy(t[n][[2, 1]]) for n in SIDE_CHAIN}
        out = resample_profile(o["side"], marks, layout=lay).numpy()
        assert out.shape == (160, 2)
        # Every landmark sits at its layout index, on the outline next to the given point.
        for name, i in lay.landmarks.items():
            assert np.linalg.norm(out[i] - t[name][[2, 1]]) < 1.5, name
        # One counter-clockwise lap: positions along the outline increase from nasion round.
        s = _arc_positions(out, raw)
        steps = np.diff(np.concatenate([s, s[:1]])) % (s.max() + 1e-9 + 1.0)
        laps = np.sum(np.diff(np.concatenate([s, s[:1]])) < 0)
        assert laps == 1, laps
        assert (steps > 0).all()
        # Points lie on the outline.
        gap = np.min(np.linalg.norm(out[:, None] - raw[None], axis=-1), axis=1)
        assert gap.max() < 0.5


def test_side_resampling_finds_its_own_landmarks(heads):
    _, outlines, truth = heads
    out = resample_profile(outlines[1]["side"], None, n_points=120).numpy()
    lay = profile_layout("side", 120)
    assert np.linalg.norm(out[lay.landmarks["pronasale"]] - truth[1]["pronasale"][[2, 1]]) < 2.0


def test_bad_landmarks():
    outline = _ellipse(75.0, 95.0)
    with pytest.raises(ParameterError, match="missing"):
        resample_profile(outline, {"nasion": torch.zeros(2)}, view="side")
    marks = {n: outline[k * 300] for k, n in enumerate(reversed(SIDE_CHAIN))}
    with pytest.raises(DegenerateInputError, match="counter-clockwise"):
        resample_profile(outline, marks, view="side")
