"""The ear model (thesis §6.3): four variants on a synthetic ear collection with ground truth.

Variants (thesis §6.3): (i) bootstrapped on the training sets, (ii) a single pass, (iii)
Initial-v1 (the 20-mesh model, each test set through steps A-C), (iv) Initial-v2 (the 20-mesh
model, fitting only). Measured on the test sets:

- landmark error (px): mean 2D distance between the reconstruction's projected landmarks and
  the test landmarks, (i)-(iii) through A-C (λ = ``--test-stiffness``), (iv) through A; and, for
  every model, through A only (the model as a fitting prior);
- fitting consistency (px): on the test pairs, the reconstruction from view 1, posed into view 2
  by the SOP camera fitted to it (scale compensated), mean landmark error in view 2;
- 3D shape error (mm): the reconstruction against its true 3D ear after a similarity alignment;
- model quality against the true held-out 3D ears: compactness, generalisation and
  specificity at m components;
- speed: seconds per augmentation round, the whole bootstrap.

- merges (§6.3.4, Fig. 6.13): seam editing, smoothing only and free-form editing, each with the
  closed-form ring alignment and the trimmed point-to-plane ICP: seam gap, seam-band dihedral
  angles against the head's own, ear change beyond 2 rings (``--merge-only``, ``--image``).

Run: ``python benchmarks/ear.py`` (7 055-vertex ears, 500 + 100 sets) or ``--quick``.
Timings are wall clock on whatever machine runs it, printed with the load average. No peer
implements this pipeline, so the speed section times each step of a round against the same
equations solved without sharing across the batch (the library's earlier form: the EM loop in
vertex space, every image's mesh through the LB solves, z solved, GPA refitting an expanded
mean), and checks that both give the same meshes.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

import torchcranio
from torchcranio.building.ear import augment_landmark_sets, pose_meshes
from torchcranio.camera import estimate_scaled_orthographic
from torchcranio.fitting import fit_landmarks_2d
from torchcranio.geometry.procrustes import procrustes
from torchcranio.metrics import compactness, specificity
from torchcranio.synthetic import ear_collection


def _aligned(src: torch.Tensor, dst: torch.Tensor) -> torch.Tensor:
    """Align src (B, N, 3) by a similarity onto dst (B, N, 3) (images carry no scale)."""
    R, s, t = procrustes(src, dst, scale=True)
    return s[:, None, None] * src @ R.transpose(1, 2) + t[:, None]


def shape_error(rec: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """(B,) mean vertex distance (mm) after similarity alignment."""
    return (_aligned(rec, true) - true).norm(dim=-1).mean(-1)


def reconstruct(model, x2d, ids, steps: bool, stiffness: float):
    return augment_landmark_sets(
        model,
        x2d,
        ids,
        fit=fit_landmarks_2d,
        n_components=min(40, model.n_components),
        stiffness=stiffness,
        denoise=steps,
        edit=steps,
    )


def consistency(out, x2d, pairs, ids) -> float:
    """View 1's shape posed into view 2 by a linear SOP camera (scale compensated)."""
    i, j = pairs[:, 0], pairs[:, 1]
    shape = out.meshes[i][:, ids]
    cam = estimate_scaled_orthographic(x2d[j], shape)
    proj = pose_meshes(shape, cam.R, cam.s, cam.t)[..., :2]
    return float((proj - x2d[j]).norm(dim=-1).mean())


def model_quality(model, held_out: torch.Tensor, ms: list[int]) -> dict[str, list[float]]:
    mean = model.mean.detach().double()
    x = _aligned(held_out, mean.expand_as(held_out))
    basis = model.components.detach().double().reshape(model.n_components, -1)
    d = (x - mean).reshape(len(x), -1)
    comp = compactness(model)
    spec = specificity(model, x, n_samples=200, generator=torch.Generator().manual_seed(0))
    gen = []
    for m in ms:
        rec = (d @ basis[:m].T) @ basis[:m]
        gen.append(float((rec - d).reshape(x.shape).norm(dim=-1).mean()))
    return {
        "compactness": [float(comp[m - 1]) for m in ms],
        "generalisation_mm": gen,
        "specificity_mm": [float(spec[m - 1]) for m in ms],
    }


