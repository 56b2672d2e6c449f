"""Symmetry-factored modelling: build time vs plain build_model, and the thesis §5.5 evaluations.

    python benchmarks/symmetry.py            # 1 212 subjects x ~11 500 vertices (a few minutes)
    python benchmarks/symmetry.py --quick    # small sizes

Data: the seeded synthetic face population of tests/symmetry/faces.py (known symmetric and
asymmetric modes). Prints one table: case | ours | peer | ratio.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from torchcranio.building.build import build_model
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.geometry.procrustes import procrustes, procrustes_align
from torchcranio.models.linear import LinearModel
from torchcranio.symmetry.topology import symmetric_topology

_spec = importlib.util.spec_from_file_location(
    "symmetry_faces", Path(__file__).resolve().parents[1] / "tests" / "symmetry" / "faces.py"
)
faces = importlib.util.module_from_spec(_spec)
sys.modules["symmetry_faces"] = faces
_spec.loader.exec_module(faces)

ROWS: list[tuple[str, str, str, str]] = []


def row(case: str, ours: float, peer: float, unit: str = "", fmt: str = "{:.3f}") -> None:
    ratio = ours / peer if peer else float("nan")
    ROWS.append((case, fmt.format(ours) + unit, fmt.format(peer) + unit, f"{ratio:.2f}"))


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_build(n_subjects: int, grid: int, repeats: int) -> None:
    pop = faces.make_faces(n_subjects, n=grid, seed=0)
    x = pop.vertices.float()
    n = x.shape[1]
    t_peer = median_time(lambda: build_model(x, n_components=200), repeats)
    t_ours = median_time(
        lambda: build_symmetry_factored_model(x, pop.sym, pop.triangles, 100, 100), repeats
    )
    row(f"build {n_subjects} x {n} (s), factored vs build_model", t_ours, t_peer, " s", "{:.2f}")
    t_avg = median_time(
        lambda: build_symmetry_factored_model(
            x, pop.sym, pop.triangles, 100, 100, symmetrisation="average"
        ),
        repeats,
    )
    row(
        f"build {n_subjects} x {n} (s), averaging variant vs build_model",
        t_avg,
        t_peer,
        " s",
        "{:.2f}",
    )


def _fit_error(model: LinearModel, subject: torch.Tensor) -> float:
    t = procrustes_align(subject, model.mean, scale=False)
    return float((model(model.project(t)) - t).norm(dim=-1).mean())


def _sub(lin: LinearModel, idx: list[int]) -> LinearModel:
    return LinearModel(lin.mean, lin.components[idx], lin.stddev[idx], dtype=lin.mean.dtype)


def _factored_linear(fm, k: int) -> LinearModel:
    lin = fm.as_linear()
    return _sub(lin, list(range(k // 2)) + list(range(fm.n_symmetric, fm.n_symmetric + k // 2)))


def _sagpa_pca(train: torch.Tensor, sym, k: int) -> LinearModel:
    from torchcranio.symmetry.plane import align_symmetry_plane
    from torchcranio.symmetry.sagpa import sa_gpa

    aligned = sa_gpa(align_symmetry_plane(train, sym)[0]).aligned
    return build_model(aligned, align=None, n_components=k)


def bench_generalisation(n_subjects: int, folds: int, ks: list[int]) -> None:
    pop = faces.make_faces(n_subjects, seed=1, noise=0.3)
    x = pop.vertices
    errs = {k: [[], [], []] for k in ks}
    for i in np.linspace(0, n_subjects - 1, folds).astype(int):
        train, test = torch.cat([x[:i], x[i + 1 :]]), x[i]
        fm = build_symmetry_factored_model(train, pop.sym, pop.triangles)
        pm = build_model(train)
        for k in ks:
            errs[k][0].append(_fit_error(_factored_linear(fm, k), test))
            errs[k][1].append(_fit_error(pm.truncate(k), test))
            errs[k][2].append(_fit_error(_sagpa_pca(train, pop.sym, k), test))
    for k in ks:
        f, p, s = (float(np.mean(e)) for e in errs[k])
        row(f"LOO generalisation k={k} (mm), {k // 2}+{k // 2} vs GPA+PCA", f, p, " mm")
        row(f"LOO generalisation k={k} (mm), {k // 2}+{k // 2} vs SA-GPA+PCA", f, s, " mm")


def bench_compactness(n_subjects: int, ks: list[int]) -> None:
    pop = faces.make_faces(n_subjects, seed=1, noise=0.3)
    fm = build_symmetry_factored_model(pop.vertices, pop.sym, pop.triangles)
    pm = build_model(pop.vertices)
    tot_f, tot_p = fm.metadata["total_variance"], float(pm.metadata["total_variance"])
    for k in ks:
        var_f = float((fm.stddev_sym[: k // 2] ** 2).sum() + (fm.stddev_asym[: k // 2] ** 2).sum())
        var_p = float((pm.stddev[:k] ** 2).sum())
        row(
            f"compactness k={k} (fraction), {k // 2}+{k // 2} vs GPA+PCA",
            var_f / tot_f,
            var_p / tot_p,
        )
    row(
        "variance split: symmetric / asymmetric fraction (ours | peer)",
        fm.metadata["symmetric_variance"] / tot_f,
        fm.metadata["asymmetric_variance"] / tot_f,
    )


def bench_completion(n_subjects: int, k: int) -> None:
    """Train on half, complete the other half from its x > 0 side and midline (§5.5.5)."""
    pop = faces.make_faces(n_subjects, seed=3, noise=0.1)
    half_n = n_subjects // 2
    train, test = pop.vertices[:half_n], pop.vertices[half_n:]
    fm = build_symmetry_factored_model(train, pop.sym, pop.triangles, k // 2, k // 2)
    pm = build_model(train, n_components=k)
    topo = symmetric_topology(pop.sym, pop.mean)
    half = torch.cat([topo.left, topo.self_])
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=pop.vertices.dtype)

    def mirror(observed: torch.Tensor) -> torch.Tensor:
        out = fm.mean.clone()
        out[half] = observed
        out[topo.right] = observed[: topo.n_pairs] * flip
        out[topo.self_, 0] = 0.0
        return out

    methods = {
        "factored": (lambda o: fm.complete(o, half), fm.mean),
        "pca": (lambda o: pm.reconstruct_partial(o, half), pm.mean),
        "mirror": (mirror, fm.mean),
    }
    errors: dict[str, list[float]] = {name: [] for name in methods}
    for subj in test:
        for name, (fn, current) in methods.items():
            # The pose is unknown: alternate a rigid fit of the half with the completion.
            for _ in range(4):
                r, _, t = procrustes(subj[half], current[half], scale=False)
                whole = subj @ r.T + t
                current = fn(whole[half])
            errors[name].append(float((current - whole).norm(dim=-1).mean()))
    e = {name: float(np.mean(v)) for name, v in errors.items()}
    row(f"half-head completion (mm), {k // 2}+{k // 2} vs PCA {k}", e["factored"], e["pca"], " mm")
    row(
        "half-head completion (mm), factored vs mirroring the half",
        e["factored"],
        e["mirror"],
        " mm",
    )


def bench_age(n_subjects: int) -> None:
    try:
        from sklearn.metrics import precision_recall_fscore_support
        from sklearn.model_selection import cross_val_predict
        from sklearn.pipeline import make_pipeline
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import LinearSVC
    except ImportError:
        print("scikit-learn not installed: age classification skipped")
        return
    pop = faces.make_faces(n_subjects, seed=5, noise=0.1)
    rng = np.random.default_rng(5)
    group = rng.integers(0, 4, n_subjects)
    # Age shifts both symmetric shape and asymmetry (thesis §5.5.6: older heads less symmetric).
    x = pop.vertices + torch.tensor(group, dtype=torch.float64)[:, None, None] * (
        20.0 * pop.sym_dirs[3] + 4.0 * pop.asym_dirs[1]
    )
    fm = build_symmetry_factored_model(x, pop.sym, pop.triangles, 10, 10)
    pm = build_model(x, n_components=10)
    bs, ba = [], []
    from torchcranio.symmetry.plane import align_symmetry_plane

    for subj in x:
        s = procrustes_align(align_symmetry_plane(subj, fm.sym)[0], fm.mean, scale=False)
        b1, b2 = fm.project(s)
        bs.append(b1.numpy())
        ba.append(b2.numpy())
    bs, ba = np.array(bs), np.array(ba)
    bp = np.array([pm.project(procrustes_align(s, pm.mean, scale=False)).numpy() for s in x])
    feats = {
        "PCA 10": bp,
        "Sym 10": bs,
        "Asym 10": ba,
        "Sym 5 + Asym 5": np.c_[bs[:, :5], ba[:, :5]],
    }
    print("\nAge classification (linear SVM, 10-fold CV, 4 groups)")
    print("| features | precision | recall | F-score |\n|---|---|---|---|")
    for name, f in feats.items():
        clf = make_pipeline(StandardScaler(), LinearSVC(C=1.0, max_iter=20000))
        pred = cross_val_predict(clf, f, group, cv=10)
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
        bench_build(200, 45, repeats=1)
        bench_generalisation(30, 5, [4, 8])
        bench_compactness(40, [4, 8])
        bench_completion(40, 10)
        bench_age(200)
    else:
        bench_build(1212, 107, repeats=1)
        bench_generalisation(50, 10, [2, 4, 8, 10])
        bench_compactness(50, [2, 4, 8, 10])
        bench_completion(80, 10)
        bench_age(400)
    print("\n| case | ours | peer | ratio |\n|---|---|---|---|")
    for r in ROWS:
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
