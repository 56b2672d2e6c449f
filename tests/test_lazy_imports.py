"""What a fully resumed ``torchcranio build`` imports, and the lazily loaded registration names.

A resumed build checks its configuration (the registration options), reads registered results and
a model file, and writes a report; none of that needs scipy, trimesh, OpenCV, kornia or ONNX, which
together take longer to import than the rest of the run. Checked in a fresh interpreter.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_PROBE = """
import json, sys
import torchcranio.cli, torchcranio.pipeline.build, torchcranio.pipeline.modelling
import torchcranio.registration.options, torchcranio.registration.register
import torchcranio.io.model_files
from torchcranio.pipeline.config import load_config
heavy = ("scipy", "trimesh", "cv2", "kornia", "onnx", "networkx", "matplotlib")
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(heavy))
import torchcranio.registration as reg
from torchcranio.registration import icpd, sacpd
import torchcranio.registration.sacpd
print(json.dumps({
    "loaded": loaded,
    "register": callable(reg.register) and reg.register.__module__,
    "sacpd": reg.sacpd is sacpd and sacpd.__module__,
    "icpd": icpd.__name__,
    "all": all(hasattr(reg, n) for n in reg.__all__),
}))
"""


def test_resumed_build_path_leaves_heavy_dependencies_unloaded():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
        env=env,
    )
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["loaded"] == []
    # The functions that share their module's name stay the package's attributes.
    assert got["register"] == "torchcranio.registration.register"
    assert got["sacpd"] == "torchcranio.registration.sacpd"
    assert got["icpd"] == "icpd"
    assert got["all"] is True
