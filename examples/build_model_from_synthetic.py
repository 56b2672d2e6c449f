"""Build a head model from raw scans, end to end (thesis Fig. 4.1), with the pipeline.

Synthetic heads are turned into scans (a different triangulation, an unknown pose, noise), written
to a folder as PLY meshes with JSON landmarks, and ``torchcranio.pipeline.build_from_scans``
registers the template to each, aligns them by GPA, builds a weighted-PCA model and writes a
report. The same job runs from YAML with ``torchcranio build configs/build_model.yaml``.

    python examples/build_model_from_synthetic.py --quick
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torchcranio
from torchcranio.io import save_landmarks, save_mesh
from torchcranio.pipeline import build_from_scans
from torchcranio.synthetic import population, scan

# README (Examples): with --quick, the largest nearest-point error of the 4 registrations (mm) and
# the generalisation error at k = 2 (mm); the check allows 25 % above them.
README_QUICK = {"max_nearest_point_mm": 0.67, "generalisation_mm": 3.99}
MARGIN = 1.25


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 scans on a coarse template")
    parser.add_argument("--n", type=int, default=None, help="number of scans")
    parser.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    parser.add_argument("--executor", default="serial", choices=("serial", "processes", "dask"))
    args = parser.parse_args()
    n = args.n or (4 if args.quick else 10)
    res = 8 if args.quick else 14

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.out) if args.out else Path(tmp)
        scans_dir = root / "scans"
        scans_dir.mkdir(parents=True, exist_ok=True)
        pop = population(n, seed=0, resolution=res)
        for i in range(n):
            s = scan(pop.vertices[i], seed=i, noise=0.2, density=res + 4)
            save_mesh(s, scans_dir / f"subject_{i:03d}.ply")
            save_landmarks(s.landmarks, scans_dir / f"subject_{i:03d}.json")

        result = build_from_scans(
            {
                "scans": str(scans_dir),
                "output": str(root / "build"),
                "template": {"synthetic": res},
                "registration": {"method": "cpd_lb"},
                "metrics": {"n_samples": 100},
                "execution": {"executor": args.executor, "workers": 2},
            }
        )
        report = json.loads(result.report_path.read_text())
        model = torchcranio.load(result.model_path)
        npe = [r["qc"]["nearest_point_error"] for r in report["items"]]
        print(f"model: {model.n_components} components, {model.n_vertices} vertices")
        print(f"registration nearest-point error (mm): {', '.join(f'{e:.2f}' for e in npe)}")
        print(f"compactness: {', '.join(f'{c:.3f}' for c in report['metrics']['compactness'])}")
        print(
            f"generalisation (mm): {report['metrics']['generalisation_mm'][-1]:.2f} at k = "
            f"{len(report['metrics']['generalisation_mm'])}"
        )
        print((result.report_path.parent / "report.md").read_text().splitlines()[2])
        ok = (
            report["summary"]["failed"] == 0
            and model.n_components == n - 1
            and max(npe) < 1.5
            and (model.mean - result.model.mean).abs().max() < 1e-9
        )
        gen = report["metrics"]["generalisation_mm"][-1]
        if args.quick and args.n is None:
            ok = ok and max(npe) <= MARGIN * README_QUICK["max_nearest_point_mm"]
            ok = ok and gen <= MARGIN * README_QUICK["generalisation_mm"]
            print(
                f"README (--quick): nearest-point error ≤ {README_QUICK['max_nearest_point_mm']} "
                f"mm, generalisation {README_QUICK['generalisation_mm']} mm (+25 % allowed)"
            )
        else:
            print("README figures are for --quick; this run checks only the basic properties")
    print(f"check: build_model_from_synthetic {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
