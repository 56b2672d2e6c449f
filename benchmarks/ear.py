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

Run: ``python benchmarks/ear.py`` (7 055-vertex ears, 500 + 100 sets) or ``--quick``.
Timings are wall clock on whatever machine runs it; no peer implements this pipeline.
"""

from __future__ import annotations

import argparse
import time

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


def merge_benchmark(ear_model, head_resolution: int, edit_rings: int = 4) -> None:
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


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="1 531-vertex ears, 120 + 40 sets")
    ap.add_argument("--seed", type=int, default=101)
    ap.add_argument("--test-stiffness", type=float, default=1.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--merge-only", action="store_true", help="only the merge (initial model)")
    args = ap.parse_args()
    if args.quick:
        c = ear_collection(args.seed, n_train=120, n_test=40, n_pairs=10, spacing=1.2)
    else:
        c = ear_collection(args.seed)
    ids = c.landmark_ids
    if args.merge_only:
        from torchcranio.building.ear import initial_ear_model

        for rings in (2, 4):
            print(f"\nedit region: {rings} rings around the seam")
            merge_benchmark(
                initial_ear_model(c.meshes, c.triangles, ids), 12 if args.quick else 20, rings
            )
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
    merge_benchmark(boot.model, 12 if args.quick else 20)


if __name__ == "__main__":
    main()
