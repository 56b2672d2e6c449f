"""No module of the library is longer than 600 lines: one concept per module.

A module that grows past the limit is split where its concepts part (the old module re-exports
what moved), not given an exception here.
"""

from __future__ import annotations

from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchcranio"
MAX_LINES = 600


def test_the_package_has_modules_to_measure():
    assert len(list(PACKAGE.rglob("*.py"))) > 50


def test_no_library_module_is_over_600_lines():
    long = {
        str(path.relative_to(PACKAGE.parent)): n
        for path in sorted(PACKAGE.rglob("*.py"))
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert long == {}, f"modules over {MAX_LINES} lines: {long}"
