"""Orthogonal profile models (thesis ch. 3): speed, accuracy, model quality and classification.

    python benchmarks/profiles.py [--quick] [--n N] [--plot PATH]

Prints four tables:

1. Speed: ours | peer/baseline | ratio, medians of repeats -- the three outlines of a
   10 000-vertex head (OpenCV raster vs the §3.1.1 min/max sweep), side-profile models of 1 000
   heads (our GPA + PCA vs our GPA + scikit-learn PCA), 2D CPD correspondence of one profile (ours
   vs pycpd), and profile landmarks / resampling per outline (no peer).
2. Accuracy: outline error against the exact silhouettes of an ellipsoid (raster vs sweep) and
   the median profile-landmark error on synthetic heads.
3. Model quality (Figs. 3.3-3.4): compactness, generalisation and specificity of side-profile
   models for subdivision / TPS / CPD correspondence x GPA / ECN alignment (scale-normalised).
4. Sex and four-group age classification (Tables 3.1-3.2): an SVM on each model's coefficients,
   10-fold cross-validation, per view and for the joint model.

Every number comes from a synthetic population (torchcranio.synthetic), so no data is needed.
The machine is shared: timings are wall-clock medians with the process's CPU time beside them
(close to what an idle core would take), and torch runs on one thread (several OpenMP threads on
two busy cores make small solves hundreds of times slower).
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch
import trimesh

from torchcranio.building.profile import build_joint_profile_model, build_profile_model
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.metrics.model import compactness, generalisation, specificity
from torchcranio.profiles import (
    VIEWS,
    align_profiles,
    cpd_correspondence,
    extract_profiles,
    landmark_positions,
    profile_landmarks,
    profile_layout,
    resample_profile,
    tps_correspondence,
)
from torchcranio.synthetic import population

torch.set_num_threads(1)


def median_time(fn, repeats: int) -> tuple[float, float]:
    """Median wall-clock and median CPU time (this process) of ``fn``, seconds."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(wall)), float(np.median(cpu))


def row(case: str, ours: tuple[float, float], peer: tuple[float, float] | None) -> None:
    """One table row: wall-clock medians, with CPU time (what an idle core would take)."""

    def cell(t: tuple[float, float]) -> str:
        return f"{t[0]:.3g} s (CPU {t[1]:.3g} s)"

    peer_s = "—" if peer is None else cell(peer)
    ratio = "—" if peer is None else f"{peer[0] / ours[0]:.2f}x"
    print(f"| {case} | {cell(ours)} | {peer_s} | {ratio} |")


def ellipse_error(points: np.ndarray, a: float, b: float) -> np.ndarray:
    f = (points[:, 0] / a) ** 2 + (points[:, 1] / b) ** 2 - 1.0
    return np.abs(f / np.hypot(2 * points[:, 0] / a**2, 2 * points[:, 1] / b**2))


def pycpd_once(source: np.ndarray, target: np.ndarray, beta: float, lam: float) -> None:
    from pycpd import DeformableRegistration

    # pycpd works in the caller's units: normalise both sets as ours does internally.
    mu, scale = target.mean(0), np.sqrt(((target - target.mean(0)) ** 2).sum(1).mean())
    reg = DeformableRegistration(
        X=(target - mu) / scale,
        Y=(source - mu) / scale,
        alpha=lam,
        beta=beta,
        max_iterations=60,
        tolerance=1e-3,
    )
    reg.register()


