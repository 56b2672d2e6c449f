"""Time a fully resumed ``torchcranio build``: every scan already registered, nothing to redo.

Target: under 3 s wall for the shipped configuration (``configs/build_model.yaml``). A resumed
run reads the registered vertex sets and the template, model file and metrics that the first run
stored in its output folder (checked by fingerprint and checksum) and writes the report. The same
run times the first, full build of the same scans and prints the ratio, and separates the floor
that any ``torchcranio`` command pays (``python -c "import torch"`` and ``python -c "import
torchcranio.cli"``) from the resumed build itself (``main([...])`` in this process).

    python benchmarks/resumed_build.py [--n 10] [--resolution 30] [--repeats 3] [--work DIR]

``--resolution`` is the synthetic template's (the shipped config uses 30); ``--n`` the number of
synthetic scans written by ``torchcranio synth-scans``.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "build_model.yaml"
CLI = "import sys; from torchcranio.cli import main; sys.exit(main(sys.argv[1:]))"


def _child_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(args: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds of one ``torchcranio`` command in a fresh interpreter."""
    t0, c0 = time.perf_counter(), _child_cpu()
    subprocess.run([sys.executable, "-c", CLI, *args], check=True, cwd=ROOT)
    return time.perf_counter() - t0, _child_cpu() - c0


def _startup(code: str) -> tuple[float, float]:
    t0, c0 = time.perf_counter(), _child_cpu()
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
    return time.perf_counter() - t0, _child_cpu() - c0


def _row(name: str, runs: list[tuple[float, float]]) -> str:
    wall = [w for w, _ in runs]
    cpu = [c for _, c in runs]
    return (
        f"| {name} | {statistics.median(wall):.2f} | {min(wall):.2f} | "
        f"{statistics.median(cpu):.2f} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--work", default=None, help="keep the scans and the build in this folder")
    args = ap.parse_args()

    if args.work:
        _measure(Path(args.work), args)
        return
    with tempfile.TemporaryDirectory(prefix="resumed_build_") as tmp:
        _measure(Path(tmp), args)


def _measure(work: Path, args: argparse.Namespace) -> None:
    scans, out = work / "scans", work / "build"
    _run(["synth-scans", str(scans), "--n", str(args.n), "--quiet"])
    cfg = yaml.safe_load(CONFIG.read_text(encoding="utf-8"))
    cfg.update(scans=str(scans), output=str(out), template={"synthetic": args.resolution})
    cfg_path = work / "build.yaml"
    cfg_path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    build = ["build", str(cfg_path), "--quiet"]

    full = _run(build)
    load_before = os.getloadavg()
    # Interleaved, so that a change of load hits every row alike.
    resumed, torch_only, startup = [], [], []
    for _ in range(args.repeats):
        resumed.append(_run(build))
        torch_only.append(_startup("import torch"))
        startup.append(_startup("import torchcranio.cli"))

    from torchcranio.cli import main as cli_main

    in_process = []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        assert cli_main(build) == 0
        in_process.append((time.perf_counter() - t0, time.process_time() - c0))

    med = statistics.median(w for w, _ in resumed)
    floor = statistics.median(w for w, _ in torch_only)
    load = " → ".join(", ".join(f"{x:.1f}" for x in a) for a in (load_before, os.getloadavg()))
    print(f"\n{args.n} synthetic scans, template {args.resolution}, {args.repeats} repeats")
    print(f"load average {load} on {os.cpu_count()} cores (wall times stretch under load)")
    print("| run | median wall s | best wall s | median CPU s |")
    print("|---|---|---|---|")
    print(_row("full build (first run)", [full]))
    print(_row("resumed build, fresh interpreter", resumed))
    print(_row("interpreter start + import torch", torch_only))
    print(_row("interpreter start + import torchcranio.cli", startup))
    print(_row("resumed build, main() in process", in_process))
    print(
        f"full / resumed (wall): {full[0] / med:.1f}x; resumed / import torch (wall): "
        f"{med / floor:.2f}x; target < 3 s for the resumed run: "
        f"{'met' if med < 3.0 else 'not met'} (median {med:.2f} s wall)"
    )


if __name__ == "__main__":
    main()
