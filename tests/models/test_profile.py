"""ProfileModel and JointProfileModel: building, marginals, alignment, files and ONNX."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchcranio
from torchcranio.building.profile import build_joint_profile_model, build_profile_model
from torchcranio.errors import ModelError, ParameterError, ShapeError
from torchcranio.models.profile import JointProfileModel, ProfileModel, place_in_planes
from torchcranio.profiles import profile_layout, resample_profile


def _blobs(n: int, points: int, seed: int, sx: float = 75.0, sy: float = 95.0) -> torch.Tensor:
    """Make n smooth closed outlines (ellipses with random low-order wobble), resampled by rays."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 2 * math.pi, 801, dtype=torch.float64)[:-1]
    out = []
    for _ in range(n):
        c = torch.randn(6, generator=g, dtype=torch.float64)
        r = 1 + 0.04 * c[0] * torch.cos(2 * t) + 0.03 * c[1] * torch.sin(3 * t)
        a, b = sx * (1 + 0.05 * c[2]), sy * (1 + 0.05 * c[3])
        outline = torch.stack([a * r * t.cos() + c[4], b * r * t.sin() + c[5]], 1)
        out.append(resample_profile(outline, None, n_points=points, view="top", density=1024))
    return torch.stack(out)


@pytest.fixture(scope="module")
def top_model():
    return build_profile_model(_blobs(30, 64, 0), view="top", align="gpa")


def test_build_and_decode(top_model):
    m = top_model
    assert isinstance(m, ProfileModel) and isinstance(m, torchcranio.LinearModel)
    assert m.dim == 2 and m.n_vertices == 64 and m.view_name == "top"
    assert m.landmarks == {"pronasale": 0}
    assert m(torch.zeros(3, 4)).shape == (3, 64, 2)
    np.testing.assert_allclose(m(torch.zeros(4)).numpy(), m.mean.detach().numpy(), atol=1e-6)
    assert m.metadata["n_samples"] == 30
    assert (m.stddev[:-1] >= m.stddev[1:]).all()


def test_align_profile_undoes_similarities(top_model):
    m = top_model
    p = m(torch.randn(1, m.n_components) * 0.5)[0].double()
    c, s = math.cos(0.3), math.sin(0.3)
    moved = 1.2 * p @ torch.tensor([[c, -s], [s, c]], dtype=torch.float64).T + 7.0
    back = m.align_profile(moved)
    np.testing.assert_allclose(back.numpy(), m.align_profile(p).numpy(), atol=1e-3)
    with pytest.raises(ShapeError, match="layout"):
        m.align_profile(p[:10])


def test_ecn_model_and_truncate():
    m = build_profile_model(_blobs(20, 64, 1), view="top", align="ecn", scale=False)
    assert m.align == "ecn" and set(m.ecn) == {"direction", "size"}
    k = m.truncate(3)
    assert isinstance(k, ProfileModel) and k.n_components == 3 and k.ecn == m.ecn


def test_raw_outline_lists_are_resampled():
    g = torch.Generator().manual_seed(3)
    raw = []
    for i in range(8):
        n = 500 + 37 * i
        t = torch.linspace(0, 2 * math.pi, n + 1, dtype=torch.float64)[:-1]
        a = 70 + 3 * torch.randn((), generator=g, dtype=torch.float64)
        raw.append(torch.stack([a * t.cos(), 90 * t.sin()], 1))
    m = build_profile_model(raw, view="front", layout=profile_layout("front", 48))
    assert m.n_vertices == 48


def test_native_round_trip_and_onnx(top_model, tmp_path):
    m = build_profile_model(_blobs(12, 64, 2), view="top", align="ecn")
    path = torchcranio.save(m, tmp_path / "top.safetensors")
    back = torchcranio.load(path)
    assert isinstance(back, ProfileModel)
    assert back.view_name == "top" and back.align == "ecn" and back.ecn == m.ecn
    assert back.layout == m.layout
    c = torch.randn(5, m.n_components)
    np.testing.assert_allclose(back(c).numpy(), m(c).numpy(), atol=1e-6)

    from torchcranio.export import OnnxModel, to_onnx

    onnx_path = to_onnx(top_model, tmp_path / "top.onnx")
    runner = OnnxModel(onnx_path)
    c = torch.randn(7, top_model.n_components)
    np.testing.assert_allclose(
        np.asarray(runner(c.numpy())), top_model(c).numpy(), rtol=1e-4, atol=1e-3
    )