def speed_and_accuracy(args, data) -> None:
    reps = 3 if args.quick else 5
    print(f"\n## Speed (medians; load average {os.getloadavg()[0]:.1f}; torch on one thread)\n")
    print("| case | ours | peer / baseline | ratio |\n|---|---|---|---|")
    head = population(1, seed=5, resolution=34)
    v, f, lm = head.vertices[0], head.triangles, head.template.landmarks
    t_raster = median_time(lambda: extract_profiles(v, f, lm), reps)
    t_sweep = median_time(lambda: extract_profiles(v, f, lm, method="sweep", resolution=2.0), reps)
    row(f"3 outlines of a {v.shape[0]}-vertex head: raster vs sweep", t_raster, t_sweep)

    side = data["profiles"]["sub"]["side"]
    model = build_profile_model(side, view="side", align="gpa", scale=False)
    gen = torch.Generator().manual_seed(0)
    many = model.sample(1000, generator=gen).double()
    many = many + 0.3 * torch.randn(many.shape, generator=gen, dtype=many.dtype)

    def peer_build() -> None:
        from sklearn.decomposition import PCA

        aligned = generalized_procrustes(many, scale=True).aligned
        PCA(svd_solver="full").fit(aligned.reshape(1000, -1).numpy())

    t_ours = median_time(lambda: build_profile_model(many, view="side", align="gpa"), reps)
    row(
        "side model of 1 000 profiles: GPA + PCA vs GPA + sklearn PCA",
        t_ours,
        median_time(peer_build, reps),
    )
    joint = data["models"]["joint"]
    jsample = joint.split(joint.sample(1000, generator=gen))
    t_joint = median_time(lambda: build_joint_profile_model(jsample), reps)
    row("joint 3-view model of 1 000 heads (3D GPA + PCA)", t_joint, None)

    outline = data["outlines"][0]["side"]
    lay = data["layouts"]["side"]
    t_lm = median_time(lambda: profile_landmarks(outline), reps)
    row("side landmarks (disc operator) per outline", t_lm, None)
    marks = profile_landmarks(outline)
    row(
        "resample one side outline (ellipse rays + arc length)",
        median_time(lambda: resample_profile(outline, marks, layout=lay), reps),
        None,
    )
    template = data["template"]
    row(
        "TPS correspondence per side outline",
        median_time(lambda: tps_correspondence(outline, template, lay, marks), reps),
        None,
    )
    t_cpd = median_time(lambda: cpd_correspondence(outline, template, lay, marks), reps)
    try:
        import pycpd  # noqa: F401

        from torchcranio.outlines.extraction import _canonical_order, _even_spacing

        dense = _even_spacing(_canonical_order(outline.numpy()), 1.0)
        src = template.numpy() - template.numpy().mean(0) + dense.mean(0)
        t_peer = median_time(lambda: pycpd_once(src, dense, 0.3, 2.0), reps)
    except ImportError:
        t_peer = None
    row("2D non-rigid CPD per side outline: ours vs pycpd", t_cpd, t_peer)

    print("\n## Accuracy\n")
    print("| case | raster (ours) | sweep (§3.1.1) | ratio |\n|---|---|---|---|")
    s = trimesh.creation.icosphere(subdivisions=5)
    axes = np.array([70.0, 90.0, 100.0])
    ell = s.vertices * axes
    for res_r, res_s in ((0.25, 2.0), (0.5, 3.0)):
        er, es = [], []
        raster = extract_profiles(ell, s.faces, resolution=res_r)
        sweep = extract_profiles(ell, s.faces, method="sweep", resolution=res_s)
        for view, (i, j) in VIEWS.items():
            er.append(ellipse_error(raster[view].numpy(), axes[i], axes[j]))
            es.append(ellipse_error(sweep[view].numpy(), axes[i], axes[j]))
        er_m, es_m = float(np.mean(np.concatenate(er))), float(np.mean(np.concatenate(es)))
        print(
            f"| mean outline error, 10 242-vertex ellipsoid, pixel {res_r} mm / step {res_s} mm "
            f"| {er_m:.3f} mm | {es_m:.3f} mm | {es_m / er_m:.1f}x |"
        )
    errs = data["landmark_errors"]
    flat = np.concatenate(list(errs.values()))
    print(
        f"\nProfile landmarks on {len(data['outlines'])} synthetic heads, median error "
        f"{np.median(flat):.2f} mm over all (per landmark, mm):"
    )
    print("| " + " | ".join(errs) + " |")
    print("|" + "---|" * len(errs))
    print("| " + " | ".join(f"{np.median(e):.2f}" for e in errs.values()) + " |")


def model_quality(args, data) -> dict:
    print("\n## Side-profile model quality (scale-normalised; mm)\n")
    ks = [1, 3, 5, 10]
    head = "| correspondence | align | " + " | ".join(f"compact. k={k}" for k in ks)
    head += " | " + " | ".join(f"general. k={k}" for k in ks[1:])
    head += " | " + " | ".join(f"specif. k={k}" for k in ks[1:]) + " |"
    print(head)
    print("|" + "---|" * (2 + len(ks) + 2 * (len(ks) - 1)))
    lay = data["layouts"]["side"]
    curves = {}
    gen = torch.Generator().manual_seed(1)
    for corr in ("sub", "tps", "cpd"):
        x = data["profiles"][corr]["side"]
        for align in ("gpa", "ecn"):
            aligned = align_profiles(x, lay, align, scale=True)
            model = build_profile_model(aligned, view="side", align=None, layout=lay)
            comp = compactness(model)
            kmax = min(20, x.shape[0] - 2)
            gen_c = generalisation(aligned, max_components=kmax, align=None)
            spec = specificity(
                model,
                aligned,
                n_samples=200 if args.quick else 500,
                max_components=kmax,
                generator=gen,
            )
            curves[(corr, align)] = (comp[:kmax], gen_c, spec)
            cells = [f"{float(comp[k - 1]):.3f}" for k in ks]
            cells += [f"{float(gen_c[k - 1]):.2f}" for k in ks[1:]]
            cells += [f"{float(spec[k - 1]):.2f}" for k in ks[1:]]
            name = {"sub": "subdivision", "tps": "TPS", "cpd": "CPD"}[corr]
            print(f"| {name} | {align.upper()} | " + " | ".join(cells) + " |")
    return curves


