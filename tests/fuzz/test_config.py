"""Fuzzing the pipeline configuration.

Every key of every section set to random JSON values, unknown keys, sections replaced by other
types, overrides, and random YAML text. load_config must return a checked configuration or raise a
typed error naming ``config.<key>`` (or the file); never another exception.
"""

from __future__ import annotations

import copy

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz._harness import outcome
from torchcranio.pipeline.config import DEFAULTS, load_config

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-5, 10**6)
    | st.floats(allow_nan=True)
    | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)
KEYS = [(k, None) for k in DEFAULTS] + [
    (section, key)
    for section, value in DEFAULTS.items()
    if isinstance(value, dict)
    for key in value
]
OPTIONS = ["beta", "lam", "w", "max_points", "low_rank", "seed", "adapt", "parts", "trim",
           "project_onto", "max_loops", "icpd_tol", "lb_stiffness", "speed"]  # fmt: skip
NAMES = ["config", "overrides"]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> dict:
    folder = tmp_path_factory.mktemp("fuzz-config")
    scans = folder / "scans"
    scans.mkdir()
    for name in ("a.ply", "b.obj"):
        (scans / name).write_text("")  # load_config lists the scans; it does not read them
    return {"scans": str(scans), "output": str(folder / "out"), "template": {"synthetic": 8}}


@given(st.lists(st.tuples(st.sampled_from(KEYS), json_values), max_size=4))
def test_random_values(base, edits):
    cfg = copy.deepcopy(base)
    for (section, key), value in edits:
        if key is None:
            cfg[section] = value
        elif isinstance(cfg.get(section), dict) or section not in cfg:
            cfg.setdefault(section, {})[key] = value
    outcome("load_config", NAMES, load_config, cfg)


@given(st.dictionaries(st.sampled_from(OPTIONS), json_values, max_size=3), json_values)
def test_registration_options_and_overrides(base, options, override):
    cfg = {**base, "registration": {"method": "cpd_lb", "options": options}}
    outcome("load_config", NAMES, load_config, cfg)
    outcome("load_config", NAMES, load_config, base, execution=override)


@given(st.text(max_size=200))
def test_yaml_text(base, tmp_path_factory, text):
    path = tmp_path_factory.getbasetemp() / "fuzz.yaml"
    path.write_text(text, encoding="utf-8")
    outcome("load_config", [*NAMES, str(path)], load_config, path)