@pytest.fixture(scope="module")
def joint_data():
    side = _blobs(25, 48, 4, sx=100.0, sy=90.0)
    top = _blobs(25, 40, 5)
    # Make the views correlate: the top outline's width follows the side outline's height.
    h = side[:, :, 1].amax(1) - side[:, :, 1].amin(1)
    top = top * torch.stack([h / h.mean(), torch.ones_like(h)], 1)[:, None, :]
    return side, top


def test_place_in_planes(joint_data):
    side, top = joint_data
    placed, slices = place_in_planes({"top": top, "side": side})
    assert placed.shape == (25, 88, 3)
    assert slices == {"side": slice(0, 48), "top": slice(48, 88)}
    # The side outline lies in a plane x = const through the top outline's centre, and back.
    x_side = placed[:, :48, 0]
    np.testing.assert_allclose(x_side.numpy(), top[:, :, 0].mean(1, keepdim=True).expand(-1, 48))
    np.testing.assert_allclose(placed[:, :48][..., [2, 1]].numpy(), side.numpy())
    np.testing.assert_allclose(placed[:, 48:][..., [0, 2]].numpy(), top.numpy())
    with pytest.raises(ParameterError, match="unknown"):
        place_in_planes({"back": top})


def test_joint_model_marginals(joint_data, tmp_path):
    side, top = joint_data
    joint = build_joint_profile_model({"side": side, "top": top}, scale=False)
    assert isinstance(joint, JointProfileModel)
    assert joint.views == ("side", "top") and joint.dim == 3 and joint.n_vertices == 88
    assert joint.landmarks["top.pronasale"] == 48
    # The marginal model's covariance is the joint covariance's block for that view.
    marginal = joint.view("top")
    assert isinstance(marginal, ProfileModel) and marginal.n_vertices == 40
    comps = joint.components.detach().double()[:, joint.slices["top"]][..., [0, 2]]
    sd = joint.stddev.detach().double()
    flat = comps.reshape(joint.n_components, -1)
    cov_joint = flat.T @ torch.diag(sd**2) @ flat
    mflat = marginal.components.detach().double().reshape(marginal.n_components, -1)
    cov_marg = mflat.T @ torch.diag(marginal.stddev.detach().double() ** 2) @ mflat
    np.testing.assert_allclose(
        cov_marg.numpy(), cov_joint.numpy(), atol=1e-6 * cov_joint.abs().max().item()
    )
    out = joint.split(joint(torch.zeros(2, 3)))
    assert out["side"].shape == (2, 48, 2) and out["top"].shape == (2, 40, 2)
    # Native round trip.
    back = torchcranio.load(torchcranio.save(joint, tmp_path / "joint.safetensors"))
    assert isinstance(back, JointProfileModel) and back.views == joint.views
    c = torch.randn(3, joint.n_components)
    np.testing.assert_allclose(back(c).numpy(), joint(c).numpy(), atol=1e-5)
    assert joint.truncate(4).n_components == 4


def test_model_errors():
    with pytest.raises(ModelError, match="\\(N, 2\\)"):
        ProfileModel(torch.zeros(64, 3), torch.zeros(1, 64, 3), torch.ones(1), view="top")
    with pytest.raises(ParameterError, match="view"):
        ProfileModel(torch.zeros(64, 2), torch.zeros(1, 64, 2), torch.ones(1), view="back")
    with pytest.raises(ModelError, match="ecn"):
        ProfileModel(torch.zeros(64, 2), torch.zeros(1, 64, 2), torch.ones(1), "top", align="ecn")
    with pytest.raises(ParameterError, match="align"):
        build_profile_model(_blobs(4, 64, 0), view="top", align="icp")
    with pytest.raises(ShapeError):
        build_profile_model(torch.zeros(1, 64, 2), view="top")
