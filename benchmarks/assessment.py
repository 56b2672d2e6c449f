"""Craniosynostosis outcome assessment on synthetic patients (thesis §4.8.2, Figs 4.30–4.31).

    python benchmarks/assessment.py          # 300 reference children, 10 + 7 patients, 5 cohorts
    python benchmarks/assessment.py --quick

The reference model is a children's cranium sub-model (ages 0–15, cranium region of the template,
similarity-aligned so that overall size is irrelevant, as in the thesis' LYHM (<15, cranium)),
built from the seeded synthetic population at template resolution 20. The patients are synthetic
scaphocephaly cohorts (``torchcranio.synthetic.scaphocephaly_cohorts``, ages 1–4): 10 corrected
by a "strong" procedure (residual 10–35 % of the pre-operative severity) and 7 by a "mild" one
(45–75 %), standing in for the thesis' 10 BS and 7 TCR patients. The shapes are used in
correspondence (no registration here; ``torchcranio assess`` registers raw scans).

Prints the thesis' table (mean Mahalanobis distance over the first two components pre → post and
the change per group) for the first cohort, then the spread of the change over fresh cohorts and
the same table over 5 and 10 components; writes docs/images/assessment_pc12.png.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from _figures import save_small_png

from torchcranio.analysis import (
    MetadataTable,
    SubModelSpec,
    assess,
    build_submodel,
    format_outcome_table,
    plot_assessment,
)
from torchcranio.synthetic import population, scaphocephaly_cohorts

RES = 20
GROUPS = {"strong": 10, "mild": 7}


def reference_model(n: int):
    pop = population(n, seed=31, resolution=RES, age_range=(0.0, 15.0), child_fraction=1.0)
    names = [f"child_{i:03d}" for i in range(n)]
    sexes = np.where(pop.sex.numpy() == 1, "M", "F")
    table = MetadataTable(names, {"age": pop.age.numpy(), "sex": sexes})
    spec = SubModelSpec("children_cranium", "age < 15", ("cranium",))
    sub = build_submodel(
        pop.vertices,
        spec,
        metadata=table,
        regions=pop.template.regions,
        triangles=pop.triangles,
        landmarks=pop.landmarks,
        scale=True,
    )
    return sub, pop


def cohort(model, ids, seed: int, reference, k: int = 2) -> dict:
    pairs = scaphocephaly_cohorts(GROUPS, seed=seed, resolution=RES)
    return {
        g: assess(
            model,
            p.pre.vertices[:, ids],
            p.post.vertices[:, ids],
            n_components=k,
            reference=reference,
        )
        for g, p in pairs.items()
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="docs/images/assessment_pc12.png")
    args = ap.parse_args()
    print(f"load average: {os.getloadavg()}")
    sub, pop = reference_model(120 if args.quick else 300)
    model, ids = sub.model, sub.vertex_ids
    ref = pop.vertices[:, ids]
    print(
        f"reference: {model.metadata['n_members']} children, cranium region "
        f"({model.n_vertices} vertices), {model.n_components} components, similarity-aligned"
    )
    first = cohort(model, ids, 0, ref)
    print(
        "\nOutcome table, first two components (thesis: BS 3.21 → 1.18 SD, 63.24 %; "
        "TCR 3.52 → 2.23 SD, 36.65 %)"
    )
    print(format_outcome_table(first))
    for g, a in first.items():
        pre, post = a.pre.percentile.mean(), a.post.percentile.mean()
        print(f"  {g}: mean percentile {float(pre):.1f} → {float(post):.1f}")
    seeds = range(1, 3 if args.quick else 6)
    changes = {g: [a.summary()["change_percent"]] for g, a in first.items()}
    for s in seeds:
        for g, a in cohort(model, ids, s, ref).items():
            changes[g].append(a.summary()["change_percent"])
    print(f"\nChange of mean D over {len(changes['strong'])} fresh cohorts (mean ± SD, min–max)")
    for g, v in changes.items():
        v = np.asarray(v)
        print(f"  {g}: {v.mean():.1f} ± {v.std(ddof=1):.1f} % ({v.min():.1f}–{v.max():.1f} %)")
    for k in (5, 10):
        print(f"\nOutcome table, first {k} components")
        print(format_outcome_table(cohort(model, ids, 0, ref, k)))

    from matplotlib.figure import Figure

    fig = Figure(figsize=(9.6, 4.4))
    axes = fig.subplots(1, 2)
    for ax, (g, a) in zip(axes, first.items()):
        plot_assessment(
            a,
            model,
            reference=a_ref(model, ref),
            ax=ax,
            title=f"{g} correction ({len(a.labels)} patients)",
        )
    fig.tight_layout()
    save_small_png(fig, args.out)
    print(f"\nwrote {args.out}")


def a_ref(model, ref):
    from torchcranio.analysis import coefficients

    return coefficients(model, ref)[0]


if __name__ == "__main__":
    main()
