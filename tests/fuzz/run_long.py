"""The long fuzz profile: many random cases per target, then a table of outcomes.

    python tests/fuzz/run_long.py [--examples 300] [--workers 2] [--json counts.json]

Runs ``pytest tests/fuzz`` with ``TORCHCRANIO_FUZZ_PROFILE=long`` (random, not derandomised, so
each run tries new cases) and reports, per target: the cases tried, how many returned a result,
how many raised a typed error naming the argument or file, and how many did anything else
(another exception, an unnamed error, NaN output, a timeout). The typed-error rate is the share
of errors that were typed and named; the suite fails on the first case that is not.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BAD = ("untyped_error", "unnamed", "non_finite", "timeout")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--examples", type=int, default=300, help="cases per test (default 300)")
    ap.add_argument("--workers", type=int, default=1, help="pytest-xdist workers")
    ap.add_argument("--json", default=None, help="also write the merged counts here")
    ap.add_argument("pytest_args", nargs="*", help="extra pytest arguments")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        stem = os.path.join(tmp, "counts")
        env = {
            **os.environ,
            "TORCHCRANIO_FUZZ_PROFILE": "long",
            "TORCHCRANIO_FUZZ_EXAMPLES": str(args.examples),
            "TORCHCRANIO_FUZZ_COUNTS": stem,
            "PYTHONPATH": str(ROOT),
            "OMP_NUM_THREADS": "1",
        }
        cmd = [sys.executable, "-m", "pytest", str(ROOT / "tests" / "fuzz"), "-q", "-p",
               "no:cacheprovider", *(["-n", str(args.workers)] if args.workers > 1 else []),
               *args.pytest_args]  # fmt: skip
        rc = subprocess.call(cmd, env=env, cwd=ROOT)
        merged: dict[str, Counter] = {}
        for path in glob.glob(f"{stem}.*.json"):
            for target, counts in json.loads(Path(path).read_text()).items():
                merged.setdefault(target, Counter()).update(counts)
    total: Counter = Counter()
    print(
        f"\n{'target':<24} {'cases':>7} {'results':>8} {'typed':>7} {'other':>6} {'typed rate':>11}"
    )
    for target in sorted(merged):
        c = merged[target]
        total.update(c)
        _row(target, c)
    _row("all", total)
    if args.json:
        Path(args.json).write_text(json.dumps({k: dict(v) for k, v in merged.items()}, indent=1))
    return rc


def _row(name: str, c: Counter) -> None:
    other = sum(c[k] for k in BAD)
    errors = c["typed_error"] + other
    rate = f"{100 * c['typed_error'] / errors:.1f} %" if errors else "-"
    print(
        f"{name:<24} {c['cases']:>7} {c['result']:>8} {c['typed_error']:>7} {other:>6} {rate:>11}"
    )


if __name__ == "__main__":
    sys.exit(main())