def classification(args, data) -> None:
    from sklearn.metrics import precision_recall_fscore_support
    from sklearn.model_selection import StratifiedKFold, cross_val_predict
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    pop = data["population"]
    sex = pop.sex.numpy()
    age = pop.age.numpy()
    groups = np.digitize(age, [12.0, 22.0, 61.0])  # 0-11, 12-21, 22-60, over 60
    print("\n## Sex and age classification: SVM on model coefficients, 10-fold CV\n")
    print("| model | sex precision | sex recall | sex F | age precision | age recall | age F |")
    print("|---|---|---|---|---|---|---|")
    prof = data["profiles"]["sub"]
    feats = {}
    for view in ("top", "front", "side"):
        m = build_profile_model(prof[view], view=view, align="gpa", scale=False, n_components=20)
        feats[view] = m.project(m.align_profile(prof[view])).numpy()
    joint = build_joint_profile_model(prof, scale=False, n_components=20)
    feats["joint"] = joint.project(joint.align_profiles(prof)).numpy()
    folds = 10 if len(sex) >= 100 else 5
    for name, x in feats.items():
        cells = []
        for y in (sex, groups):
            clf = make_pipeline(StandardScaler(), SVC(kernel="rbf", C=10.0, gamma="scale"))
            cv = StratifiedKFold(folds, shuffle=True, random_state=0)
            pred = cross_val_predict(clf, x, y, cv=cv)
            p, r, f, _ = precision_recall_fscore_support(
                y, pred, average="weighted", zero_division=0
            )
            cells += [f"{p:.2f}", f"{r:.2f}", f"{f:.2f}"]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print(
        f"\n({len(sex)} synthetic heads, {folds}-fold stratified CV, unscaled GPA, 20 components)"
    )


def plot(curves: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.5))
    titles = ("compactness (higher is better)", "generalisation, mm", "specificity, mm")
    colours = {"sub": "tab:blue", "tps": "tab:green", "cpd": "tab:red"}
    for (corr, align), values in curves.items():
        style = "-" if align == "gpa" else "--"
        for ax, v in zip(axs, values):
            k = np.arange(1, len(v) + 1)
            ax.plot(k, v.numpy(), style, color=colours[corr], label=f"{corr} / {align.upper()}")
    for ax, t in zip(axs, titles):
        ax.set_title(t)
        ax.set_xlabel("number of components")
    axs[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    print(f"\nplot written to {path}")


def prepare(args) -> dict:
    t0 = time.perf_counter()
    pop = population(args.n, seed=2024)
    lm = pop.template.landmarks
    outlines = [extract_profiles(pop.vertices[i], pop.triangles, lm) for i in range(len(pop))]
    layouts = {v: profile_layout(v, 200 if v == "side" else 120) for v in VIEWS}
    marks, errors = [], {}
    for i, o in enumerate(outlines):
        m = profile_landmarks(o["side"])
        marks.append(m)
        truth = landmark_positions(lm, pop.vertices[i].numpy())
        for name, p in m.items():
            if name in truth:
                err = float(np.linalg.norm(p.numpy() - truth[name][[2, 1]]))
                errors.setdefault(name, []).append(err)
    sub = {
        v: torch.stack(
            [
                resample_profile(o[v], marks[i] if v == "side" else None, layout=layouts[v])
                for i, o in enumerate(outlines)
            ]
        )
        for v in VIEWS
    }
    lay = layouts["side"]
    template = generalized_procrustes(sub["side"], scale=False).mean
    tps = torch.stack(
        [tps_correspondence(o["side"], template, lay, marks[i]) for i, o in enumerate(outlines)]
    )
    cpd = torch.stack(
        [cpd_correspondence(o["side"], template, lay, marks[i]) for i, o in enumerate(outlines)]
    )
    joint = build_joint_profile_model(sub, scale=False)
    print(
        f"prepared {args.n} synthetic heads in {time.perf_counter() - t0:.0f} s "
        f"(load average {os.getloadavg()[0]:.1f})"
    )
    return {
        "population": pop,
        "outlines": outlines,
        "layouts": layouts,
        "landmark_errors": errors,
        "template": template,
        "profiles": {"sub": sub, "tps": {"side": tps}, "cpd": {"side": cpd}},
        "models": {"joint": joint},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="40 heads, fewer repeats")
    parser.add_argument("--n", type=int, default=None, help="number of synthetic heads (100)")
    parser.add_argument("--plot", default=None, help="write the model-quality plot (PNG) here")
    args = parser.parse_args()
    if args.n is None:
        args.n = 40 if args.quick else 100
    data = prepare(args)
    speed_and_accuracy(args, data)
    curves = model_quality(args, data)
    classification(args, data)
    if args.plot:
        plot(curves, args.plot)


if __name__ == "__main__":
    main()
