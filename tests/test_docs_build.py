"""The API reference (``docs/api``: Sphinx, autodoc, napoleon) builds with warnings as errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "docs" / "api"


@pytest.mark.slow
def test_api_reference_builds_without_warnings(tmp_path):
    pytest.importorskip("sphinx")
    pytest.importorskip("myst_parser")
    out = tmp_path / "html"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, "-m", "sphinx", "-W", "--keep-going", "-q", "-E", "-b", "html"]
    run = subprocess.run(
        [*cmd, "-d", str(tmp_path / "doctrees"), str(SOURCE), str(out)],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-4000:]
    # One page per subpackage and the conventions page, generated from the docstrings.
    packages = sorted(p.parent.name for p in (ROOT / "torchcranio").glob("*/__init__.py"))
    pages = {p.stem for p in out.glob("*.html")}
    assert set(packages) <= pages
    assert "conventions" in pages
    reference = (out / "registration.html").read_text(encoding="utf-8")
    assert 'id="torchcranio.registration.register.register"' in reference
    assert "millimetres" in (out / "conventions.html").read_text(encoding="utf-8")


def test_every_subpackage_has_a_page():
    packages = sorted(p.parent.name for p in (ROOT / "torchcranio").glob("*/__init__.py"))
    index = (SOURCE / "index.rst").read_text(encoding="utf-8")
    for name in packages:
        assert (SOURCE / f"{name}.rst").is_file(), name
        assert f"   {name}\n" in index, name
