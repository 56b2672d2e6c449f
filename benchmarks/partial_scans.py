"""Face-only scans and given landmarks, over fresh synthetic subjects.

For each subject (seeds not used by any test) a face-only scan (``synthetic.scan(...,
partial="face")``, the five landmarks a face scanner gives) is registered with each fill, and a
full-head scan with five face landmarks given; it prints:

- the head length / breadth / height error (percent of the subject's own) per fill;
- the two-sided error over the face regions (scan → registered surface p95, millimetres);
- the residual of the given landmarks and the error of the held-out ones (the landmarks not
  given, full-head scans), millimetres;
- the QC verdict per fill.

Run: ``python benchmarks/partial_scans.py [--subjects 10] [--resolution 12] [--method cpd_lb]
[--fills template,model,none,prior]`` (``prior``: the model fill with the fine stage started from
the model's fit, ``fine={"model_prior": True}``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torchcranio.building.build import build_model
from torchcranio.metrics import two_sided_error
from torchcranio.registration import register
from torchcranio.registration.partial import region_mask
from torchcranio.registration.qc import head_sizes
from torchcranio.synthetic import population, scan

FACE_LANDMARKS = ("exocanthion_l", "exocanthion_r", "endocanthion_l", "endocanthion_r", "pronasale")
FACE = ["face", "eyes", "nose", "mouth"]


def _head_frame(res, sc):
    return (res.vertices - sc.translation) @ sc.rotation


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--subjects", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=12)
    ap.add_argument("--method", default="cpd_lb")
    ap.add_argument("--first-seed", type=int, default=500)
    ap.add_argument("--fills", default="template,model,none", help="fills to run")
    ap.add_argument("--no-full", action="store_true", help="skip the full-head landmark runs")
    args = ap.parse_args()
    train = population(60, seed=90_000, resolution=args.resolution)
    tpl = train.template
    model = build_model(train.vertices, triangles=tpl.triangles, dtype=torch.float64)
    face = region_mask(tpl, FACE)
    fills = [None if f == "none" else f for f in args.fills.split(",")]
    rows: dict[str | None, list] = {k: [] for k in fills}
    s2t, held, given, secs = [], [], [], []
    for k in range(args.subjects):
        seed = args.first_seed + k
        pop = population(1, seed=seed, resolution=args.resolution)
        truth = head_sizes(pop.vertices[0], tpl.landmarks)
        sc = scan(pop.vertices[0], seed=seed, template=tpl, partial="face", atlas_size=0)
        lms = {n: sc.landmarks[n] for n in FACE_LANDMARKS}
        sc.landmarks.clear()
        sc.landmarks.update(lms)
        for fill in rows:
            t0 = time.perf_counter()
            # "prior": the model fill, and the fine stage started from the model's fit
            # (fine={"model_prior": True}).
            kw = (
                {"fill": "model", "fine": {"model_prior": True}}
                if fill == "prior"
                else {"fill": fill}
            )
            res = register(tpl, sc, method=args.method, model=model, **kw)
            secs.append(time.perf_counter() - t0)
            got = head_sizes(_head_frame(res, sc), tpl.landmarks)
            err = {m: 100 * (got[m] / truth[m] - 1) for m in truth}
            rows[fill].append((err, res.qc["passed"]))
            if fill == "template":
                e = two_sided_error(sc.vertices, res.vertices, tpl.triangles, sc.triangles,
                                    res.observed & face)  # fmt: skip
                s2t.append(e["scan_to_template"]["p95"])
        if args.no_full:
            continue
        full = scan(pop.vertices[0], seed=seed, template=tpl, atlas_size=0)
        names = list(FACE_LANDMARKS)
        ids = torch.tensor([tpl.landmarks[n] for n in names])
        pos = torch.stack([full.landmarks[n] for n in names])
        res = register(tpl, full, ids, pos, method=args.method)
        given.append(float((res.vertices[ids] - pos).norm(dim=1).max()))
        out = [n for n in tpl.landmarks if n not in names]
        oid = torch.tensor([tpl.landmarks[n] for n in out])
        opos = torch.stack([full.landmarks[n] for n in out])
        held.append(float((res.vertices[oid] - opos).norm(dim=1).median()))
    print(
        f"{args.subjects} fresh subjects (seeds {args.first_seed}…), resolution "
        f"{args.resolution}, {args.method}; median registration {np.median(secs):.1f} s"
    )
    for fill, r in rows.items():
        errs = np.array([[e[m] for m in ("head_length", "head_breadth", "head_height")]
                         for e, _ in r])  # fmt: skip
        worst = np.abs(errs).max(1)
        print(f"fill={fill!s:9} |size error| %: median {np.median(np.abs(errs)):.1f}, worst "
              f"per subject median {np.median(worst):.1f} max {worst.max():.1f}; within 5 %: "
              f"{(worst <= 5).mean():.0%}, within 10 %: {(worst <= 10).mean():.0%}; QC passed "
              f"{np.mean([p for _, p in r]):.0%}")  # fmt: skip
    if s2t:
        print(
            f"face regions, scan → surface p95 (fill=template): median {np.median(s2t):.2f} mm, "
            f"max {np.max(s2t):.2f} mm"
        )
    if given:
        print(
            f"full heads, 5 landmarks given: given residual max {np.max(given):.3f} mm; held-out "
            f"landmarks median per subject: median {np.median(held):.2f} mm, max "
            f"{np.max(held):.2f}"
        )


if __name__ == "__main__":
    main()
