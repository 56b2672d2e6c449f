"""Time ``torchcranio assess`` on the demo's model and synthetic scans (target: < 15 s).

    python benchmarks/assess_cli.py            # builds the demo model once (about a minute)
    python benchmarks/assess_cli.py --model PATH/head_model.safetensors

The demo's model (``torchcranio demo``: 300 synthetic heads, template resolution 30, 8 879
vertices, 40 components) and a synthetic scaphocephaly patient scanned before and after a
correction (``torchcranio.synthetic.scan``, 0.2 mm noise). Each run is the whole command in a
fresh process, as a user runs it (interpreter start, imports, model load, two registrations,
projection, JSON and three PNGs); prints the median and best of the runs with the load average.
There is no peer tool for this command; the target is the absolute time.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--model", default=None, help="an existing model file (default: run the demo)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    from torchcranio.io import save_landmarks, save_mesh
    from torchcranio.synthetic import scan, scaphocephaly

    work = Path(tempfile.mkdtemp(prefix="assess-bench-"))
    model = args.model
    if model is None:
        from torchcranio.demo import run_demo

        res = run_demo(out=work / "demo", progress=False, verbose=False)
        model = str(res.files["model (native)"])
    pair = scaphocephaly(1, seed=123, resolution=30, age_range=(2.0, 4.0))
    for name, heads in (("pre", pair.pre), ("post", pair.post)):
        s = scan(heads.vertices[0], seed=5, noise=0.2)
        save_mesh(s, work / f"{name}.ply")
        save_landmarks(s.landmarks, work / f"{name}.json")
    cmd = [
        sys.executable,
        "-m",
        "torchcranio.cli",
        "assess",
        model,
        str(work / "pre.ply"),
        str(work / "post.ply"),
        "--out",
        str(work / "out"),
    ]
    print(f"load average before: {os.getloadavg()}")
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        times.append(time.perf_counter() - t0)
    print(f"load average after: {os.getloadavg()}")
    print(done.stdout)
    print(
        f"torchcranio assess (2 scans, demo model): median {statistics.median(times):.1f} s, "
        f"best {min(times):.1f} s of {len(times)} runs; target < 15 s"
    )


if __name__ == "__main__":
    main()
