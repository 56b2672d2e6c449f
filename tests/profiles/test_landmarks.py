"""The disc operator against the closed form on circles; profile landmarks on synthetic heads."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchcranio.errors import DegenerateInputError, ParameterError
from torchcranio.profiles import PROFILE_LANDMARKS, disc_operator, profile_landmarks


def _circle(radius: float, n: int = 1000, clockwise: bool = False) -> torch.Tensor:
    t = torch.linspace(0, 2 * math.pi, n + 1, dtype=torch.float64)[:-1]
    if clockwise:
        t = -t
    return radius * torch.stack([t.cos(), t.sin()], 1)


def _alpha_circle(big: float, r: float) -> float:
    """Exact α for a disc of radius r centred on a circle of radius big.

    Outside minus inside area over the disc area, with the inside a circle-circle lens.
    """
    d = big
    lens = (
        r * r * math.acos((d * d + r * r - big * big) / (2 * d * r))
        + big * big * math.acos((d * d + big * big - r * r) / (2 * d * big))
        - 0.5 * math.sqrt((-d + r + big) * (d + r - big) * (d - r + big) * (d + r + big))
    )
    return 1.0 - 2.0 * lens / (math.pi * r * r)


@pytest.mark.parametrize("big, r", [(50.0, 10.0), (30.0, 12.0), (200.0, 10.0)])
def test_disc_operator_matches_closed_form_on_circles(big, r):
    convex = disc_operator(_circle(big), r)
    expected = _alpha_circle(big, r)
    assert expected > 0
    np.testing.assert_allclose(convex.numpy(), expected, atol=2e-3)
    # Traversed clockwise the same circle bounds a hole: a concavity of the same strength.
    concave = disc_operator(_circle(big, clockwise=True), r)
    np.testing.assert_allclose(concave.numpy(), -expected, atol=2e-3)


def test_disc_operator_is_zero_on_a_straight_line():
    x = torch.linspace(-100, 100, 801, dtype=torch.float64)
    line = torch.stack([x, 0.3 * x + 5], 1)
    alpha = disc_operator(line, 10.0, closed=False)
    assert alpha[100:-100].abs().max() < 1e-6


def test_landmarks_on_synthetic_heads(heads):
    pop, outlines, truth = heads
    errors: dict[str, list[float]] = {}
    for o, t in zip(outlines, truth):
        found = profile_landmarks(o["side"])
        assert set(found) == set(PROFILE_LANDMARKS["side"])
        for name, p in found.items():
            if name in t:
                errors.setdefault(name, []).append(
                    float(np.linalg.norm(p.numpy() - t[name][[2, 1]]))
                )
    median = {n: float(np.median(e)) for n, e in errors.items()}
    overall = float(np.median(np.concatenate(list(errors.values()))))
    assert overall <= 2.0, median
    # Sharp features are found to within a millimetre; flat ones (chin front, back of the head,
    # top) are ill-defined along the outline and only bounded loosely.
    for name in ("pronasale", "subnasale", "labiale_superius", "labiale_inferius"):
        assert median[name] <= 1.0, (name, median)
    for name in ("nasion", "glabella", "gnathion", "vertex", "opisthocranion", "pogonion"):
        assert median[name] <= 4.0, (name, median)


def test_top_and_front_extreme_landmarks(heads):
    _, outlines, truth = heads
    top = profile_landmarks(outlines[0]["top"], "top")
    assert set(top) == set(PROFILE_LANDMARKS["top"])
    assert float(top["pronasale"][1]) == pytest.approx(truth[0]["pronasale"][2], abs=1.0)
    assert float(top["eurion_l"][0]) > 0 > float(top["eurion_r"][0])
    front = profile_landmarks(outlines[0]["front"], "front")
    assert float(front["vertex"][1]) == pytest.approx(truth[0]["vertex"][1], abs=1.0)


def test_return_alpha_and_errors(heads):
    _, outlines, _ = heads
    marks, points, alpha = profile_landmarks(outlines[0]["side"], return_alpha=True)
    assert points.shape[0] == alpha.shape[0]
    i = int(torch.cdist(marks["subnasale"][None], points).argmin())
    assert float(alpha[i]) < 0  # a concavity
    with pytest.raises(ParameterError, match="view"):
        profile_landmarks(outlines[0]["side"], "back")
    with pytest.raises(DegenerateInputError):
        profile_landmarks(_circle(100.0))  # no face on a circle
