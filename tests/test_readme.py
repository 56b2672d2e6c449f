"""The README's Python blocks run as written, top to bottom, in one fresh interpreter."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
FENCE = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def readme_blocks() -> list[str]:
    return FENCE.findall(README.read_text(encoding="utf-8"))


def test_readme_has_a_tour():
    blocks = readme_blocks()
    assert len(blocks) >= 8
    assert "head_model()" in blocks[0]
    # The published-model line is shown as a variant, never executed.
    assert not any("LYHM_global.mat" in b for b in blocks)


def test_readme_python_blocks_run(tmp_path):
    script = tmp_path / "readme_tour.py"
    parts = []
    for i, block in enumerate(readme_blocks()):
        parts.append(f"print('--- block {i}', flush=True)\n{block}")
    parts.append("print('README tour: all blocks ran')\n")
    script.write_text("\n".join(parts), encoding="utf-8")
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
        "MPLBACKEND": "Agg",
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    assert "README tour: all blocks ran" in proc.stdout
    for name in ("head.safetensors", "head.onnx", "overlay.png", "scan.png", "pc12.png"):
        assert (tmp_path / name).is_file(), name
    assert (tmp_path / "build" / "model.safetensors").is_file()
