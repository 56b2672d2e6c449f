"""Benchmark: true correspondence error over fresh synthetic subjects, per region.

For each subject (population seeds that no test uses; default 1000-1019), a clean full-head scan
is registered with 12 face landmarks given (the first 12 of ``LANDMARK_NAMES``) by each method of
``torchcranio.registration.register``, with the fine stage (``fine=True``) and without it (the
same run's ``stages["projected"]``: the LB projection's output). Trimesh's non-rigid ICP
(``nricp_amberg``, Amberg et al. 2007) runs on the same landmark-aligned template and scan in the
same process, for time and both error directions.

Per subject it prints the median true correspondence error (TCE) of every result, per region;
then the distribution over subjects: median of the per-subject medians, worst subject, and the
median time with its ratio to the peer's.

    python benchmarks/registration_accuracy.py [--seeds 1000-1019] [--resolution 12]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from torchcranio.metrics.correspondence import nearest_point_error, true_correspondence_error
from torchcranio.registration import register
from torchcranio.synthetic import population
from torchcranio.synthetic.scan import scan as make_scan
from torchcranio.synthetic.template import LANDMARK_NAMES, REGION_NAMES

METHODS = ("icpd", "cpd_lb", "sacpd_lb")
GIVEN = LANDMARK_NAMES[:12]


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def _errors(vertices: torch.Tensor, tpl, sc, label: torch.Tensor) -> dict[str, float]:
    """Median TCE overall and per region, and the mean nearest-point error both ways."""
    e = true_correspondence_error(
        vertices, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    out = {"all": float(e.median())}
    for k, name in enumerate(REGION_NAMES):
        if bool((label == k).any()):
            out[name] = float(e[label == k].median())
    out["npe"] = float(nearest_point_error(vertices, sc.vertices, sc.triangles))
    out["npe_scan"] = float(nearest_point_error(sc.vertices, vertices, tpl.triangles))
    return out


def _peer(tpl, sc, ids: torch.Tensor, lm: torch.Tensor) -> tuple[float, torch.Tensor]:
    """Run trimesh's NICP from the landmark-aligned template, the landmarks as constraints."""
    import trimesh
    from trimesh.registration import nricp_amberg

    from torchcranio.geometry.procrustes import procrustes

    start = time.perf_counter()
    R, s, t = procrustes(tpl.vertices[ids], lm)
    aligned = (s * tpl.vertices @ R.T + t).numpy()
    source = trimesh.Trimesh(aligned, tpl.triangles.numpy(), process=False)
    target = trimesh.Trimesh(sc.vertices.numpy(), sc.triangles.numpy(), process=False)
    out = nricp_amberg(source, target, source_landmarks=ids.numpy(), target_positions=lm.numpy())
    return time.perf_counter() - start, torch.as_tensor(out, dtype=tpl.vertices.dtype)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="1000-1019", help="population seeds, a-b or a,b,c")
    parser.add_argument("--resolution", type=int, default=12, help="template resolution")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--no-peer", action="store_true", help="skip trimesh's NICP")
    args = parser.parse_args()
    torch.set_num_threads(2)
    methods = args.methods.split(",")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch threads {torch.get_num_threads()}, load average {load:.1f}")
    results: dict[str, list[dict[str, float]]] = {}
    times: dict[str, list[float]] = {}

    def record(case: str, errors: dict[str, float], seconds: float) -> None:
        results.setdefault(case, []).append(errors)
        times.setdefault(case, []).append(seconds)
        regions = " ".join(f"{k[:5]} {v:.2f}" for k, v in errors.items() if k != "all")
        print(f"  {case:16s} {seconds:6.1f} s  TCE {errors['all']:.2f}  ({regions})", flush=True)

    for seed in _seeds(args.seeds):
        pop = population(1, seed=seed, resolution=args.resolution)
        tpl = pop.template
        sc = make_scan(pop.vertices[0], seed=0, template=tpl, atlas_size=0)
        label = tpl.region_of()[tpl.triangles[sc.source_triangle, 0]]
        ids = torch.tensor([tpl.landmarks[n] for n in GIVEN])
        lm = torch.stack([sc.landmarks[n] for n in GIVEN])
        print(f"subject {seed}: template {tpl.n_vertices}, scan {sc.vertices.shape[0]} points")
        for method in methods:
            start = time.perf_counter()
            res = register(tpl, sc, ids, lm, method=method, fine=True)
            total = time.perf_counter() - start
            fine_s = res.timings.get("fine", 0.0)
            record(method, _errors(res.stages["projected"], tpl, sc, label), total - fine_s)
            record(method + "+fine", _errors(res.vertices, tpl, sc, label), total)
        if not args.no_peer:
            peer_s, peer_v = _peer(tpl, sc, ids, lm)
            record("nricp_amberg", _errors(peer_v, tpl, sc, label), peer_s)

    print()
    peer_t = statistics.median(times["nricp_amberg"]) if "nricp_amberg" in times else float("nan")
    n = len(next(iter(results.values())))
    print(f"{n} subjects, resolution {args.resolution}; TCE in mm (median per subject)")
    print("| case | median of medians | worst | p90 cranium | median neck | NPE / scan→reg "
          "| time (s) | peer time / ours |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for case, rows in results.items():
        med = [r["all"] for r in rows]
        cran = [r.get("cranium", float("nan")) for r in rows]
        neck = [r.get("neck", float("nan")) for r in rows]
        npe = statistics.median(r["npe"] for r in rows)
        npe_s = statistics.median(r["npe_scan"] for r in rows)
        t = statistics.median(times[case])
        print(
            f"| {case} | {statistics.median(med):.2f} | {max(med):.2f} | "
            f"{float(np.quantile(cran, 0.9)):.2f} | {statistics.median(neck):.2f} | "
            f"{npe:.2f} / {npe_s:.2f} | {t:.1f} | {peer_t / t:.1f}× |"
        )
    print()
    print("per region, median over subjects of the per-subject median TCE (mm):")
    for case, rows in results.items():
        parts = []
        for name in REGION_NAMES:
            vals = [r[name] for r in rows if name in r]
            if vals:
                parts.append(f"{name} {statistics.median(vals):.2f}")
        print(f"  {case:16s} " + ", ".join(parts))


if __name__ == "__main__":
    main()
