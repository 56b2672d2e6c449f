"""Age regression, growth measurements and age from shape on the synthetic population.

Thesis §4.8.1 and §4.8.3, Fig. 4.28, eq. 4.14.

    python benchmarks/age_growth.py          # 600 heads per population, 5 fresh populations
    python benchmarks/age_growth.py --quick

The synthetic population's growth law is known (``torchcranio.synthetic.growth_factors``): the
mean head at age a and sex s is the template grown by G(a, s), so every measurement's true growth
curve is the measurement of that grown template. Populations: ages 0–90, half children, template
resolution 16. A model (GPA + PCA, all components) per population; :class:`AgeRegression` with
the thesis' linear basis and with natural cubic splines (knots by cross-validation) and sex.

Prints: the 0 → 20 year growth table (regression vs synthetic truth vs thesis), the largest
relative error of the recovered growth curves over ages 1–80 for each sex and five measures over
fresh populations, and the cross-validated error of age estimated from shape; writes
docs/images/growth_sequence.png (2–80 years).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
from _figures import save_small_png

from torchcranio.analysis import (
    AgeRegression,
    age_cross_validation,
    coefficients,
    format_growth_table,
    growth_ratio,
    growth_sequence,
    growth_table,
    mahalanobis,
    measurements,
)
from torchcranio.analysis.growth import THESIS_GROWTH_0_20
from torchcranio.building.build import build_model
from torchcranio.synthetic import growth_factors, population
from torchcranio.synthetic.population import _cached_weights, grow

RES = 16
CURVE_MEASURES = (
    "cranial_length",
    "head_circumference",
    "upper_facial_depth",
    "middle_facial_depth",
    "lower_facial_depth",
)


def true_measurements(template, ages, sexes) -> dict:
    """Measurements of the template grown by the generating law (the population means)."""
    a = np.asarray(ages, float)
    heads = np.zeros((len(a), template.n_vertices, 3))
    for s, w in sexes:
        f = growth_factors(a, np.full(len(a), s))
        heads += w * grow(
            template.vertices.numpy()[None].repeat(len(a), 0), _cached_weights(RES), f
        )
    return measurements(torch.from_numpy(heads), template.landmarks, triangles=template.triangles)


def fitted(n: int, seed: int):
    pop = population(n, seed=seed, resolution=RES, age_range=(0.0, 90.0), child_fraction=0.5)
    model = build_model(
        pop.vertices, triangles=pop.triangles, landmarks=pop.landmarks, dtype=torch.float64
    )
    c = coefficients(model, pop.vertices)[0]
    return pop, model, c


def curve_errors(reg: AgeRegression, template) -> float:
    ages = np.array([1, 2, 3, 5, 8, 11, 14, 17, 20, 30, 45, 60, 80], float)
    worst = 0.0
    for s in (0, 1):
        got = measurements(
            reg.heads(ages, sex=[s] * len(ages)), template.landmarks, triangles=template.triangles
        )
        want = true_measurements(template, ages, [(s, 1.0)])
        for k in CURVE_MEASURES:
            worst = max(worst, float(((got[k] - want[k]) / want[k]).abs().max()))
    return 100 * worst


def real_faces() -> None:
    """The 12 real composite faces of ../shared/data/real (by sex and age group 18-66).

    Age from shape and the distance percentiles, leave one face out. Skipped without ../shared.
    """
    path = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
    path = path / "facefuns_composites.npz"
    if not path.is_file():
        print("\n../shared/data/real not present: real faces skipped")
        return
    d = np.load(path)
    v = torch.from_numpy(d["vertices"]).double()
    tri = torch.from_numpy(d["triangles"])
    ages = d["age"].astype(float)
    sex = (d["sex"] == "m").astype(int)
    est, pct = [], []
    for i in range(len(v)):
        idx = [j for j in range(len(v)) if j != i]
        m = build_model(v[idx], triangles=tri)
        reg = AgeRegression(m, basis="linear").fit(coefficients(m, v[idx])[0], ages[idx], sex[idx])
        est.append(float(reg.estimate_age(v[i], sex=[sex[i]])))
        pct.append(float(mahalanobis(m, v[i]).percentile))
    base = [abs(ages[i] - np.delete(ages, i).mean()) for i in range(len(v))]
    print(
        f"\nReal composite faces ({len(v)}, leave one out, linear basis with sex): age from shape "
        f"MAE {np.abs(np.array(est) - ages).mean():.1f} years (predicting the others' mean age: "
        f"{np.mean(base):.1f}); PC1-PC2 percentiles of the left-out faces: median "
        f"{np.median(pct):.0f}, range {min(pct):.0f}-{max(pct):.0f}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="docs/images/growth_sequence.png")
    args = ap.parse_args()
    n = 300 if args.quick else 600
    print(f"load average before: {os.getloadavg()}")
    t0 = time.perf_counter()
    pop, model, c = fitted(n, seed=40)
    t = pop.template
    truth0, truth20 = (true_measurements(t, [a], [(0, 0.5), (1, 0.5)]) for a in (0.0, 20.0))
    truth = {k: float(v) for k, v in growth_ratio(truth0, truth20).items()}
    regs = {
        basis: AgeRegression(model, basis=basis).fit(c, pop.age, pop.sex)
        for basis in ("linear", "spline")
    }
    sp = regs["spline"]
    print(
        f"{n} heads, {model.n_components} components; spline chosen by CV: {sp.n_knots_} knots "
        f"in {'log(1 + age)' if sp.age_scale_ == 'log' else 'age'}"
    )
    for basis, reg in regs.items():
        rows = growth_table(reg, reference=truth)
        print(
            f"\nGrowth 0 → 20 years, {basis} basis (reference: synthetic truth; thesis in "
            "the last column)"
        )
        table = format_growth_table(rows, reference_label="synthetic truth").splitlines()
        table[0] += " thesis |"
        table[1] += "---|"
        for i, r in enumerate(rows):
            th = THESIS_GROWTH_0_20.get(r.measure)
            table[i + 2] += f" {'' if th is None else f'{100 * th:.2f} %'} |"
        print("\n".join(table))
    print(
        "\nLargest relative error of the recovered growth curves, ages 1-80, each sex, "
        f"{', '.join(CURVE_MEASURES)} (%)"
    )
    seeds = [41, 42] if args.quick else [41, 42, 43, 44, 45]
    for basis in ("linear", "spline"):
        errs = [curve_errors(regs[basis], t)]
        for s in seeds:
            p2, m2, c2 = fitted(n, seed=s)
            errs.append(curve_errors(AgeRegression(m2, basis=basis).fit(c2, p2.age, p2.sex), t))
        e = np.asarray(errs)
        print(
            f"  {basis}: median {np.median(e):.2f} %, max {e.max():.2f} % over {len(e)} populations"
        )
    print("\nAge from shape, 5-fold cross-validated (sex given), mean absolute error (years)")
    for basis in ("linear", "spline"):
        cv = age_cross_validation(model, c, pop.age, pop.sex, basis=basis)
        groups = ", ".join(f"{g}: {e:.1f} (n={m})" for g, (e, m) in cv.by_group.items())
        print(f"  {basis}: all {cv.mae:.1f} (RMSE {cv.rmse:.1f}); {groups}")
    save_small_png(growth_sequence(regs["spline"], size=100), args.out)
    real_faces()
    print(f"\nload average after: {os.getloadavg()} ({time.perf_counter() - t0:.0f} s)")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
