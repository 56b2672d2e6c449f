"""Clinical distances on synthetic scaphocephaly and the PNG overlays."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.building.profile import build_joint_profile_model, build_profile_model
from torchcranio.errors import ParameterError
from torchcranio.profiles import (
    extract_profiles,
    plot_profile_overlay,
    profile_distance,
    profile_layout,
    resample_profile,
)
from torchcranio.synthetic import population, scaphocephaly

VIEWS = ("side", "top")


def _outlines(pop):
    return [
        extract_profiles(pop.vertices[i], pop.triangles, pop.template.landmarks, views=VIEWS)
        for i in range(len(pop))
    ]


@pytest.fixture(scope="module")
def clinic():
    # Reference children of the patients' ages, the patients before and after correction, and
    # unseen controls; models truncated to 15 components (a norm, not a fit of every detail).
    ref = _outlines(
        population(30, seed=21, resolution=24, age_range=(1.0, 4.0), child_fraction=1.0)
    )
    lays = {v: profile_layout(v, 100) for v in VIEWS}
    profiles = {
        v: torch.stack([resample_profile(o[v], None, layout=lays[v]) for o in ref]) for v in VIEWS
    }
    models = {v: build_profile_model(profiles[v], view=v, n_components=15) for v in VIEWS}
    joint = build_joint_profile_model(profiles, n_components=15)
    pair = scaphocephaly(4, seed=5, resolution=24)
    controls = _outlines(
        population(4, seed=77, resolution=24, age_range=(1.0, 4.0), child_fraction=1.0)
    )
    return models, joint, _outlines(pair.pre), _outlines(pair.post), controls


def test_scaphocephaly_is_far_from_the_norm_and_correction_brings_it_closer(clinic):
    models, joint, pre, post, controls = clinic
    side = models["side"]
    d_ctrl = [profile_distance(side, o["side"]).sd for o in controls]
    d_pre = [profile_distance(side, o["side"]).sd for o in pre]
    d_post = [profile_distance(side, o["side"]).sd for o in post]
    assert min(d_pre) > max(d_ctrl), (d_pre, d_ctrl)
    assert np.median(d_pre) > 2.0 * np.median(d_ctrl), (d_pre, d_ctrl)
    assert all(b < a for a, b in zip(d_pre, d_post))
    assert np.median(d_post) < 0.6 * np.median(d_pre)
    # The joint model sees it too, per view and over both views together.
    j_pre = [profile_distance(joint, o)["joint"].sd for o in pre]
    j_ctrl = [profile_distance(joint, o)["joint"].sd for o in controls]
    assert min(j_pre) > max(j_ctrl) and np.median(j_pre) > 2.0 * np.median(j_ctrl)


def test_distance_of_the_mean_is_zero_and_keys(clinic):
    models, joint, pre, _, _ = clinic
    side = models["side"]
    d = profile_distance(side, side.mean)
    assert d.sd < 1e-4 and d.residual < 1e-4
    out = profile_distance(joint, pre[0])
    assert set(out) == {"side", "top", "joint"}
    assert out["joint"].aligned.shape == (200, 3)
    assert out["side"].coefficients.shape == (joint.view("side").n_components,)
    with pytest.raises(ParameterError, match="mapping"):
        profile_distance(joint, pre[0]["side"])
    # Fewer modes: a shorter coefficient vector and a distance no larger than with all of them.
    full = profile_distance(side, pre[0]["side"])
    few = profile_distance(side, pre[0]["side"], n_components=3)
    assert few.coefficients.shape == (3,) and few.sd <= full.sd + 1e-6
    assert profile_distance(joint, pre[0], n_components=2)["joint"].coefficients.shape == (2,)
    with pytest.raises(ParameterError, match="n_components"):
        profile_distance(side, pre[0]["side"], n_components=0)


def test_overlay_png(clinic, tmp_path):
    models, _, pre, post, _ = clinic
    path = tmp_path / "overlay.png"
    fig = plot_profile_overlay(
        models["side"], {"pre-op": pre[0]["side"], "post-op": post[0]["side"]}, path
    )
    assert path.stat().st_size > 10_000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert any(label.startswith("pre-op:") and label.endswith("SD") for label in labels)
    band = models["side"].normal_stddev()
    assert band.shape == (100,) and bool((band > 0).all())
    with pytest.raises(ParameterError, match="folder"):
        plot_profile_overlay(models["side"], None, tmp_path / "missing" / "x.png")


def test_distance_comes_with_its_chi_percentile(clinic):
    import scipy.stats

    models, joint, pre, _, controls = clinic
    side = models["side"]
    for outline in [o["side"] for o in controls + pre]:
        for k in (None, 2):
            d = profile_distance(side, outline, n_components=k)
            assert d.n_components == (k or side.n_components)
            want = 100 * scipy.stats.chi.cdf(d.sd, d.n_components)
            assert d.percentile == pytest.approx(want, abs=1e-6)
            assert d.p_value == pytest.approx(1 - want / 100, abs=1e-6)
    j = profile_distance(joint, pre[0])["joint"]
    assert j.percentile == pytest.approx(100 * scipy.stats.chi.cdf(j.sd, j.n_components), abs=1e-6)
