"""Each script in examples/ runs in its quick mode, exits 0 and prints its check line."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
SCRIPTS = [
    "build_model_from_synthetic.py",
    "fit_landmarks.py",
    "register_scan.py",
    "profile_distance.py",
    "export_onnx.py",
    "symmetry_factored.py",
    "ear_model.py",
    "head_prior_network.py",
]


def test_every_example_is_listed():
    assert sorted(p.name for p in EXAMPLES.glob("*.py")) == sorted(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_example_runs(script, tmp_path):
    # One thread per process: the examples are small and the test machine is shared.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / script), "--quick"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    name = script.removesuffix(".py")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert f"check: {name} ok" in proc.stdout, proc.stdout[-2000:]
