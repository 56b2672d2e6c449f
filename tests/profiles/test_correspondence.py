"""TPS and CPD correspondence of a template profile to subjects' outlines."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.profiles import (
    cpd_correspondence,
    profile_layout,
    resample_profile,
    tps_correspondence,
)


@pytest.fixture(scope="module")
def subject(heads):
    _, outlines, _ = heads
    lay = profile_layout("side", 120)
    subs = torch.stack([resample_profile(o["side"], None, layout=lay) for o in outlines[:5]])
    template = subs[1:].mean(0)
    return outlines[0]["side"], subs[0], template, lay


def _gap(points: np.ndarray, outline: np.ndarray) -> np.ndarray:
    return np.min(np.linalg.norm(points[:, None] - outline[None], axis=-1), axis=1)


def test_tps_of_the_subject_itself_is_its_subdivision(subject):
    outline, sub, _, lay = subject
    out = tps_correspondence(outline, sub, lay)
    # The template is the subject's own subdivision: the warp is the identity up to snapping.
    assert float((out - sub).norm(dim=1).max()) < 0.3


def test_tps_and_cpd_land_on_the_outline_in_order(subject):
    outline, sub, template, lay = subject
    raw = outline.numpy()
    for fn in (tps_correspondence, cpd_correspondence):
        out = fn(outline, template, lay)
        assert out.shape == (120, 2)
        assert _gap(out.numpy(), raw).max() < 0.3, fn.__name__
        # The landmarks stay near the subject's own (subdivision) landmarks.
        for i in lay.landmarks.values():
            assert float((out[i] - sub[i]).norm()) < 3.0, (fn.__name__, i)
        # Mostly the same points as subdivision, but not identical (a different method).
        d = (out - sub).norm(dim=1)
        assert float(d.median()) < 8.0, fn.__name__