def merge_benchmark(ear_model, head_resolution: int, edit_rings: int = 2) -> None:
    """The merge of §6.2 on a synthetic head model: seam gap, smoothness, ear change."""
    from torchcranio.synthetic import head_template, population

    h = head_template(head_resolution)
    heads = population(30, seed=5, resolution=head_resolution)
    base = torchcranio.build_model(heads.vertices, h.triangles, n_components=8)
    head = torchcranio.LinearModel(
        base.mean, base.components, base.stddev, triangles=h.triangles, sym=h.sym,
        dtype=torch.float64,
    )  # fmt: skip
    t0 = time.perf_counter()
    merged, r = torchcranio.merge_ear_model(
        head, ear_model.truncate(min(10, ear_model.n_components)),
        ear_region=h.regions["ear_r"], return_report=True, edit_rings=edit_rings,
    )  # fmt: skip
    dt = time.perf_counter() - t0
    print(
        f"\nmerge: head {head.n_vertices} vertices ({head.n_components} components), ear "
        f"{ear_model.n_vertices} (10 components) -> {merged.n_vertices} vertices, "
        f"{merged.n_components} components from {r.n_samples} samples in {dt:.1f} s"
    )
    print(
        f"seam gap {r.seam_gap_mm:.4f} mm after eq. 6.7 (rigid alignment alone: "
        f"{r.rigid_gap_mm:.2f} mm); ear change beyond 2 rings {r.ear_change_mm:.2f} mm; "
        f"95th-percentile dihedral angle on the seam band {r.seam_dihedral_deg:.1f}° (rigid + "
        f"fairing only: {r.rigid_dihedral_deg:.1f}°; plain head, all edges: "
        f"{r.head_dihedral_deg:.1f}°); generalisation to fresh merged samples "
        f"{r.generalisation_mm:.4f} mm vs training {r.training_mm:.4f} mm"
    )
    print(f"seam-band dihedral p50 / p95 / p99 {_q(r.seam_dihedral_percentiles)}° (head's own "
          f"{_q(r.head_dihedral_percentiles)}°); {_template_band(head, ear_model, h)}")  # fmt: skip


def _q(values) -> str:
    return " / ".join(f"{v:.1f}" for v in values)


def _template_band(head, ear_model, h) -> str:
    """The joint template's own seam band: dihedral percentiles and folded strip triangles."""
    from torchcranio.building.merge import Merger, dihedral_angles, joint_template

    hm = head.mean.detach().double().numpy()
    em = ear_model.mean.detach().double().numpy()
    hf, hs = head.triangles.numpy(), head.sym.numpy()
    j = joint_template(hm, hf, hs, h.regions["ear_r"], em, ear_model.triangles)
    x, f = j.vertices.numpy(), j.triangles.numpy()
    ang, edges = dihedral_angles(x, f)
    ring = Merger(j, hm, em, hf, hs).ring_distance
    band = ang[(ring[edges] <= 2).all(1)]
    # A strip triangle folds back over the ear when it meets an ear face at more than 90°.
    ear = set(j.ear_ids["right"].tolist()) | set(j.ear_ids["left"].tolist())
    loop = np.isin(edges, list(ear)).all(1) & (ring[edges] == 1).all(1)
    return (
        f"joint template seam band p50 / p95 / max {_q(np.percentile(band, (50, 95, 100)))}°, "
        f"{int((ang[loop] > 90).sum())} of {int(loop.sum())} ear-boundary edges folded (> 90°)"
    )


# --- speed: one round, shared operators against the same steps without sharing ---------------


