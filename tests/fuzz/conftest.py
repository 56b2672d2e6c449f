"""Hypothesis profiles of the fuzz suite.

``ci`` (default): a few cases per target, derandomised (the same cases every run), well under a
minute for the whole suite. ``long``: many cases per target, random; run it with
``python tests/fuzz/run_long.py``, which reports the counts per target.
Select with ``TORCHCRANIO_FUZZ_PROFILE=long``.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

from tests.fuzz import _harness

_COMMON = {
    "deadline": None,  # the harness enforces its own per-case limit
    "database": None,  # nothing written into the working tree
    "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large],
}
settings.register_profile("ci", max_examples=12, derandomize=True, **_COMMON)
settings.register_profile(
    "long", max_examples=int(os.environ.get("TORCHCRANIO_FUZZ_EXAMPLES", "300")), **_COMMON
)
settings.load_profile(os.environ.get("TORCHCRANIO_FUZZ_PROFILE", "ci"))


def pytest_sessionfinish(session, exitstatus) -> None:
    path = os.environ.get("TORCHCRANIO_FUZZ_COUNTS")
    if path:
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        _harness.dump_counts(f"{path}.{worker}.json")
