"""Benchmark: the adaptive template of ICPD three ways, and the GP fit stage (thesis Fig. 4.12).

For fresh synthetic subjects (seeds no test uses), registers the template with ``method="icpd"``
starting from (1) the similarity-aligned template (``adapt=False``), (2) the LB-edited template
(``adapt="lb"``, eq. 4.1) and (3) the GP posterior mean given the landmarks
(``adapt="posterior"``, eq. 4.2-4.3), each with and without the GP fit stage
(``gp_fit=True``). Records ICPD loops, wall time and the median true correspondence error
(synthetic ground truth) over the whole head and per region, and prints per-subject rows, then
the median over subjects of each configuration with its time relative to "none" in the same run.

    python benchmarks/adaptive_template.py [--subjects N] [--resolution R] [--landmarks all|parts]

``--landmarks parts`` gives only the landmarks that place the LB parts (eyes, nose, mouth,
ears), as a face-landmarking tool would; ``all`` also gives the cranial ones (vertex,
opisthocranion, eurion, glabella).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

from torchcranio.metrics.correspondence import true_correspondence_error
from torchcranio.registration import register
from torchcranio.registration.adaptive_template import DEFAULT_PARTS
from torchcranio.synthetic import population
from torchcranio.synthetic.scan import scan as make_scan

CONFIGS = [
    ("none", {"adapt": False}),
    ("lb", {"adapt": "lb"}),
    ("posterior", {"adapt": "posterior"}),
    ("none+gp_fit", {"adapt": False, "gp_fit": True}),
    ("lb+gp_fit", {"adapt": "lb", "gp_fit": True}),
    ("posterior+gp_fit", {"adapt": "posterior", "gp_fit": True}),
    # Not register() options: the adapted template straight into the LB projection, no ICPD.
    ("lb/no-icpd", {"adapt": "lb", "skip_icpd": True}),
    ("posterior/no-icpd", {"adapt": "posterior", "skip_icpd": True}),
    ("posterior+gp_fit/no-icpd", {"adapt": "posterior", "gp_fit": True, "skip_icpd": True}),
]
REGIONS = ("face", "cranium", "neck", "ear_l")


def _tce(v: torch.Tensor, tpl, sc, mask: torch.Tensor | None = None) -> float:
    keep = slice(None) if mask is None else mask
    return float(
        true_correspondence_error(
            v,
            tpl.triangles,
            sc.vertices[keep],
            sc.source_triangle[keep],
            sc.source_barycentric[keep],
            reduction="median",
        )
    )


def _without_icpd(tpl, sc, t_lm, lms, adapt: str, gp_fit: bool = False):
    """Run register()'s similarity alignment, adaptive template and LB projection, no ICPD loops.

    The same functions with the same defaults, without the ICPD loops between them.
    """
    from torchcranio.geometry.procrustes import procrustes
    from torchcranio.registration.adaptive_template import (
        adaptive_template,
        part_landmarks,
        posterior_template,
    )
    from torchcranio.registration.lb_projection import lb_projection

    names = list(t_lm)
    ids = torch.tensor([t_lm[n] for n in names])
    pos = torch.stack([torch.as_tensor(lms[n], dtype=tpl.vertices.dtype) for n in names])
    R, s, t = procrustes(tpl.vertices[ids], pos, scale=True)
    aligned = s * tpl.vertices @ R.T + t
    if adapt == "posterior":
        start = posterior_template(aligned, ids, pos, tpl.regions).vertices
    else:
        parts = part_landmarks(names)
        start = adaptive_template(aligned, tpl.triangles, tpl.regions, ids, pos, parts).vertices
    if gp_fit:
        from torchcranio.registration.gpmm import gp_fit as fit
        from torchcranio.registration.gpmm import template_basis

        basis = template_basis(tpl.vertices, tpl.regions)
        start = fit(start, sc.vertices, basis, ids, pos).vertices
    out = lb_projection(start, tpl.triangles, sc.vertices, target_triangles=sc.triangles)
    return out.vertices, start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=10, help="fresh subjects (seeds 2000+)")
    parser.add_argument("--resolution", type=int, default=12, help="template resolution")
    parser.add_argument("--landmarks", choices=("all", "parts"), default="all")
    parser.add_argument("--configs", default=",".join(c for c, _ in CONFIGS))
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    chosen = [(n, kw) for n, kw in CONFIGS if n in args.configs.split(",")]

    rows: dict[str, list[dict[str, float]]] = {n: [] for n, _ in chosen}
    head = None
    for k in range(args.subjects):
        seed = 2000 + k
        pop = population(1, seed=seed, resolution=args.resolution)
        tpl = pop.template
        sc = make_scan(pop.vertices[0], seed=seed, template=tpl)
        if args.landmarks == "parts":
            names = {n for part in DEFAULT_PARTS.values() for n in part}
            lms = {n: p for n, p in sc.landmarks.items() if n in names}
        else:
            lms = dict(sc.landmarks)
        t_lm = {n: tpl.landmarks[n] for n in lms}
        tri_regions = {}
        for r in REGIONS:
            inside = torch.zeros(tpl.n_vertices, dtype=torch.bool)
            for name in ("face", "eyes", "nose", "mouth") if r == "face" else (r,):
                inside[tpl.regions[name]] = True
            tri_regions[r] = inside[tpl.triangles[sc.source_triangle]].all(1)
        if head is None:
            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
            head = (
                f"template {tpl.n_vertices} vertices, scans ~{sc.vertices.shape[0]} points, "
                f"{len(lms)} landmarks ({args.landmarks}), torch threads "
                f"{torch.get_num_threads()}, load average {load:.1f}"
            )
            print(head)
            print(
                "| seed | config | loops | time (s) | start TCE | TCE | "
                + " | ".join(REGIONS)
                + " |"
            )
            print("|---|---|---|---|---|---|" + "---|" * len(REGIONS), flush=True)
        for name, kw in chosen:
            t0 = time.perf_counter()
            if kw.get("skip_icpd"):
                final, start = _without_icpd(
                    tpl, sc, t_lm, lms, kw["adapt"], kw.get("gp_fit", False)
                )
                loops = 0.0
            else:
                res = register(tpl, sc, t_lm, lms, method="icpd", **kw)
                final, loops = res.vertices, res.qc["loops"]
                start = res.stages.get("gp_fit", res.stages.get("adapted", res.stages["aligned"]))
            elapsed = time.perf_counter() - t0
            row = {
                "loops": loops,
                "time": elapsed,
                "start": _tce(start, tpl, sc),
                "tce": _tce(final, tpl, sc),
            }
            for r, mask in tri_regions.items():
                row[r] = _tce(final, tpl, sc, mask)
            rows[name].append(row)
            print(
                f"| {seed} | {name} | {row['loops']:.0f} | {elapsed:.1f} | {row['start']:.2f} | "
                f"{row['tce']:.2f} | " + " | ".join(f"{row[r]:.2f}" for r in REGIONS) + " |",
                flush=True,
            )

    print()
    print(head)
    print(f"Median over {args.subjects} subjects (seeds 2000-{1999 + args.subjects}); time ratio")
    print("is the configuration's time over 'none' on the same subjects in this run.")
    print("| config | ICPD loops (mean) | time (s) | time / none | start TCE | TCE | worst TCE | "
          + " | ".join(REGIONS) + " |")  # fmt: skip
    print("|---|---|---|---|---|---|---|" + "---|" * len(REGIONS))
    base = rows.get("none")
    for name, rs in rows.items():
        if not rs:
            continue
        med = {key: statistics.median(r[key] for r in rs) for key in rs[0]}
        loops = statistics.mean(r["loops"] for r in rs)
        ratio = (
            statistics.median(r["time"] / b["time"] for r, b in zip(rs, base))
            if base
            else float("nan")
        )
        worst = max(r["tce"] for r in rs)
        print(
            f"| {name} | {loops:.1f} | {med['time']:.1f} | {ratio:.2f} | {med['start']:.2f} | "
            f"{med['tce']:.2f} | {worst:.2f} | " + " | ".join(f"{med[r]:.2f}" for r in REGIONS)
            + " |"
        )  # fmt: skip
    sys.stdout.flush()


if __name__ == "__main__":
    main()
