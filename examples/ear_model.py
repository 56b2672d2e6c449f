"""An ear model from 20 meshes and many 2D landmark sets, merged into a head model (thesis ch. 6).

A synthetic ear collection (20 meshes of 10 subjects, landmark sets of other ears under random
scaled orthographic cameras) grows an ear model by augmentation (``build_ear_model``); the ear
model is then merged into a small synthetic head model (``merge_ear_model``). Writes PNGs of the
ear modes, the fitted landmarks over some test sets, and the merged head's ear from three views
next to the plain head.

    python examples/ear_model.py --quick
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

import torchcranio
from torchcranio.building.ear import augment_landmark_sets, pose_meshes
from torchcranio.fitting import fit_landmarks_2d
from torchcranio.rendering import image_grid, mode_grid, render, save_png
from torchcranio.synthetic import EAR_LANDMARK_NAMES, ear_collection, head_template, population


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
    args = parser.parse_args()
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

    mode_grid(res.model, k=3, view="right", size=192, path="ear_modes.png")
    out = augment_landmark_sets(
        res.model, c.test_landmarks_2d[:4], ids, fit=fit_landmarks_2d,
        n_components=min(40, res.model.n_components), denoise=False, edit=False,
    )  # fmt: skip
    fitted = pose_meshes(out.meshes[:, ids], out.R, out.s, out.t)[..., :2]
    pictures = [
        _landmark_picture(c.test_landmarks_2d[i].numpy(), fitted[i].numpy()) for i in range(4)
    ]
    save_png(image_grid([pictures]), "ear_fitted_landmarks.png")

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
    save_png(image_grid(rows), "merged_head_ear.png")

    ok = augmented < initial and report.seam_gap_mm <= 0.05 and len(res.history) >= 1
    print(f"check: ear_model {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
