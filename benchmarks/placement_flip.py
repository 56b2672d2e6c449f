"""Back-to-front placements: what separates them from right ones after the registration.

The landmark-free placement now and then keeps the template back to front, and the whole
registration is wrong. ``torchcranio.registration._retry`` registers a whole scan again from the
turned placements when the finished registration's ``landmark_free_p95`` (its scan-to-surface
95th percentile, millimetres) is above ``RETRY_P95``. This script measures the distributions
that limit (and QC's ``max_landmark_free_p95``) is chosen from: each fresh subject is scanned
(whole, whole with holes at the top, under the chin and behind the ears, whole with 0.3 mm
noise, or face-only with the face regions as ``template_region``), turned and shifted as in
``benchmarks/placement_registration.py``, and registered without landmarks with the retry
forced (``RETRY_P95 = -inf``), so that every whole scan gives two registrations: from the
placement, and from its best-scored turned placement (for a right placement a back-to-front or
upside-down one, for a back-to-front one the right one). Face-only scans are never retried and
give one.

Per registration: the mean landmark error (as in ``placement_registration.py``; right below
5 mm), both 95th percentiles of the two-sided error and the placement score. Then, for limits
0.6 to 1.4 mm, the registrations the retry would start on, and the right results before and
after.

    python benchmarks/placement_flip.py --n 40 --seed 95000 --kinds full,holes,noisy,face
    python benchmarks/placement_flip.py --n 40 --seed 95000 --verbose --out /tmp/flip.jsonl
    python benchmarks/placement_flip.py --n 20 --kinds full,holes --no-fine   # fine=False

Subjects: ``population(n, seed)``; scan noise and rotations take seeds ``seed + i``.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch
from placement_registration import FACE, _error, _face_names, _pose_for

import torchcranio.registration._retry as retry
from torchcranio.registration import CPDLB, register
from torchcranio.structures import Mesh
from torchcranio.synthetic import head_template, population
from torchcranio.synthetic.scan import scan

P95 = "scan_to_surface_p95"
KINDS = {
    "full": {},
    "holes": {"holes": ("top", "chin", "ears")},
    "face": {"partial": "face"},
    "noisy": {"noise": 0.3},
}


def measure(
    n: int, seed: int, kinds: list[str], resolution: int, verbose: bool, fine: bool = True
) -> list[dict]:
    """Register each scan with the retry forced; one record per scan with both registrations."""
    tpl = head_template(resolution)
    pop = population(n, seed=seed, resolution=resolution)
    seen: list = []
    retry.RETRY_P95 = -math.inf
    retry._pick = lambda results: (seen.append(results), 0)[1]  # keep the first: record both
    rows = []
    for kind in kinds:
        names = list(tpl.landmarks) if kind != "face" else _face_names(tpl)
        region = FACE if kind == "face" else None
        for i in range(n):
            sc = scan(pop.vertices[i], seed=seed + i, template=tpl, atlas_size=0, **KINDS[kind])
            rot, shift = _pose_for(seed, i)
            turned = Mesh(sc.vertices.double() @ rot.T + shift, sc.triangles)
            true = {k: torch.as_tensor(sc.landmarks[k]).double() @ rot.T + shift for k in names}
            start = time.perf_counter()
            res = register(tpl, turned, method=CPDLB(seed=i), template_region=region, fine=fine)
            took = time.perf_counter() - start
            row = {"kind": kind, "i": i, "age": float(pop.age[i]), "seconds": took, "runs": []}
            for r in seen.pop() if seen else [res]:
                row["runs"].append({
                    "error": _error(r.vertices, tpl, names, true),
                    "scan_to_surface_p95": float(r.qc["scan_to_surface_p95"]),
                    "template_to_scan_p95": float(r.qc["template_to_scan_p95"]),
                    "scan_to_surface_median": float(r.qc["scan_to_surface_median"]),
                    "template_to_scan_median": float(r.qc["template_to_scan_median"]),
                    "score": float(r.qc["placement_score"]),
                })  # fmt: skip
            rows.append(row)
            if verbose:
                print(f"  {kind} {i} (age {row['age']:.1f}): " + "; ".join(
                    f"{'placed' if k == 0 else 'turned'} {u['error']:.1f} mm, scan-to-surface "
                    f"p95 {u[P95]:.2f} mm, score {u['score']:.2f}"
                    for k, u in enumerate(row["runs"])), flush=True)  # fmt: skip
    return rows


def _fit(u: dict) -> float:
    """The retry's two-sided fit: the sum of both 95th percentiles."""
    return u["scan_to_surface_p95"] + u["template_to_scan_p95"]


def report(rows: list[dict]) -> None:
    """Print the distributions and the effect of each limit."""
    print("| kind | scans | placed right | right: scan-to-surface p95 median / max (mm) | "
          "wrong: min / median (mm) |")  # fmt: skip
    print("|---|---|---|---|---|")
    for kind in dict.fromkeys(r["kind"] for r in rows):
        runs = [u for r in rows if r["kind"] == kind for u in r["runs"]]
        right = np.array([u[P95] for u in runs if u["error"] < 5])
        wrong = np.array([u[P95] for u in runs if u["error"] >= 5])
        placed = np.mean([r["runs"][0]["error"] < 5 for r in rows if r["kind"] == kind])
        n = sum(r["kind"] == kind for r in rows)
        print(f"| {kind} | {n} | {100 * placed:.1f} % | "
              f"{np.median(right) if right.size else math.nan:.2f} / "
              f"{right.max() if right.size else math.nan:.2f} | "
              f"{wrong.min() if wrong.size else math.nan:.2f} / "
              f"{np.median(wrong) if wrong.size else math.nan:.2f} |")  # fmt: skip
    print("\n| limit (mm) | kind | retried | right before | right after |")
    print("|---|---|---|---|---|")
    for limit in (0.6, 0.7, 0.8, 0.9, 1.0, 1.2, 1.4):
        for kind in dict.fromkeys(r["kind"] for r in rows if len(r["runs"]) > 1):
            sub = [r for r in rows if r["kind"] == kind]
            tried = [r for r in sub if r["runs"][0][P95] > limit]
            after = [min(r["runs"], key=_fit) if r in tried else r["runs"][0] for r in sub]
            print(f"| {limit} | {kind} | {len(tried)} / {len(sub)} | "
                  f"{sum(r['runs'][0]['error'] < 5 for r in sub)} | "
                  f"{sum(u['error'] < 5 for u in after)} |")  # fmt: skip


def main() -> None:
    """Run the benchmark."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=40, help="scans of each kind")
    ap.add_argument("--seed", type=int, default=95_000, help="population seed (fresh)")
    ap.add_argument("--kinds", default="full,holes,face", help="among " + ", ".join(KINDS))
    ap.add_argument("--resolution", type=int, default=12, help="template resolution")
    ap.add_argument("--out", default=None, help="write the records here (JSON lines)")
    ap.add_argument("--verbose", action="store_true", help="one line per scan")
    ap.add_argument("--no-fine", action="store_true", help="register with fine=False")
    args = ap.parse_args()
    rows = measure(args.n, args.seed, args.kinds.split(","), args.resolution, args.verbose,
                   not args.no_fine)  # fmt: skip
    if args.out:
        with open(args.out, "w") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in rows)
    report(rows)


if __name__ == "__main__":
    main()
