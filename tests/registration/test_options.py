"""register()'s method options as types.

The dataclasses, the old flat keywords (deprecated, same results), their checks, and the pipeline
configuration that maps onto them.
"""

from __future__ import annotations

import dataclasses
import inspect
import warnings

import pytest
import torch

import torchcranio
from torchcranio.errors import ParameterError, TorchcranioError
from torchcranio.pipeline.config import load_config, registration_options
from torchcranio.registration import CPDLB, ICPD, SACPDLB, cpd, icpd, register, sacpd
from torchcranio.registration.options import method_options, resolve_method, split_options


@pytest.fixture(scope="module")
def small():
    from torchcranio.synthetic import head_template
    from torchcranio.synthetic.scan import scan

    tpl = head_template(6)
    sc = scan(tpl.vertices * 1.03, seed=4, template=tpl)
    return tpl, sc


def _quiet(fn, *args, **kwargs):
    """Call fn and fail on any DeprecationWarning."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        return fn(*args, **kwargs)


@pytest.mark.parametrize(
    ("flat", "typed"),
    [
        (
            {"method": "cpd_lb", "cpd_nonrigid": False, "w": 0.05, "max_points": 200},
            CPDLB(nonrigid=False, w=0.05, max_points=200),
        ),
        (
            {"method": "icpd", "max_loops": 1, "adapt": False, "icpd_tol": 0.01, "max_points": 200},
            ICPD(max_iter=1, adapt=None, tol=0.01, max_points=200),
        ),
    ],
)
def test_old_and_new_call_forms_give_identical_results(small, flat, typed):
    tpl, sc = small
    with pytest.warns(DeprecationWarning, match=type(typed).__name__):
        old = register(tpl, sc, **flat)
    new = _quiet(register, tpl, sc, method=typed)
    assert old.method == new.method == typed.name
    # Both forms resolve to the same options; the results then agree to the reproducibility of a
    # registration (threaded reductions in the fine stage may differ in the last bits).
    with pytest.warns(DeprecationWarning):
        flat_opts = resolve_method(flat["method"], {k: v for k, v in flat.items() if k != "method"})
    assert flat_opts == typed
    torch.testing.assert_close(old.vertices, new.vertices, rtol=0, atol=1e-8)
    assert old.qc["nearest_point_error"] == pytest.approx(new.qc["nearest_point_error"], rel=1e-9)


def test_a_method_name_alone_is_its_defaults_without_warning():
    for cls in (ICPD, CPDLB, SACPDLB):
        assert _quiet(resolve_method, cls.name, {}) == cls()


def test_the_warning_names_the_dataclass_and_its_fields():
    with pytest.warns(DeprecationWarning, match=r"ICPD\(max_iter=\.\.\., tol=\.\.\.\)"):
        opts = resolve_method("icpd", {"max_loops": 3, "icpd_tol": 0.01})
    assert opts == ICPD(max_iter=3, tol=0.01)
    # Keywords of another method are left out, as register() always did.
    with pytest.warns(DeprecationWarning):
        assert resolve_method("cpd_lb", {"trim": 2.0, "max_loops": 4}) == CPDLB()
    assert resolve_method(SACPDLB(w=0.2), {}) == SACPDLB(w=0.2)


def test_entry_errors(small):
    tpl, sc = small
    with pytest.raises(TypeError, match="unexpected keyword argument 'speed'"):
        register(tpl, sc, speed=2)
    with pytest.raises(ParameterError, match="not also as keywords"):
        register(tpl, sc, method=ICPD(), beta=1.0)
    with pytest.raises(ParameterError, match="method"):
        register(tpl, sc, method="nicp")
    with pytest.raises(ParameterError, match="gp_fit"):
        method_options("cpd_lb", gp_fit=True)
    with pytest.raises(ParameterError, match="unknown option"):
        method_options("icpd", speed=1)


@pytest.mark.parametrize(
    ("cls", "bad", "match"),
    [
        (ICPD, {"beta": 0.0}, r"ICPD\.beta"),
        (ICPD, {"lam": -1.0}, r"ICPD\.lam"),
        (ICPD, {"w": 1.0}, r"ICPD\.w"),
        (ICPD, {"max_iter": 0}, r"ICPD\.max_iter"),
        (ICPD, {"tol": float("nan")}, r"ICPD\.tol"),
        (ICPD, {"adapt": "gpmm"}, r"ICPD\.adapt"),
        (ICPD, {"parts": {"nose": "pronasale"}}, r"ICPD\.parts"),
        (ICPD, {"adapt_stiffness": 0}, r"ICPD\.adapt_stiffness"),
        (ICPD, {"gp_fit": "yes"}, r"ICPD\.gp_fit"),
        (ICPD, {"warm_start": 1}, r"ICPD\.warm_start"),
        (CPDLB, {"max_points": 5}, r"CPDLB\.max_points"),
        (CPDLB, {"nonrigid": 1}, r"CPDLB\.nonrigid"),
        (CPDLB, {"seed": -1}, r"CPDLB\.seed"),
        (SACPDLB, {"trim": 1.0}, r"SACPDLB\.trim"),
        (ICPD, {"trim": 0.5}, r"ICPD\.trim"),
        (ICPD, {"tol": 1.0}, r"ICPD\.tol"),
        (SACPDLB, {"low_rank": 0}, r"SACPDLB\.low_rank"),
    ],
)
def test_bad_values_raise_typed_errors(cls, bad, match):
    with pytest.raises(ParameterError, match=match):
        cls(**bad)
    with pytest.raises(TorchcranioError):  # also when changed later
        cls().replace(**bad)


def test_options_are_frozen_hashable_and_canonical():
    opts = ICPD(adapt=True, parts={"nose": ["pronasale", "subnasale"]})
    assert opts.adapt == "lb" and opts.parts == (("nose", ("pronasale", "subnasale")),)
    assert hash(opts) == hash(ICPD(adapt="lb", parts={"nose": ("pronasale", "subnasale")}))
    with pytest.raises(dataclasses.FrozenInstanceError):
        opts.beta = 1.0  # type: ignore[misc]
    assert torchcranio.ICPD is ICPD and torchcranio.CPDLB is CPDLB


def test_lam_defaults_differ_on_purpose():
    # register()'s methods: lam 3 (chosen on the synthetic population before the LB projection);
    # the stand-alone functions: lam 2, the value of the peer they are tested against (pycpd).
    assert ICPD().lam == CPDLB().lam == SACPDLB().lam == 3.0
    for fn in (cpd.nonrigid, icpd, sacpd):
        assert inspect.signature(fn).parameters["lam"].default == 2.0
    assert ICPD().beta == CPDLB().beta == SACPDLB().beta == 2.0


def test_warm_start_is_on_in_register_and_off_stand_alone(small):
    # register(): the loops after the first refine (measured as fast and as accurate, see
    # ICPD's docstring); the stand-alone icpd() keeps Algorithm 1's full CPD every loop.
    assert ICPD().warm_start is True
    assert inspect.signature(icpd).parameters["warm_start"].default is False
    tpl, sc = small
    opts = ICPD(max_iter=3, tol=0.0, max_points=200, adapt=None)
    warm = _quiet(register, tpl, sc, method=opts, fine=False)
    cold = _quiet(register, tpl, sc, method=opts.replace(warm_start=False), fine=False)
    assert warm.qc["loops"] == cold.qc["loops"] == 3.0
    assert not torch.allclose(warm.stages["deformed"], cold.stages["deformed"], atol=1e-6)


def test_config_maps_onto_the_dataclasses(tmp_path):
    base = {"scans": [str(tmp_path / "a.ply")], "output": str(tmp_path / "out")}
    cfg = load_config(
        {
            **base,
            "registration": {
                "method": "icpd",
                "options": {"max_loops": 5, "beta": 1.5, "fill": None, "cpd_nonrigid": False},
            },
        }
    )
    assert cfg.registration_method == ICPD(max_iter=5, beta=1.5)
    method, stage = registration_options(cfg.registration)
    assert method == cfg.registration_method and stage == {"fill": None}
    # The dataclass field names are accepted too.
    cfg = load_config(
        {**base, "registration": {"method": "cpd_lb", "options": {"nonrigid": False}}}
    )
    assert cfg.registration_method == CPDLB(nonrigid=False)
    assert load_config(base).registration_method == CPDLB()
    with pytest.raises(ParameterError, match=r"config\.registration\.options.*ICPD\.max_iter"):
        load_config({**base, "registration": {"method": "icpd", "options": {"max_iter": 0}}})
    with pytest.raises(ParameterError, match=r"config\.registration\.options.*gp_fit"):
        load_config({**base, "registration": {"method": "cpd_lb", "options": {"gp_fit": True}}})
    assert split_options("sacpd_lb", {"trim": None, "units": "mm"}) == (
        SACPDLB(trim=None),
        {"units": "mm"},
    )
