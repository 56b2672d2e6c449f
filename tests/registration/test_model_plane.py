"""The shape model's point-to-plane fit and the fine stage's model start (``model_prior``)."""

from __future__ import annotations

import math

import pytest
import torch

from torchcranio.building.build import build_model
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.metrics.correspondence import true_correspondence_error
from torchcranio.registration import register
from torchcranio.registration.model_plane import model_plane_fit
from torchcranio.synthetic import population
from torchcranio.synthetic.scan import scan as make_scan
from torchcranio.synthetic.template import LANDMARK_NAMES


@pytest.fixture(scope="module")
def model():
    train = population(40, seed=61, resolution=8)
    return build_model(train.vertices.double(), train.template.triangles, n_components=20,
                       landmarks=train.template.landmarks, dtype=torch.float64)  # fmt: skip


def _turn(angle_deg: float) -> torch.Tensor:
    a = math.radians(angle_deg)
    return torch.tensor(
        [[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]],
        dtype=torch.float64,
    )


def test_an_instance_of_the_model_is_recovered_with_its_pose(model):
    # The scan is the model's own instance, turned and shifted: the fit must find the shape,
    # its coefficients and the pose (the prior's pull vanishes as the pair variance does).
    coeffs = torch.zeros(model.n_components, dtype=torch.float64)
    coeffs[:7] = torch.tensor([1.2, -0.8, 0.5, 0.0, -0.3, 0.0, 0.2])
    R, t = _turn(6.0), torch.tensor([4.0, -3.0, 2.0], dtype=torch.float64)
    target = model(coeffs[None])[0] @ R.T + t
    names = list(model.landmarks)[:8]
    ids = torch.tensor([model.landmarks[n] for n in names])
    start = model.mean.reshape(-1, 3) @ _turn(2.0).T + t + 1.0
    fit = model_plane_fit(model, start, target, model.triangles, ids, target[ids],
                          noise=1e-6, landmark_noise=1e-6, iterations=12)  # fmt: skip
    assert float((fit.vertices - target).norm(dim=1).max()) < 1e-3
    assert torch.allclose(fit.coefficients, coeffs, atol=1e-3)
    assert torch.allclose(fit.rotation, R, atol=1e-6)
    assert torch.allclose(fit.translation, t, atol=1e-3)
    assert fit.residual < 1e-3


def test_the_prior_shrinks_the_coefficients_as_the_pair_variance_grows(model):
    coeffs = torch.zeros(1, model.n_components, dtype=torch.float64)
    coeffs[0, :2] = torch.tensor([1.5, -1.0])
    target = model(coeffs)[0]
    tri = model.triangles
    norms = [
        float(model_plane_fit(model, target, target, tri, noise=v).coefficients.norm())
        for v in (1e-4, 1e2, 1e4)
    ]
    assert norms[0] == pytest.approx(float(coeffs.norm()), rel=1e-2)
    assert norms[0] > norms[1] > norms[2]


def test_every_vertex_observed_is_the_same_as_no_mask(model):
    target = model(torch.ones(1, model.n_components, dtype=torch.float64))[0]
    a = model_plane_fit(model, model.mean.reshape(-1, 3), target, model.triangles)
    b = model_plane_fit(model, model.mean.reshape(-1, 3), target, model.triangles,
                        observed=torch.ones(target.shape[0], dtype=torch.bool))  # fmt: skip
    assert torch.equal(a.vertices, b.vertices)


def test_bad_inputs_get_clear_errors(model):
    v = model.mean.reshape(-1, 3)
    with pytest.raises(ShapeError, match="start"):
        model_plane_fit(model, v[:-1], v, model.triangles)
    with pytest.raises(ParameterError, match="noise"):
        model_plane_fit(model, v, v, model.triangles, noise=0.0)
    with pytest.raises(ParameterError, match="iterations"):
        model_plane_fit(model, v, v, model.triangles, iterations=0)
    shapes = v[None].repeat(3, 1, 1) + torch.randn(3, v.shape[0], 3, dtype=torch.float64)
    bare = build_model(shapes, n_components=2)
    with pytest.raises(ParameterError, match="triangles"):
        model_plane_fit(bare, v, v, model.triangles)


def test_register_checks_the_model_prior_before_any_work(model):
    pop = population(1, seed=62, resolution=8)
    sc = make_scan(pop.vertices[0], seed=0, template=pop.template, atlas_size=0)
    with pytest.raises(ParameterError, match="model_prior needs model="):
        register(pop.template, sc, fine={"model_prior": True})
    with pytest.raises(ParameterError, match="choose one"):
        register(pop.template, sc, model=model, fine={"model_prior": True, "gp_prior": True})
    with pytest.raises(ParameterError, match="model_noise"):
        register(pop.template, sc, model=model, fine={"model_prior": True, "model_noise": -1})


def test_the_model_start_holds_the_cranium_and_neck_where_the_default_slides(model):
    # Fresh subjects (not the model's training seeds), 12 face landmarks given, as in
    # benchmarks/registration_accuracy.py: the fit of a model in true correspondence (built
    # from 40 other subjects' true vertices) places the smooth parts.
    given = LANDMARK_NAMES[:12]
    errors = {"default": [], "model": []}
    for seed in (63, 64, 65):
        pop = population(1, seed=seed, resolution=8)
        tpl = pop.template
        sc = make_scan(pop.vertices[0], seed=0, template=tpl, atlas_size=0)
        ids = torch.tensor([tpl.landmarks[n] for n in given])
        lm = torch.stack([sc.landmarks[n] for n in given])
        for case, kw in (("default", {}), ("model", {"model": model,
                                                     "fine": {"model_prior": True}})):  # fmt: skip
            res = register(tpl, sc, ids, lm, method="cpd_lb", **kw)
            e = true_correspondence_error(res.vertices, tpl.triangles, sc.vertices,
                                          sc.source_triangle, sc.source_barycentric)  # fmt: skip
            errors[case].append(float(e.median()))
            if case == "model":
                assert "model_plane" in res.stages
                assert res.qc["passed"], res.qc["failures"]
                assert res.qc["landmark_error"] < 1.0
    # Measured: default 1.09 / 1.14 / 1.43 mm, model start 0.60 / 0.53 / 0.52 mm.
    assert max(errors["model"]) < 0.7
    for ours, default in zip(errors["model"], errors["default"]):
        assert ours < 0.65 * default
