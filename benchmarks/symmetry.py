"""Symmetry-factored modelling: build time vs plain build_model, and the thesis §5.5 evaluations.

    python benchmarks/symmetry.py            # 1 212 subjects x ~11 500 vertices (a few minutes)
    python benchmarks/symmetry.py --quick    # small sizes

Data: the seeded synthetic head population (torchcranio.synthetic.population: known symmetric
and asymmetric generating fields, ages 1–90). Build timing at template resolution 34 (11 404
vertices); the evaluations at resolution 10 (990 vertices). Prints one table: case | ours | peer |
ratio, and the age-classification table of thesis Table 5.3.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from torchcranio.building.build import build_model
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.geometry.procrustes import procrustes, procrustes_align
from torchcranio.models.linear import LinearModel
from torchcranio.symmetry.plane import align_symmetry_plane
from torchcranio.symmetry.sagpa import sa_gpa
from torchcranio.symmetry.topology import symmetric_topology
from torchcranio.synthetic import population

EVAL_RES = 10  # template resolution of the evaluations (990 vertices)

ROWS: list[tuple[str, str, str, str]] = []


def row(case: str, ours: float, peer: float, unit: str = "", fmt: str = "{:.3f}") -> None:
    ratio = ours / peer if peer else float("nan")
    ROWS.append((case, fmt.format(ours) + unit, fmt.format(peer) + unit, f"{ratio:.2f}"))


def times_of(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def bench_build(n_subjects: int, resolution: int, repeats: int) -> None:
    pop = population(n_subjects, seed=0, resolution=resolution, dtype=torch.float32)
    x, sym, tri = pop.vertices, pop.sym, pop.triangles
    n = x.shape[1]
    print(f"load average before the build timings: {os.getloadavg()}")
    peer, ours, avg = [], [], []
    # Interleaved, so that a change of machine load hits both sides alike.
    for _ in range(repeats):
        peer += times_of(lambda: build_model(x, n_components=200), 1)
        ours += times_of(lambda: build_symmetry_factored_model(x, sym, tri, 100, 100), 1)
        avg += times_of(
            lambda: build_symmetry_factored_model(x, sym, tri, 100, 100, symmetrisation="average"),
            1,
        )
    print(f"load average after: {os.getloadavg()}")
    med = statistics.median
    case = f"build {n_subjects} x {n} (s)"
    row(f"{case}, factored vs build_model (median)", med(ours), med(peer), " s", "{:.2f}")
    row(
        f"{case}, factored vs build_model (best of {repeats})", min(ours), min(peer), " s", "{:.2f}"
    )
    row(f"{case}, averaging variant vs build_model (median)", med(avg), med(peer), " s", "{:.2f}")


def _fit_error(model: LinearModel, subject: torch.Tensor) -> float:
    t = procrustes_align(subject, model.mean, scale=False)
    return float((model(model.project(t)) - t).norm(dim=-1).mean())


def _sub(lin: LinearModel, idx: list[int]) -> LinearModel:
    return LinearModel(lin.mean, lin.components[idx], lin.stddev[idx], dtype=lin.mean.dtype)


def _factored_linear(fm, k: int) -> LinearModel:
    lin = fm.as_linear()
    return _sub(lin, list(range(k // 2)) + list(range(fm.n_symmetric, fm.n_symmetric + k // 2)))


def _sagpa_pca(train: torch.Tensor, sym, k: int | None) -> LinearModel:
    aligned = sa_gpa(align_symmetry_plane(train, sym)[0]).aligned
    return build_model(aligned, align=None, n_components=k)


def _heads(n: int, seed: int):
    return population(n, seed=seed, resolution=EVAL_RES)


def bench_generalisation(n_subjects: int, folds: int, ks: list[int]) -> None:
    """Leave-one-out generalisation (thesis Fig. 5.15).

    Mean vertex error of the best fit of a left-out head, at equal totals of components (k/2 + k/2
    vs k).
    """
    pop = _heads(n_subjects, seed=1)
    x = pop.vertices
    topo = symmetric_topology(pop.sym, pop.template.vertices)
    errs = {k: [[], [], []] for k in ks}
    for i in np.linspace(0, n_subjects - 1, folds).astype(int):
        train, test = torch.cat([x[:i], x[i + 1 :]]), x[i]
        fm = build_symmetry_factored_model(train, topo, pop.triangles)
        pm = build_model(train)
        sm = _sagpa_pca(train, topo, None)
        for k in ks:
            errs[k][0].append(_fit_error(_factored_linear(fm, k), test))
            errs[k][1].append(_fit_error(pm.truncate(k), test))
            errs[k][2].append(_fit_error(sm.truncate(k), test))
    for k in ks:
        f, p, s = (float(np.mean(e)) for e in errs[k])
        row(f"LOO generalisation k={k} (mm), {k // 2}+{k // 2} vs GPA+PCA", f, p, " mm")
        row(f"LOO generalisation k={k} (mm), {k // 2}+{k // 2} vs SA-GPA+PCA", f, s, " mm")


def bench_compactness(n_subjects: int, ks: list[int]) -> None:
    """Fraction of the total variance explained by k/2 + k/2 factored modes vs k PCA modes."""
    pop = _heads(n_subjects, seed=1)
    topo = symmetric_topology(pop.sym, pop.template.vertices)
    fm = build_symmetry_factored_model(pop.vertices, topo, pop.triangles)
    pm = build_model(pop.vertices)
    sm = _sagpa_pca(pop.vertices, topo, None)
    tot_f = fm.metadata["total_variance"]
    tot_p, tot_s = (float(m.metadata["total_variance"]) for m in (pm, sm))
    for k in ks:
        var_f = float((fm.stddev_sym[: k // 2] ** 2).sum() + (fm.stddev_asym[: k // 2] ** 2).sum())
        case = f"compactness k={k} (fraction), {k // 2}+{k // 2}"
        row(f"{case} vs GPA+PCA", var_f / tot_f, float((pm.stddev[:k] ** 2).sum()) / tot_p)
        row(f"{case} vs SA-GPA+PCA", var_f / tot_f, float((sm.stddev[:k] ** 2).sum()) / tot_s)
    row(
        "variance split: symmetric / asymmetric fraction (ours | peer)",
        fm.metadata["symmetric_variance"] / tot_f,
        fm.metadata["asymmetric_variance"] / tot_f,
    )


def bench_completion(n_subjects: int, k: int) -> None:
    """Train on half, complete the other half from its x > 0 side and midline (§5.5.5)."""
    pop = _heads(n_subjects, seed=3)
    half_n = n_subjects // 2
    train, test = pop.vertices[:half_n], pop.vertices[half_n:]
    topo = symmetric_topology(pop.sym, pop.template.vertices)
    fm = build_symmetry_factored_model(train, topo, pop.triangles, k // 2, k // 2)
    pm = build_model(train, n_components=k)
    half = torch.cat([topo.left, topo.self_])
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=pop.vertices.dtype)

    def mirror(observed: torch.Tensor) -> torch.Tensor:
        out = fm.mean.expand(observed.shape[0], -1, -1).clone()
        out[:, half] = observed
        out[:, topo.right] = observed[:, : topo.n_pairs] * flip
        out[:, topo.self_, 0] = 0.0
        return out

    methods = {
        "factored": (lambda o: fm.complete(o, half), fm.mean),
        "pca": (lambda o: pm.reconstruct_partial(o, half), pm.mean),
        "mirror": (mirror, fm.mean),
    }
    e = {}
    for name, (fn, start) in methods.items():
        # The pose is unknown: alternate a rigid fit of the half with the completion.
        current = start.expand(test.shape[0], -1, -1)
        for _ in range(4):
            r, _, t = procrustes(test[:, half], current[:, half], scale=False)
            whole = test @ r.transpose(1, 2) + t[:, None]
            current = fn(whole[:, half])
        e[name] = float((current - whole).norm(dim=-1).mean())
    row(f"half-head completion (mm), {k // 2}+{k // 2} vs PCA {k}", e["factored"], e["pca"], " mm")
    row(
        "half-head completion (mm), factored vs mirroring the half",
        e["factored"],
        e["mirror"],
        " mm",
    )


def bench_age(n_subjects: int) -> None:
    """Thesis §5.5.6 / Table 5.3: linear SVM, 10-fold CV, age groups 0–11, 12–21, 22–60, > 60."""
    try:
        from sklearn.metrics import precision_recall_fscore_support
        from sklearn.model_selection import StratifiedKFold, cross_val_predict
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import LinearSVC
    except ImportError:
        print("scikit-learn not installed: age classification skipped")
        return
    pop = population(n_subjects, seed=5, resolution=EVAL_RES, child_fraction=0.5)
    x = pop.vertices
    group = np.digitize(pop.age.numpy(), [12.0, 22.0, 61.0])
    topo = symmetric_topology(pop.sym, pop.template.vertices)
    fm = build_symmetry_factored_model(x, topo, pop.triangles, 10, 10)
    pm = build_model(x, n_components=10)
    planed = align_symmetry_plane(x, topo)[0]
    b_sym, b_asym = fm.project(procrustes_align(planed, fm.mean.expand_as(planed), scale=False))
    bs, ba = b_sym.numpy(), b_asym.numpy()
    bp = pm.project(procrustes_align(x, pm.mean.expand_as(x), scale=False)).numpy()
    feats = {
        "PCA 10": bp,
        "Sym 10": bs,
        "Asym 10": ba,
        "Sym 5 + Asym 5": np.c_[bs[:, :5], ba[:, :5]],
    }
    counts = np.bincount(group, minlength=4)
    print(
        "\nAge classification (linear SVM, 10-fold CV; groups 0-11, 12-21, 22-60, >60 with "
        f"{counts.tolist()} heads)"
    )
    print("| features | precision | recall | F-score |\n|---|---|---|---|")
    cv = StratifiedKFold(10, shuffle=True, random_state=0)
    for name, f in feats.items():
        clf = make_pipeline(StandardScaler(), LinearSVC(C=1.0, max_iter=20000))
        pred = cross_val_predict(clf, f, group, cv=cv)
        p, r, fs, _ = precision_recall_fscore_support(
            group, pred, average="weighted", zero_division=0
        )
        print(f"| {name} | {p:.3f} | {r:.3f} | {fs:.3f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small sizes for a fast run")
    args = ap.parse_args()
    torch.manual_seed(0)
    if args.quick:
        bench_build(200, 20, repeats=1)
        bench_generalisation(30, 5, [4, 8])
        bench_compactness(40, [4, 8])
        bench_completion(40, 10)
        bench_age(200)
    else:
        bench_build(1212, 34, repeats=2)
        bench_generalisation(50, 10, [2, 4, 8, 10])
        bench_compactness(100, [2, 4, 8, 10])
        bench_completion(100, 10)
        bench_age(400)
    print("\n| case | ours | peer | ratio |\n|---|---|---|---|")
    for r in ROWS:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
