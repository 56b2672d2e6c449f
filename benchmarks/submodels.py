"""Demographic and regional sub-models compared (thesis §4.7.2, Figs 4.21–4.23).

    python benchmarks/submodels.py           # 600 synthetic heads
    python benchmarks/submodels.py --quick   # 200

The seeded synthetic population (ages 1–90, 30 % children, 50/50 sex; template resolution 12)
with its age and sex as the metadata table; sub-models as the thesis defines them (male, female,
< 15, 15–30, 30–50, > 50) plus the whole population and two regions of it (cranium only, face
only). For each: compactness, leave-one-out generalisation and specificity (mean distance of 200
samples to the nearest training head) up to 20 components. Prints a table at 5 and 20 components
and writes docs/images/submodels.png. Regional models are compared with whole-head ones at the
same component count, but their errors are over fewer, different vertices: read them per region.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
from _figures import save_small_png

from torchcranio.analysis import (
    MetadataTable,
    build_submodels,
    plot_submodel_metrics,
    submodel_metrics,
)
from torchcranio.synthetic import population

SPECS = {
    "global": "age >= 0",
    "male": "sex == 'M'",
    "female": "sex == 'F'",
    "under_15": "age < 15",
    "15_30": "15 <= age < 30",
    "30_50": "30 <= age < 50",
    "over_50": "age >= 50",
    "cranium": {"region": "cranium"},
    "face": {"region": ["face", "eyes", "nose", "mouth"]},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="docs/images/submodels.png")
    args = ap.parse_args()
    n = 200 if args.quick else 600
    k = 20
    print(f"load average before: {os.getloadavg()}")
    t0 = time.perf_counter()
    pop = population(n, seed=12, resolution=12, dtype=torch.float64)
    names = [f"head_{i:04d}" for i in range(n)]
    table = MetadataTable(
        names, {"age": pop.age.numpy(), "sex": np.where(pop.sex.numpy() == 1, "M", "F")}
    )
    subs = build_submodels(
        pop.vertices,
        SPECS,
        metadata=table,
        regions=pop.template.regions,
        triangles=pop.triangles,
        landmarks=pop.landmarks,
    )
    curves = {}
    for name, sub in subs.items():
        if sub.model is None:
            print(f"{name}: not built ({sub.error})")
            continue
        curves[name] = submodel_metrics(sub, pop.vertices, max_components=k, n_samples=200)
    print(f"load average after: {os.getloadavg()} ({time.perf_counter() - t0:.0f} s)")
    print(
        "\n| sub-model | heads | vertices | compactness 5 / 20 | generalisation 5 / 20 (mm) | "
        "specificity 5 / 20 (mm) |\n|---|---|---|---|---|---|"
    )
    for name, c in curves.items():
        sub = subs[name]

        def at(values, m):
            return float(values[min(m, len(values)) - 1])

        g = c["generalisation_mm"]
        print(
            f"| {name} | {sub.members.size} | {sub.vertex_ids.numel()} | "
            f"{at(c['compactness'], 5):.3f} / {at(c['compactness'], k):.3f} | "
            f"{at(g, 5):.2f} / {at(g, k):.2f} | "
            f"{at(c['specificity_mm'], 5):.2f} / {at(c['specificity_mm'], k):.2f} |"
        )
    fig = plot_submodel_metrics(
        curves, max_components=k, title=f"sub-models of {n} synthetic heads"
    )
    save_small_png(fig, args.out)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