def _unshared_denoise(mean, fitted, f, beta=6.0, lam=2.0, stiffness=1.0, n_iter=5):
    """Step (B) without sharing across the batch.

    The EM loop in vertex space (a (B, N, 3) product per iteration) and the LB projection
    solved for all 3B columns.
    """
    from torchcranio.building.ear import _nystrom_basis
    from torchcranio.geometry import SparseLeastSquares, cotangent_laplacian

    y = mean.double()
    d = fitted.double() - y
    Q, g = _nystrom_basis(y, beta, 400, 0)
    coef = torch.einsum("nk,bnd->bkd", Q, d)
    n = y.shape[0]
    sigma2 = d.square().sum((1, 2)) / (3 * n)
    for _ in range(n_iter):
        filt = g[None] / (g[None] + lam * sigma2[:, None])
        moved = torch.einsum("nk,bkd->bnd", Q, coef * filt[..., None])
        sigma2 = ((d - moved).square().sum((1, 2)) / (3 * n)).clamp_min(1e-12)
    L = cotangent_laplacian(y, f)
    solver = SparseLeastSquares(L, torch.arange(n), lam=stiffness)
    return solver.solve(y.expand_as(fitted), y + moved)


def _unshared_edit(posed, f, ids, x2d, stiffness, mean):
    """Step (C) without sharing: eq. 6.5 solved for every image's x, y and anchored z."""
    from torchcranio.geometry import CoordinateLeastSquares, cotangent_laplacian, selection_matrix

    n, m = posed.shape[1], ids.numel()
    L = cotangent_laplacian(mean, f)
    anchor = selection_matrix(ids[None], n, torch.full((1, m), 1.0 / m))
    solver = CoordinateLeastSquares(L, [ids, ids, anchor], lam=stiffness)
    z = posed[:, ids, 2].mean(-1, keepdim=True)
    return solver.solve(posed, [x2d[..., 0], x2d[..., 1], z])


def _unshared_gpa(x, n_iter):
    """Similarity GPA refitting every shape to an expanded copy of the mean each iteration."""
    from torchcranio.geometry.procrustes import _similarity

    mean = x[0]
    for _ in range(n_iter):
        r, s, t = _similarity(x, mean.expand_as(x), None, True)
        mean = (s[:, None, None] * (x @ r.transpose(1, 2)) + t[:, None]).mean(0)
    return mean


def speed_benchmark(c, k: int = 10, stiffness: float = 1.0, repeats: int = 2) -> None:
    """Steps of one round (K, λ) over all training sets: shared operators against unshared."""
    from torchcranio.building.ear import (
        _model,
        denoise_ears,
        denoise_operator,
        edit_operator,
        edit_to_landmarks,
        initial_ear_model,
    )
    from torchcranio.geometry import cotangent_laplacian
    from torchcranio.geometry.gpa import generalized_procrustes

    ids, f, x2d = c.landmark_ids, c.triangles, c.train_landmarks_2d
    model = initial_ear_model(c.meshes, f, ids)
    fit = fit_landmarks_2d(model, x2d, ids, n_components=k, prior=2.25)
    with torch.no_grad():
        fitted = model(fit.coeffs)
    mean = model.mean.detach().double()
    posed = pose_meshes(fitted, fit.R, fit.s, fit.t)

    def ours_denoise():
        L = cotangent_laplacian(mean, f)
        return denoise_ears(mean, fitted, f, operator=denoise_operator(mean, f, laplacian=L))

    def ours_edit():
        H = edit_operator(cotangent_laplacian(mean, f), ids, stiffness)
        return edit_to_landmarks(posed, f, ids, x2d, stiffness, influence=H)

    shapes = torch.cat([c.meshes, fitted])
    n_gpa = generalized_procrustes(shapes, scale=True).iterations
    steps = {
        "fit (A)": (
            lambda: fit_landmarks_2d(model, x2d, ids, n_components=k, prior=2.25),
            None,
        ),
        "denoise (B)": (ours_denoise, lambda: _unshared_denoise(mean, fitted, f)),
        "edit (C)": (ours_edit, lambda: _unshared_edit(posed, f, ids, x2d, stiffness, mean)),
        "GPA (build)": (
            lambda: generalized_procrustes(shapes, scale=True),
            lambda: _unshared_gpa(shapes, n_gpa + 1),
        ),
        "GPA + PCA (build)": (lambda: _model(shapes, f, ids, True, None, {}), None),
    }
    # The two forms agree (same equations, exact rewrites).
    diff_b = float((ours_denoise() - _unshared_denoise(mean, fitted, f)).abs().max())
    diff_c = float((ours_edit() - _unshared_edit(posed, f, ids, x2d, stiffness, mean)).abs().max())
    load0 = os.getloadavg()
    print(
        f"\nspeed: one round (K={k}, λ={stiffness}) over {len(x2d)} sets of "
        f"{c.template.n_vertices}-vertex ears, {torch.get_num_threads()} threads; best of "
        f"{repeats}; load average before {load0[0]:.1f}"
    )
    print("| step | shared (s) | unshared (s) | ratio |\n|---|---|---|---|")
    total = 0.0
    for name, (ours, peer) in steps.items():
        t_ours = best_of(ours, repeats)
        if name != "GPA (build)":
            total += t_ours
        if peer is None:
            print(f"| {name} | {t_ours:.2f} | - | - |")
        else:
            t_peer = best_of(peer, repeats)
            print(f"| {name} | {t_ours:.2f} | {t_peer:.2f} | {t_peer / t_ours:.1f}x |")
    print(f"| round (fit + denoise + edit + build) | {total:.2f} | | |")
    print(
        f"max difference shared vs unshared: denoise {diff_b:.1e} mm, edit {diff_c:.1e} px; "
        f"load average after {os.getloadavg()[0]:.1f}"
    )


