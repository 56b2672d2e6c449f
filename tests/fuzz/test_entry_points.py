"""Fuzzing the public entry points with arrays of random shapes, dtypes and values.

Degenerate sets, extreme scales, NaN where it is not allowed: LinearModel (construction, decoding,
projection), build_model, CPD (rigid, affine, non-rigid), register, the landmark fits and OnnxModel.
Every outcome is a result without NaN or a typed error naming an argument.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.fuzz._harness import outcome
from torchcranio import LinearModel, build_model, fit_landmarks_2d, fit_landmarks_3d
from torchcranio.registration import cpd, register

_KINDS = ["normal", "zeros", "same", "line", "huge", "tiny", "offset", "int", "nan", "complex"]


@st.composite
def arrays(draw, shape: tuple[int, ...], kinds=tuple(_KINDS)):
    """A (possibly degenerate) float64 array of ``shape`` and the kind it was drawn as."""
    # Valid data half the time, so that results (and their finiteness) are tested as well.
    kind = draw(st.sampled_from(kinds)) if draw(st.booleans()) else "normal"
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    x = rng.normal(size=shape)
    if kind == "zeros":
        x = np.zeros(shape)
    elif kind == "same" and len(shape) >= 2:
        x = np.broadcast_to(x[..., :1, :], shape).copy()
    elif kind == "line" and len(shape) >= 2:
        x = rng.normal(size=(*shape[:-1], 1)) * np.arange(1, shape[-1] + 1)
    elif kind == "huge":
        x = x * 1e8
    elif kind == "tiny":
        x = x * 1e-8
    elif kind == "offset":
        x = x + 1e6
    elif kind == "int":
        x = np.round(x * 10).astype(np.int64)
    elif kind == "nan" and x.size:
        x.flat[draw(st.integers(0, x.size - 1))] = np.nan
    elif kind == "complex":
        x = x + 1j * x
    return x, kind


def _finite(kind: str) -> bool:
    return kind not in ("nan", "complex")


small = st.integers(0, 6)


# -- LinearModel ----------------------------------------------------------------------------------
@st.composite
def model_args(draw):
    n, d = draw(st.integers(1, 6)), draw(st.sampled_from([2, 3]))
    k = draw(st.integers(1, 6) | small)
    mean, k1 = draw(arrays((n, d)))
    comps, k2 = draw(arrays((k, n, d)))
    sd, k3 = draw(arrays((k,), ("normal", "zeros", "nan", "int")))
    negative = draw(st.integers(0, 4)) == 0  # standard deviations ≥ 0 but sometimes not
    sd = sd if negative or sd.dtype.kind not in "fi" else np.abs(sd)
    kw = {}
    if draw(st.booleans()):
        kw["triangles"] = draw(
            st.lists(st.lists(st.integers(0, n - 1), min_size=3, max_size=3), max_size=3)
            | st.lists(st.lists(st.integers(-2, n + 1), min_size=2, max_size=4), max_size=3)
        )
    if draw(st.booleans()):
        kw["landmarks"] = draw(
            st.dictionaries(
                st.text(max_size=3), st.integers(-1, n) | st.text(max_size=2), max_size=3
            )
            | st.lists(st.integers(), max_size=2)
        )
    if draw(st.booleans()):
        w = draw(arrays((n,), ("normal", "zeros", "nan")))[0]
        kw["weights"] = np.abs(w) + 0.1 if draw(st.booleans()) else w
    return (mean, comps, sd), kw, all(_finite(x) for x in (k1, k2, k3))


MODEL_NAMES = ["mean", "components", "stddev", "triangles", "landmarks", "weights", "dtype"]


@given(model_args(), st.integers(0, 4), st.integers(0, 3))
def test_linear_model(args, batch, width):
    (mean, comps, sd), kw, finite = args
    model = outcome("LinearModel", MODEL_NAMES, LinearModel, mean, comps, sd, **kw)
    if model is None:
        return
    rng = np.random.default_rng(batch)
    coeffs = rng.normal(size=(batch, width)) if batch else rng.normal(size=width)
    outcome("LinearModel.forward", ["coeffs"], model, torch.from_numpy(coeffs))
    pts = model.mean.detach().numpy() + rng.normal(size=model.mean.shape)
    outcome("LinearModel.project", ["points", "vertex_ids", "weights", "prior"], model.project, pts)


# -- build_model ----------------------------------------------------------------------------------
@given(st.integers(0, 5), st.integers(1, 8), st.data(), st.booleans())
def test_build_model(s, n, data, weighted):
    x, kind = data.draw(arrays((s, n, 3)))
    tri = np.array([[0, 1, 2]]) if n >= 3 else np.zeros((0, 3), dtype=np.int64)
    outcome(
        "build_model",
        ["meshes", "triangles", "weighted", "weights", "data"],
        build_model,
        x,
        triangles=tri,
        weighted=weighted,
        finite_input=_finite(kind),
    )


# -- CPD ------------------------------------------------------------------------------------------
CPD_NAMES = ["source", "target", "w", "beta", "lam", "low_rank", "max_iter", "tol", "points"]


@given(
    st.sampled_from(["rigid", "affine", "nonrigid"]),
    st.integers(0, 40),
    st.integers(0, 40),
    st.sampled_from([2, 3]),
    st.data(),
)
def test_cpd(method, m, n, d, data):
    y, ky = data.draw(arrays((m, d)))
    x, kx = data.draw(arrays((n, d)))
    kw = data.draw(
        st.fixed_dictionaries(
            {},
            optional={
                "w": st.sampled_from([0.0, 0.1, 0.5, 0.99, 1.0, -0.1]),
                "max_iter": st.sampled_from([0, 1, 20, 50, -1]),
            },
        )
    )
    if method == "nonrigid":
        kw.update(
            data.draw(
                st.fixed_dictionaries(
                    {},
                    optional={
                        "beta": st.sampled_from([2.0, 0.5, 1e-6, 1e3, 0.0, -1.0]),
                        "lam": st.sampled_from([2.0, 0.1, 1e6, 0.0]),
                        "low_rank": st.sampled_from([None, None, 1, 5, 100]),
                    },
                )
            )
        )
    fn = getattr(cpd, method)
    outcome(f"cpd.{method}", CPD_NAMES, fn, y, x, finite_input=_finite(ky) and _finite(kx), **kw)


# -- register ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def template():
    from torchcranio.synthetic import head_template

    return head_template(6)


REGISTER_NAMES = ["scan", "template", "landmarks", "method", "max_points"]


@settings(max_examples=max(3, settings().max_examples // 4))
@given(st.integers(0, 400), st.data())
def test_register_point_clouds(template, n, data):
    # Random clouds: most are refused up front (too few points, flat, degenerate landmarks);
    # the others must register to a finite result.
    pts, kind = data.draw(arrays((n, 3), ("normal", "same", "line", "huge", "tiny", "nan")))
    pts = pts * 60.0
    outcome(
        "register",
        REGISTER_NAMES,
        register,
        template,
        pts,
        method="cpd_lb",
        max_points=200,
        finite_input=_finite(kind),
    )


@settings(max_examples=max(3, settings().max_examples // 4))
@given(st.data())
def test_register_landmarks(template, data):
    from torchcranio.synthetic import population, scan

    pop = population(1, seed=2, resolution=6)
    s = scan(pop.vertices[0], seed=3, density=8)
    names = [n for n in template.landmarks if n in s.landmarks]
    given_names = data.draw(st.lists(st.sampled_from(names), unique=True, max_size=len(names)))
    pos, kind = data.draw(
        arrays((len(given_names), 3), ("normal", "same", "line", "offset", "nan"))
    )
    scan_lms = {nm: torch.from_numpy(pos[i] * 50) for i, nm in enumerate(given_names)}
    tpl_lms = {nm: template.landmarks[nm] for nm in names}
    outcome(
        "register",
        REGISTER_NAMES + ["scan_landmarks", "template_landmarks"],
        register,
        template,
        s,
        tpl_lms,
        scan_lms,
        method="cpd_lb",
        max_points=200,
        finite_input=_finite(kind),
    )


# -- landmark fits --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fit_model():
    from tests.fitting.conftest import random_model

    return random_model(n=60, k=4)


FIT_NAMES = ["landmarks", "points", "vertex_ids", "weights", "n_components", "prior", "model"]


@given(st.sampled_from([2, 3]), st.integers(0, 3), st.integers(0, 12), st.data())
def test_landmark_fits(fit_model, dim, batch, n_lm, data):
    shape = (batch, n_lm, dim) if batch else (n_lm, dim)
    x, kind = data.draw(arrays(shape, ("normal", "same", "line", "huge", "tiny", "offset", "nan")))
    valid = st.lists(st.integers(0, 59), min_size=n_lm, max_size=n_lm, unique=True)
    ids = data.draw(valid | st.lists(st.integers(-1, 60), min_size=n_lm, max_size=n_lm))
    prior = data.draw(st.sampled_from([1.0, 1.0, 10.0, 0.0, -1.0, 1e12]))
    fit = fit_landmarks_2d if dim == 2 else fit_landmarks_3d
    outcome(
        f"fit_landmarks_{dim}d",
        FIT_NAMES,
        fit,
        fit_model,
        x * 100,
        ids,
        prior=prior,
        finite_input=_finite(kind),
    )


# -- OnnxModel ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def onnx_model(tmp_path_factory):
    from torchcranio.export.onnx import OnnxModel, to_onnx

    m = LinearModel(torch.zeros(4, 3), torch.eye(12)[:2].reshape(2, 4, 3), torch.tensor([2.0, 1]))
    return OnnxModel(to_onnx(m, tmp_path_factory.mktemp("fuzz-onnx") / "m.onnx"))


_ONNX_INPUTS = st.one_of(
    st.text(max_size=4),
    st.none(),
    st.lists(st.floats(allow_nan=False, allow_infinity=False, width=32), max_size=4),
    st.lists(st.lists(st.floats(-1e3, 1e3), max_size=3), max_size=3),
    st.builds(lambda s: np.zeros(s), st.lists(st.integers(0, 3), max_size=3)),
    st.builds(
        lambda s: torch.ones(s, dtype=torch.float64), st.lists(st.integers(0, 3), max_size=3)
    ),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
)


@given(
    st.lists(_ONNX_INPUTS, max_size=2),
    st.dictionaries(st.sampled_from(["coeffs", "x"]), _ONNX_INPUTS, max_size=1),
)
def test_onnx_model(onnx_model, args, kwargs):
    outcome("OnnxModel", ["coeffs", "input", "x"], onnx_model, *args, **kwargs)
