"""Benchmark: true correspondence error over fresh synthetic subjects, per region.

For each subject (population seeds that no test uses; default 1000-1019), a clean full-head scan
is registered with 12 face landmarks given (the first 12 of ``LANDMARK_NAMES``) by each method of
``torchcranio.registration.register``, with the fine stage (``fine=True``) and without it (the
same run's ``stages["projected"]``: the LB projection's output). Trimesh's non-rigid ICP
(``nricp_amberg``, Amberg et al. 2007) runs on the same landmark-aligned template and scan in the
same process, for time and both error directions.

Per subject it prints the median true correspondence error (TCE) of every result, per region,
and the error of the held-out landmarks (those not given); then the distribution over subjects:
median of the per-subject medians, worst subject, held-out landmark errors, and the median time
with its ratio to the peer's. ``--given face5`` gives only the four eye corners and the nose tip
(what a face scanner's software marks). ``--gp both`` runs the fine stage twice on every subject,
from the GP point-to-plane start (``+fine+gp``) and without it (``+fine-gp``); ``on``/``off``
runs one of them; ``default`` (the default) the fine stage's own default. ``--gp-noise`` sets
the GP start's pair variance (``fine={"gp_noise": ...}``, mm² at 1 423 vertices).

    python benchmarks/registration_accuracy.py [--seeds 1000-1019] [--resolution 12]
        [--given 12|face5|name,name,...] [--gp default|both|on|off] [--threads 1]
        [--gp-noise 4.0] [--density 55 --scan-seed 1]  (the scan of benchmarks/registration.py)
        [--fine-iterations 4]  (closest-point updates per stiffness of the fine stage)
        [--model-prior 30 --model-from registered|truth]  (also the fine stage from a shape
        model's fit: a model of 30 training subjects, seeds from 6000, built from their default
        registrations or from their true vertices)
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
FACE5 = ("exocanthion_l", "exocanthion_r", "endocanthion_l", "endocanthion_r", "pronasale")


def _given(text: str) -> tuple[str, ...]:
    if text == "face5":
        return FACE5
    if text.isdigit():
        return tuple(LANDMARK_NAMES[: int(text)])
    return tuple(text.split(","))


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def _errors(
    vertices: torch.Tensor, tpl, sc, label: torch.Tensor, held: list[str]
) -> dict[str, float]:
    """Median TCE overall and per region, NPE both ways, held-out landmark errors (mm)."""
    e = true_correspondence_error(
        vertices, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    out = {"all": float(e.median())}
    for k, name in enumerate(REGION_NAMES):
        if bool((label == k).any()):
            out[name] = float(e[label == k].median())
    out["npe"] = float(nearest_point_error(vertices, sc.vertices, sc.triangles))
    out["npe_scan"] = float(nearest_point_error(sc.vertices, vertices, tpl.triangles))
    for name in held:
        out[f"held_{name}"] = float((vertices[tpl.landmarks[name]] - sc.landmarks[name]).norm())
    return out


def _held(row: dict[str, float]) -> list[float]:
    return [v for k, v in row.items() if k.startswith("held_")]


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


def _fines(gp_arg: str, gp_noise: float | None, iterations: int | None = None) -> dict[str, object]:
    """The fine-stage variants run on every subject, by case suffix."""
    extra: dict[str, object] = {} if gp_noise is None else {"gp_noise": gp_noise}
    if iterations is not None:
        extra["iterations"] = iterations
    if gp_arg == "default":
        return {"+fine": extra or True}
    gp = {"both": (True, False), "on": (True,), "off": (False,)}[gp_arg]
    return {("+fine+gp" if g else "+fine-gp"): {"gp_prior": g, **extra} for g in gp}


def _training_model(n: int, source: str, resolution: int, given, args):
    """A shape model of ``n`` training subjects (seeds from 6000, used by no test nor subject).

    ``source`` "registered": each training scan registered by default (``cpd_lb``, the same
    landmarks given), as a user builds a first model from their scans; "truth": the subjects'
    true vertices (the best case: a model in exact correspondence).
    """
    from torchcranio.building.build import build_model

    train = population(n, seed=6000, resolution=resolution)
    tpl = train.template
    if source == "truth":
        shapes = train.vertices.double()
    else:
        ids = torch.tensor([tpl.landmarks[name] for name in given])
        regs = []
        for k in range(n):
            sc = make_scan(train.vertices[k], seed=args.scan_seed, template=tpl, atlas_size=0,
                           density=args.density)  # fmt: skip
            lm = torch.stack([sc.landmarks[name] for name in given])
            regs.append(register(tpl, sc, ids, lm, method="cpd_lb").vertices.double())
        shapes = torch.stack(regs)
    model = build_model(shapes, tpl.triangles, n_components=min(n - 1, 40))
    print(f"model prior: {n} training subjects ({source}), {model.n_components} components")
    return model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="1000-1019", help="population seeds, a-b or a,b,c")
    parser.add_argument("--resolution", type=int, default=12, help="template resolution")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--no-peer", action="store_true", help="skip trimesh's NICP")
    parser.add_argument("--given", default="12", help="landmarks given: N first, face5, names")
    parser.add_argument("--gp", default="default", choices=("default", "both", "on", "off"))
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--gp-noise", type=float, default=None, help="fine gp_noise (mm²)")
    parser.add_argument("--fine-iterations", type=int, default=None, help="fine stage's updates "
                        "per stiffness (default 2)")  # fmt: skip
    parser.add_argument(
        "--model-prior",
        type=int,
        default=0,
        help="also run the fine stage "
        "from a shape model's fit (fine={'model_prior': True}), the model built "
        "from this many training subjects (seeds from 6000; 0: not run)",
    )
    parser.add_argument(
        "--model-from",
        default="registered",
        choices=("registered", "truth"),
        help="the training shapes: their default registrations (landmarks "
        "given as for the subjects) or their true vertices",
    )
    parser.add_argument("--density", type=int, default=None, help="scan density (None: default)")
    parser.add_argument("--scan-seed", type=int, default=0, help="scan seed")
    args = parser.parse_args()
    fines = _fines(args.gp, args.gp_noise, args.fine_iterations)
    given = _given(args.given)
    held = [n for n in LANDMARK_NAMES if n not in given]
    torch.set_num_threads(args.threads)
    methods = args.methods.split(",")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch threads {torch.get_num_threads()}, load average {load:.1f}")
    results: dict[str, list[dict[str, float]]] = {}
    times: dict[str, list[float]] = {}

    def record(case: str, errors: dict[str, float], seconds: float) -> None:
        results.setdefault(case, []).append(errors)
        times.setdefault(case, []).append(seconds)
        regions = " ".join(
            f"{k[:5]} {v:.2f}" for k, v in errors.items() if k != "all" and "held_" not in k
        )
        lm = f"  held-out lm median {statistics.median(_held(errors)):.2f}" if held else ""
        print(
            f"  {case:16s} {seconds:6.1f} s  TCE {errors['all']:.2f}  ({regions}){lm}", flush=True
        )

    model = None
    if args.model_prior:
        model = _training_model(args.model_prior, args.model_from, args.resolution, given, args)
        fines["+fine+model"] = {"model_prior": True}
    for seed in _seeds(args.seeds):
        pop = population(1, seed=seed, resolution=args.resolution)
        tpl = pop.template
        sc = make_scan(
            pop.vertices[0], seed=args.scan_seed, template=tpl, atlas_size=0, density=args.density
        )
        label = tpl.region_of()[tpl.triangles[sc.source_triangle, 0]]
        ids = torch.tensor([tpl.landmarks[n] for n in given])
        lm = torch.stack([sc.landmarks[n] for n in given])
        print(f"subject {seed}: template {tpl.n_vertices}, scan {sc.vertices.shape[0]} points")
        for method in methods:
            for k, (suffix, fine) in enumerate(fines.items()):
                start = time.perf_counter()
                res = register(tpl, sc, ids, lm, method=method, fine=fine, model=model)
                total = time.perf_counter() - start
                if k == 0:  # the coarse result is the same for every fine variant
                    coarse = _errors(res.stages["projected"], tpl, sc, label, held)
                    record(method, coarse, total - res.timings.get("fine", 0.0))
                record(method + suffix, _errors(res.vertices, tpl, sc, label, held), total)
        if not args.no_peer:
            peer_s, peer_v = _peer(tpl, sc, ids, lm)
            record("nricp_amberg", _errors(peer_v, tpl, sc, label, held), peer_s)

    print()
    peer_t = statistics.median(times["nricp_amberg"]) if "nricp_amberg" in times else float("nan")
    n = len(next(iter(results.values())))
    print(
        f"{n} subjects, resolution {args.resolution}, {len(given)} landmarks given; "
        "TCE in mm (median per subject)"
    )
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
    if held:
        print(f"held-out landmarks ({len(held)} a subject; mm): per-subject median, and pooled")
        for case, rows in results.items():
            per = [statistics.median(_held(r)) for r in rows]
            pooled = np.concatenate([_held(r) for r in rows])
            print(
                f"  {case:16s} per subject: median {statistics.median(per):.2f}, worst "
                f"{max(per):.2f}; pooled: median {np.median(pooled):.2f}, p90 "
                f"{np.quantile(pooled, 0.9):.2f}, max {pooled.max():.2f}"
            )
        print("held-out landmarks, median over subjects (mm):")
        for case, rows in results.items():
            parts = [f"{n} {statistics.median(r[f'held_{n}'] for r in rows):.1f}" for n in held]
            print(f"  {case:16s} " + ", ".join(parts))
        print()
    print("per region, per-subject median TCE (mm): median over subjects / worst subject")
    names = [n for n in REGION_NAMES if any(n in r for rows in results.values() for r in rows)]
    print("| case | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for case, rows in results.items():
        parts = []
        for name in names:
            vals = [r[name] for r in rows if name in r]
            parts.append(f"{statistics.median(vals):.2f} / {max(vals):.2f}" if vals else "-")
        print(f"| {case} | " + " | ".join(parts) + " |")
    print()
    print("per subject, median TCE (mm):")
    for case, rows in results.items():
        print(f"  {case:16s} " + " ".join(f"{r['all']:.2f}" for r in rows))


if __name__ == "__main__":
    main()
