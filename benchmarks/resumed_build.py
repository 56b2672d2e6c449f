"""Time a fully resumed ``torchcranio build``: every scan already registered, metrics cached.

Target: under 3 s for the shipped configuration (``configs/build_model.yaml``). The same run times
the first, full build of the same scans and prints the ratio, and separates the interpreter's
start (``python -c "import torchcranio.cli"``) from the resumed build itself (``main([...])`` in
this process: reading the registered vertex sets, GPA, PCA, the cached metrics, the report).

    python benchmarks/resumed_build.py [--n 10] [--resolution 30] [--repeats 3]

``--resolution`` is the synthetic template's (the shipped config uses 30); ``--n`` the number of
synthetic scans written by ``torchcranio synth-scans``.
"""

from __future__ import annotations

import argparse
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


def _run(args: list[str]) -> float:
    """Wall seconds of one ``torchcranio`` command in a fresh interpreter (fails on exit != 0)."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", CLI, *args], check=True, cwd=ROOT)
    return time.perf_counter() - t0


def _startup() -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import torchcranio.cli"], check=True, cwd=ROOT)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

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
    resumed = [_run(build) for _ in range(args.repeats)]
    startup = [_startup() for _ in range(args.repeats)]

    from torchcranio.cli import main as cli_main

    in_process = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        assert cli_main(build) == 0
        in_process.append(time.perf_counter() - t0)

    med = statistics.median(resumed)
    print(f"\n{args.n} synthetic scans, template {args.resolution}, {args.repeats} repeats")
    print("| run | median s | best s |")
    print("|---|---|---|")
    print(f"| full build (first run) | {full:.2f} | {full:.2f} |")
    print(f"| resumed build, fresh interpreter | {med:.2f} | {min(resumed):.2f} |")
    print(
        f"| interpreter start + import torchcranio.cli | {statistics.median(startup):.2f} | "
        f"{min(startup):.2f} |"
    )
    print(
        f"| resumed build, main() in process | {statistics.median(in_process):.2f} | "
        f"{min(in_process):.2f} |"
    )
    print(
        f"full / resumed: {full / med:.1f}x; target < 3 s for the resumed run: "
        f"{'met' if med < 3.0 else 'not met'} (median {med:.2f} s)"
    )


if __name__ == "__main__":
    main()
