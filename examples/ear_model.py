"""An ear model from 20 meshes and many 2D landmark sets, merged into a head model (thesis ch. 6).

A synthetic ear collection (20 meshes of 10 subjects, landmark sets of other ears under random
scaled orthographic cameras) grows an ear model by augmentation (``build_ear_model``); the ear
model is then merged into a small synthetic head model (``merge_ear_model``). Writes PNGs of the
ear modes, the fitted landmarks over some test sets, and the merged head's ear from three views
next to the plain head.

    python examples/ear_model.py --quick [--out DIR]

The run checks the figures the README states for it (section "Ear model"): the augmented
model fits the test landmarks better than the 20-mesh model and within ``TEST_ERROR_PX``; the
merged model's seam gap is within 0.05 mm, the ear beyond 2 rings of the seam moves by at most
0.2 mm, and the seam band's 95th-percentile dihedral angle stays below the plain head's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

import torchcranio
from torchcranio.building.ear import augment_landmark_sets, pose_meshes
from torchcranio.fitting import fit_landmarks_2d
from torchcranio.rendering import image_grid, mode_grid, render, save_png
from torchcranio.synthetic import EAR_LANDMARK_NAMES, ear_collection, head_template, population

# Thresholds stated in the README ("Ear model": examples/ear_model.py --quick).
TEST_ERROR_PX = 1.7  # augmented model, test landmark error through the fit only
SEAM_GAP_MM = 0.05
EAR_CHANGE_MM = 0.2


def _landmark_picture(points: np.ndarray, fitted: np.ndarray, size: int = 256) -> np.ndarray:
    """White image with the marked landmarks (black) and the fitted ones (red), y up."""
    img = np.full((size, size, 3), 255, np.uint8)
    lo, hi = points.min(0) - 10, points.max(0) + 10
    scale = (size - 1) / float((hi - lo).max())
    for pts, colour in ((points, (0, 0, 0)), (fitted, (220, 30, 30))):
        px = ((pts - lo) * scale).round().astype(int)
        for x, y in px:
            y = size - 1 - y
            img[max(y - 1, 0) : y + 2, max(x - 1, 0) : x + 2] = colour
    return img


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="coarse ears, fewer sets")
    parser.add_argument("--out", default=".", help="folder for the PNGs")
    args = parser.parse_args()
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.quick:
        c = ear_collection(11, n_train=80, n_test=20, n_pairs=4, spacing=1.2)
        rounds, head_res = 2, 12
    else:
        c = ear_collection(11)
        rounds, head_res = 3, 20
    ids = c.landmark_ids
    res = torchcranio.build_ear_model(
        c.meshes,
        c.train_landmarks_2d,
        c.triangles,
        ids,
        max_rounds=rounds,
        landmark_names=EAR_LANDMARK_NAMES,
    )
    for h in res.history:
        print(
            f"round {h.round}: K={h.n_components}, λ={h.stiffness}: training landmark error "
            f"{h.fit_error_px:.2f} px after the fit, {h.edited_error_px:.2f} px after editing"
        )

    def test_error(model) -> float:
        out = augment_landmark_sets(
            model, c.test_landmarks_2d, ids, fit=fit_landmarks_2d,
            n_components=min(40, model.n_components), denoise=False, edit=False,
        )  # fmt: skip
        return float(out.fit_error.mean())

    initial, augmented = test_error(res.initial), test_error(res.model)
    print(
        f"test landmark error (fit only): 20-mesh model {initial:.2f} px, augmented {augmented:.2f}"
    )

    mode_grid(res.model, k=3, view="right", size=192, path=str(out_dir / "ear_modes.png"))
    out = augment_landmark_sets(
        res.model, c.test_landmarks_2d[:4], ids, fit=fit_landmarks_2d,
        n_components=min(40, res.model.n_components), denoise=False, edit=False,
    )  # fmt: skip
    fitted = pose_meshes(out.meshes[:, ids], out.R, out.s, out.t)[..., :2]
    pictures = [
        _landmark_picture(c.test_landmarks_2d[i].numpy(), fitted[i].numpy()) for i in range(4)
    ]
    save_png(image_grid([pictures]), str(out_dir / "ear_fitted_landmarks.png"))

    h = head_template(head_res)
    heads = population(16, seed=3, resolution=head_res)
    base = torchcranio.build_model(heads.vertices, h.triangles, n_components=4)
    head = torchcranio.LinearModel(
        base.mean, base.components, base.stddev, triangles=h.triangles, sym=h.sym,
        dtype=torch.float64,
    )  # fmt: skip
    merged, report = torchcranio.merge_ear_model(
        head, res.model.truncate(min(6, res.model.n_components)), ear_region=h.regions["ear_r"],
        n_samples=48 if args.quick else None, return_report=True,
    )  # fmt: skip
    print(
        f"merged model: {merged.n_vertices} vertices, {merged.n_components} components; seam gap "
        f"{report.seam_gap_mm:.4f} mm (rigid only {report.rigid_gap_mm:.2f} mm)"
    )
    views = ("right", (-60.0, 10.0), (-120.0, 10.0))
    rows = [
        [
            render(head.mean, h.triangles, view=v, size=256),
            render(merged.mean, merged.triangles, view=v, size=256),
        ]
        for v in views
    ]
    save_png(image_grid(rows), str(out_dir / "merged_head_ear.png"))
    print(
        f"ear change beyond 2 rings {report.ear_change_mm:.3f} mm; seam-band p95 dihedral "
        f"{report.seam_dihedral_deg:.1f}° (plain head {report.head_dihedral_deg:.1f}°)"
    )

    checks = {
        "augmented below the 20-mesh model": augmented < initial,
        f"augmented test error <= {TEST_ERROR_PX} px": (augmented <= TEST_ERROR_PX),
        f"seam gap <= {SEAM_GAP_MM} mm": report.seam_gap_mm <= SEAM_GAP_MM,
        f"ear change beyond 2 rings <= {EAR_CHANGE_MM} mm": report.ear_change_mm <= EAR_CHANGE_MM,
        "seam band smoother than the head": report.seam_dihedral_deg < report.head_dihedral_deg,
    }
    for name, passed in checks.items():
        print(f"check: {name}: {'ok' if passed else 'FAILED'}")
    ok = all(checks.values())
    print(f"check: ear_model {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