def best_of(fn, repeats: int) -> float:
    """Best wall time (s) of ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


# --- merge comparison: methods and alignments (thesis §6.3.4, Fig. 6.13) ----------------------


def _head_model(resolution: int):
    from torchcranio.synthetic import head_template, population

    h = head_template(resolution)
    heads = population(30, seed=5, resolution=resolution)
    base = torchcranio.build_model(heads.vertices, h.triangles, n_components=8)
    head = torchcranio.LinearModel(
        base.mean, base.components, base.stddev, triangles=h.triangles, sym=h.sym,
        dtype=torch.float64,
    )  # fmt: skip
    return h, head


def merge_comparison(ear_model, head_resolution: int, image: str | None, n_samples: int) -> None:
    """Compare every merge method with both alignments, and picture one sample (Fig. 6.13).

    Prints the seam gap, the seam-band dihedral angles against the head's own and the ear
    change beyond 2 rings.
    """
    from torchcranio.building.merge import MERGE_METHODS

    h, head = _head_model(head_resolution)
    ear = ear_model.truncate(min(10, ear_model.n_components))
    print(
        f"\nmerge comparison: head {head.n_vertices} vertices ({head.n_components} components), "
        f"ear {ear.n_vertices} ({ear.n_components} components), {n_samples} samples each"
    )
    print(
        "| alignment | method | seam gap max (mm) | rigid gap median / max (mm) | ear change "
        "beyond 2 rings (mm) | seam-band dihedral p50 / p95 / p99 (°) | generalisation − "
        "training (mm) | time (s) |\n|---|---|---|---|---|---|---|---|"
    )
    head_q = None
    for alignment in ("ring", "icp"):
        for method in MERGE_METHODS:
            t0 = time.perf_counter()
            _, r = torchcranio.merge_ear_model(
                head, ear, ear_region=h.regions["ear_r"], n_samples=n_samples,
                return_report=True, method=method, alignment=alignment,
            )  # fmt: skip
            dt = time.perf_counter() - t0
            q = " / ".join(f"{v:.1f}" for v in r.seam_dihedral_percentiles)
            head_q = " / ".join(f"{v:.1f}" for v in r.head_dihedral_percentiles)
            print(
                f"| {alignment} | {method} | {r.seam_gap_mm:.3f} | {r.rigid_gap_median_mm:.2f} / "
                f"{r.rigid_gap_mm:.2f} | {r.ear_change_mm:.2f} | {q} | "
                f"{r.generalisation_mm - r.training_mm:.4f} | {dt:.1f} |"
            )
    print(f"(plain head mean, all edges: dihedral p50 / p95 / p99 {head_q}°)")
    if image is not None:
        merge_picture(ear, head_resolution, image)


def merge_picture(ear, head_resolution: int, image: str) -> None:
    """Picture the merges of one sample (thesis Fig. 6.13), coloured by the ear's change.

    Of 16 random (head, ear) samples at 2 SD, the one with the largest rigid gap; columns: plain
    head, rigid alignment, smoothing only, free-form editing, seam editing (eq. 6.7) + fairing;
    rows: three views of the right ear. Red shows each vertex's distance from its rigidly aligned
    position (0 to 2 mm).
    """
    from torchcranio.building.merge import MERGE_METHODS, Merger, joint_template
    from torchcranio.rendering import image_grid, render, save_png, view_rotation

    h, head = _head_model(head_resolution)
    hm = head.mean.detach().double().numpy()
    em = ear.mean.detach().double().numpy()
    hf, hs = head.triangles.numpy(), head.sym.numpy()
    joint = joint_template(hm, hf, hs, h.regions["ear_r"], em, ear.triangles)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        heads = head(2.0 * torch.randn(16, head.n_components, generator=g, dtype=torch.float64))
        ears = ear(2.0 * torch.randn(16, ear.n_components, generator=g, dtype=torch.float64))
    heads, ears = heads.numpy(), ears.numpy()
    mergers = {m: Merger(joint, hm, em, hf, hs, method=m) for m in MERGE_METHODS}
    worst = int(mergers["seam"].merge(heads, ears)["rigid_gap"][:16].max(-1).argmax())
    heads, ears = heads[worst : worst + 1], ears[worst : worst + 1]
    columns = {}
    for method, merger in mergers.items():
        out = merger.merge(heads, ears)
        columns[method] = out["merged"][0]
        columns["rigid"] = out["rigid"][0]
        gap = float(out["rigid_gap"][0].max())
    grey = torch.tensor([0.8, 0.8, 0.8], dtype=torch.float64)
    red = torch.tensor([0.9, 0.1, 0.1], dtype=torch.float64)

    def colours(x):
        d = torch.from_numpy(x - columns["rigid"]).norm(dim=-1).clamp(max=2.0)[:, None] / 2.0
        return (1 - d) * grey + d * red

    f = joint.triangles.numpy()
    ear_ids = joint.ear_ids["right"].numpy()
    rows = []
    for v in ("right", (-60.0, 10.0), (-120.0, 10.0)):
        pts = columns["rigid"][ear_ids] @ view_rotation(v).T
        lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
        c, half = (lo + hi) / 2, 0.62 * float((hi - lo).max())
        bounds = (c[0] - half, c[0] + half, c[1] - half, c[1] + half)
        row = [render(heads[0], hf, view=v, size=220, bounds=bounds)]
        row.append(render(columns["rigid"], f, view=v, size=220, bounds=bounds))
        for key in ("smoothing", "free_form", "seam"):
            x = columns[key]
            row.append(render(x, f, view=v, size=220, bounds=bounds, colors=colours(x)))
        rows.append(row)
    save_png(image_grid(rows), image)
    print(
        f"wrote {image}: sample {worst} of 16 (rigid gap {gap:.2f} mm); columns plain head, rigid "
        "alignment, smoothing only, free-form editing, seam editing (eq. 6.7) + fairing; red: "
        "distance from the rigid position, 0-2 mm"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="1 531-vertex ears, 120 + 40 sets")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--test-stiffness", type=float, default=1.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--merge-only", action="store_true", help="only the merges (initial model)")
    ap.add_argument("--speed-only", action="store_true", help="only the per-step speed")
    ap.add_argument("--image", default=None, help="PNG of the merge comparison")
    ap.add_argument("--picture-only", action="store_true", help="only the merge picture")
    ap.add_argument(
        "--merge-bootstrapped", action="store_true", help="only the merge of the bootstrapped model"
    )
    args = ap.parse_args()
    if args.quick:
        c = ear_collection(args.seed, n_train=120, n_test=40, n_pairs=10, spacing=1.2)
    else:
        c = ear_collection(args.seed)
    ids = c.landmark_ids
    head_res = 12 if args.quick else 20
    if args.merge_only:
        from torchcranio.building.ear import initial_ear_model

        initial = initial_ear_model(c.meshes, c.triangles, ids)
        for rings in (2, 4):
            print(f"\nedit region: {rings} rings around the seam")
            merge_benchmark(initial, head_res, rings)
        merge_comparison(initial, head_res, args.image, 48)
        return
    if args.picture_only:
        from torchcranio.building.ear import initial_ear_model

        merge_picture(initial_ear_model(c.meshes, c.triangles, ids), head_res, args.image)
        return
    if args.merge_bootstrapped:
        boot = torchcranio.build_ear_model(
            c.meshes, c.train_landmarks_2d, c.triangles, ids, max_rounds=args.rounds
        )
        merge_benchmark(boot.model, head_res)
        return
    speed_benchmark(c)
    if args.speed_only:
        return
    v = c.template.n_vertices
    n_train, n_test = len(c.train_landmarks_2d), len(c.test_landmarks_2d)
    print(f"ear collection: {v} vertices, {len(c.meshes)} meshes, {n_train} + {n_test} sets")
    t0 = time.perf_counter()
    boot = torchcranio.build_ear_model(
        c.meshes, c.train_landmarks_2d, c.triangles, ids, max_rounds=args.rounds
    )
    t_boot = time.perf_counter() - t0
    single = torchcranio.build_ear_model(
        c.meshes, c.train_landmarks_2d, c.triangles, ids, max_rounds=1
    )
    for h in boot.history:
        print(
            f"round {h.round}: K={h.n_components} λ={h.stiffness} fit {h.fit_error_px:.3f} px, "
            f"denoised {h.denoised_error_px:.3f}, edited {h.edited_error_px:.3f}; "
            f"{h.seconds:.1f} s for {n_train} sets"
        )
    print(f"bootstrap: {len(boot.history)} rounds in {t_boot:.1f} s")
    x2d, pairs = c.test_landmarks_2d, c.test_pairs
    n_unique = n_test - len(pairs)
    held_out = c.test_ears[:n_unique]
    variants = {
        "(i) bootstrapped": (boot.model, True),
        "(ii) single pass": (single.model, True),
        "(iii) Initial-v1": (boot.initial, True),
        "(iv) Initial-v2": (boot.initial, False),
    }
    ms = [m for m in (5, 10, 19) if m <= boot.initial.n_components]
    print(
        "\n| variant | landmark error (px) | fit only (px) | consistency (px) | 3D error (mm) |"
        " generalisation (mm) | specificity (mm) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, (model, steps) in variants.items():
        out = reconstruct(model, x2d, ids, steps, args.test_stiffness)
        fit_only = reconstruct(model, x2d, ids, False, args.test_stiffness)
        q = model_quality(model, held_out, ms)
        gen = " / ".join(f"{g:.2f}" for g in q["generalisation_mm"])
        spec = " / ".join(f"{s:.2f}" for s in q["specificity_mm"])
        print(
            f"| {name} | {float(out.edited_error.mean()):.2f} | "
            f"{float(fit_only.fit_error.mean()):.2f} | {consistency(out, x2d, pairs, ids):.2f} | "
            f"{float(shape_error(out.meshes, c.test_ears).mean()):.2f} | {gen} | {spec} |"
        )
    print(f"(generalisation and specificity at m = {ms} components, against {n_unique} true ears)")
    merge_benchmark(boot.model, head_res)


if __name__ == "__main__":
    main()
