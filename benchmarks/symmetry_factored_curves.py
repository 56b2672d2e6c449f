"""Where does the symmetry-factored model win?

Generalisation and half-head completion against training-set size and the population's asymmetry
(thesis §5.5.3, §5.5.5).

    python benchmarks/symmetry_factored_curves.py          # sizes 10-300, asymmetry 1/5/10 %
    python benchmarks/symmetry_factored_curves.py --quick  # sizes 10, 20, 50; fewer folds

Data: the seeded synthetic head population at template resolution 10 (990 vertices), with the
asymmetric modes set to 1 %, 5 % and 10 % of the variance (``population(asymmetry_fraction=)``).
Every model gets the same budget of K = min(10, S - 2) components (S training heads):

- PCA: GPA + PCA, K components;
- factored (variance): the symmetry-factored model with the K modes of largest variance pooled
  across both parts (``n_components=K``);
- factored (K/2 + K/2): the thesis' fixed half-and-half split.

Generalisation: leave-one-out (all folds up to 30 subjects, else 30 evenly spaced folds), the
left-out head rigidly aligned to the model mean and projected (least squares); mean per-vertex
error in mm. Completion: 40 fresh heads, the x > 0 half and the midline observed, pose unknown
(four rounds of rigid fit and completion as in benchmarks/symmetry.py); mean error over the
hidden half, mm. Also mirroring the observed half. Both average three independent training
populations for S <= 100 (one for S = 300).

Prints one table per experiment (with the load average) and writes
docs/images/symmetry_factored_curves.png. No part of this is tuned: the same code, seeds and
sizes for every method.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
from _figures import save_small_png

from torchcranio.building.build import build_model
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.geometry.procrustes import procrustes, procrustes_align
from torchcranio.symmetry.topology import symmetric_topology
from torchcranio.synthetic import population

RES = 10
K_MAX = 10
METHODS = ("PCA", "factored (variance)", "factored (K/2 + K/2)")


def _fit_error(lin, subject: torch.Tensor) -> float:
    t = procrustes_align(subject, lin.mean, scale=False)
    return float((lin(lin.project(t)) - t).norm(dim=-1).mean())


def _models(train: torch.Tensor, topo, tri, k: int) -> dict:
    fm = build_symmetry_factored_model(train, topo, tri)
    pm = build_model(train, n_components=k)
    half = k // 2
    return {
        "PCA": pm,
        "factored (variance)": fm.truncate(k),
        "factored (K/2 + K/2)": fm.truncate(
            n_symmetric=min(k - half, fm.n_symmetric), n_asymmetric=min(half, fm.n_asymmetric)
        ),
    }


def generalisation(frac: float, n: int, folds: int, replicates: int) -> tuple[dict, float]:
    errs = {m: [] for m in METHODS}
    split = []
    for r in range(replicates):
        pop = population(n, seed=9000 + 97 * r + n, resolution=RES, asymmetry_fraction=frac)
        topo = symmetric_topology(pop.sym, pop.template.vertices)
        k = min(K_MAX, n - 2)
        for i in np.unique(np.linspace(0, n - 1, min(n, folds)).astype(int)):
            train = torch.cat([pop.vertices[:i], pop.vertices[i + 1 :]])
            models = _models(train, topo, pop.triangles, k)
            split.append(models["factored (variance)"].n_symmetric)
            for name, m in models.items():
                lin = m if name == "PCA" else m.as_linear()
                errs[name].append(_fit_error(lin, pop.vertices[i]))
    return {m: float(np.mean(v)) for m, v in errs.items()}, float(np.mean(split))


def _complete_fn(name: str, model, half: torch.Tensor, topo):
    if name == "PCA":
        return lambda o: model.reconstruct_partial(o, half), model.mean
    if name == "mirror":
        flip = torch.tensor([-1.0, 1.0, 1.0], dtype=model.mean.dtype)

        def mirror(observed: torch.Tensor) -> torch.Tensor:
            out = model.mean.expand(observed.shape[0], -1, -1).clone()
            out[:, half] = observed
            out[:, topo.right] = observed[:, : topo.n_pairs] * flip
            out[:, topo.self_, 0] = 0.0
            return out

        return mirror, model.mean
    return lambda o: model.complete(o, half), model.mean


def completion(frac: float, n: int, replicates: int, n_test: int = 40) -> dict:
    test = population(n_test, seed=7777, resolution=RES, asymmetry_fraction=frac).vertices
    errs: dict[str, list[float]] = {}
    for rep in range(replicates):
        pop = population(n, seed=7000 + 97 * rep + n, resolution=RES, asymmetry_fraction=frac)
        topo = symmetric_topology(pop.sym, pop.template.vertices)
        k = min(K_MAX, n - 1)
        models = _models(pop.vertices, topo, pop.triangles, k)
        models["mirror"] = models["factored (variance)"]
        # The left side as the reduced form orders it: its pairs first, then the midline.
        half = torch.cat([topo.left, topo.self_])
        for name, model in models.items():
            fn, start = _complete_fn(name, model, half, topo)
            current = start.expand(test.shape[0], -1, -1)
            for _ in range(4):
                r, _, t = procrustes(test[:, half], current[:, half], scale=False)
                whole = test @ r.transpose(1, 2) + t[:, None]
                current = fn(whole[:, half])
            err = float((current - whole)[:, topo.right].norm(dim=-1).mean())
            errs.setdefault(name, []).append(err)
    return {name: float(np.mean(v)) for name, v in errs.items()}


def _plot(sizes, fracs, gen, comp, path: Path) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10.5, 5.6))
    axes = fig.subplots(2, len(fracs), squeeze=False)
    styles = {
        "PCA": ("#1f77b4", "o"),
        "factored (variance)": ("#d62728", "s"),
        "factored (K/2 + K/2)": ("#ff7f0e", "^"),
        "mirror": ("#7f7f7f", "x"),
    }
    for j, f in enumerate(fracs):
        for row, (table, ylabel) in enumerate(
            ((gen, "LOO generalisation (mm)"), (comp, "completion, hidden half (mm)"))
        ):
            ax = axes[row][j]
            for name, (colour, marker) in styles.items():
                ys = [table[(f, n)].get(name) for n in sizes]
                if all(y is None for y in ys):
                    continue
                ax.plot(sizes, ys, marker=marker, color=colour, label=name, lw=1.2, ms=4)
            ax.set_xscale("log")
            ax.set_xticks(sizes)
            ax.set_xticklabels([str(s) for s in sizes], fontsize=7)
            ax.set_title(f"asymmetry {100 * f:g} % of the variance", fontsize=8)
            ax.set_ylabel(ylabel, fontsize=8)
            ax.grid(alpha=0.3)
            if row == 1:
                ax.set_xlabel("training heads", fontsize=8)
    axes[0][0].legend(fontsize=7, frameon=False)
    axes[1][0].legend(fontsize=7, frameon=False)
    fig.suptitle(
        f"K = min({K_MAX}, S - 2) components for every model (LOO), min({K_MAX}, S - 1) "
        "(completion)",
        fontsize=8,
    )
    fig.tight_layout()
    save_small_png(fig, path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small sizes for a fast run")
    ap.add_argument("--out", default="docs/images/symmetry_factored_curves.png")
    args = ap.parse_args()
    torch.manual_seed(0)
    sizes = [10, 20, 50] if args.quick else [10, 20, 50, 100, 300]
    fracs = [0.01, 0.05, 0.10]
    folds = 10 if args.quick else 30
    print(f"load average before: {os.getloadavg()}")
    t0 = time.perf_counter()
    gen, comp, splits = {}, {}, {}
    for f in fracs:
        for n in sizes:
            reps = 1 if args.quick else (3 if n <= 100 else 1)
            gen[(f, n)], splits[(f, n)] = generalisation(f, n, folds, reps)
            comp[(f, n)] = completion(f, n, reps)
    print(f"load average after: {os.getloadavg()} ({time.perf_counter() - t0:.0f} s)")
    print("\nLeave-one-out generalisation, mean per-vertex error (mm); K = min(10, S - 2)")
    print(
        "| asymmetry | heads | PCA | factored (variance) | split ks + ka | factored (K/2 + K/2) |"
    )
    print("|---|---|---|---|---|---|")
    for f in fracs:
        for n in sizes:
            g = gen[(f, n)]
            k = min(K_MAX, n - 2)
            ks = splits[(f, n)]
            print(
                f"| {100 * f:g} % | {n} | {g['PCA']:.3f} | {g['factored (variance)']:.3f} | "
                f"{ks:.1f} + {k - ks:.1f} | {g['factored (K/2 + K/2)']:.3f} |"
            )
    print("\nHalf-head completion, mean error over the hidden half (mm); 40 fresh heads")
    print("| asymmetry | heads | PCA | factored (variance) | factored (K/2 + K/2) | mirror |")
    print("|---|---|---|---|---|---|")
    for f in fracs:
        for n in sizes:
            c = comp[(f, n)]
            print(
                f"| {100 * f:g} % | {n} | {c['PCA']:.3f} | {c['factored (variance)']:.3f} | "
                f"{c['factored (K/2 + K/2)']:.3f} | {c['mirror']:.3f} |"
            )
    _plot(sizes, fracs, gen, comp, Path(args.out))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
