"""Fit a head model and a scaled orthographic camera to 2D landmarks (thesis §6.1.1, eq. 6.4).

A model is built from a synthetic population; a held-out head is rotated, scaled and projected
to an image (its landmarks only, plus pixel noise); ``torchcranio.fitting.fit_landmarks_2d``
recovers the camera and the shape coefficients, and the fitted 3D head is compared with the truth.

    python examples/fit_landmarks.py --quick
"""

from __future__ import annotations

import argparse
import math
import sys

import torch

import torchcranio
from torchcranio.fitting import fit_landmarks_2d
from torchcranio.synthetic import population

# README (Examples): with --quick, the reprojection error (px) and the 3D error of the fitted
# head (mm); the check allows 25 % above them.
README_QUICK = {"reprojection_px": 1.41, "error_3d_mm": 3.49}
MARGIN = 1.25


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller population and template")
    parser.add_argument("--noise", type=float, default=0.5, help="landmark noise, pixels")
    args = parser.parse_args()
    res, n = (10, 40) if args.quick else (20, 150)

    pop = population(n + 1, seed=1, resolution=res)
    model = torchcranio.build_model(pop.vertices[:n], pop.triangles, n_components=20)
    model.landmarks = dict(pop.template.landmarks)
    truth = pop.vertices[n] - pop.vertices[n].mean(0)
    names = list(model.landmarks)
    ids = model.landmark_indices(names)

    # The camera: 25° yaw, 10° pitch, 3 pixels per millimetre, image centre (320, 240).
    yaw, pitch = math.radians(25.0), math.radians(10.0)
    ry = torch.tensor(
        [[math.cos(yaw), 0, math.sin(yaw)], [0, 1, 0], [-math.sin(yaw), 0, math.cos(yaw)]]
    )
    rx = torch.tensor(
        [[1, 0, 0], [0, math.cos(pitch), -math.sin(pitch)], [0, math.sin(pitch), math.cos(pitch)]]
    )
    R = (rx @ ry).double()
    g = torch.Generator().manual_seed(0)
    image = 3.0 * (truth[ids] @ R.T)[:, :2] + torch.tensor([320.0, 240.0], dtype=torch.float64)
    image = image + args.noise * torch.randn(image.shape, generator=g, dtype=torch.float64)

    fit = fit_landmarks_2d(model.double(), image, ids, prior=args.noise**2 + 1e-3)
    fitted = model.double()(fit.coeffs[None])[0]
    fitted = fitted - fitted.mean(0)
    err_fit = (fitted @ fit.R.T - truth @ R.T).norm(dim=1).mean()
    err_mean = (model.mean.double() - model.mean.double().mean(0) - truth).norm(dim=1).mean()
    angle = torch.rad2deg(torch.arccos(((fit.R.T @ R).trace() - 1) / 2).clamp(-1, 1))
    print(
        f"{len(names)} landmarks, reprojection error {float(fit.reprojection_error):.2f} px, "
        f"scale {float(fit.s):.3f} (true 3.000), rotation error {float(angle):.2f} deg"
    )
    print(
        f"3D error of the fitted head {float(err_fit):.2f} mm (the mean head: "
        f"{float(err_mean):.2f} mm)"
    )
    # The fit must explain the held-out head better than the mean does and find the camera
    # (up to the small rotation between the population frame and the model's GPA frame).
    ok = err_fit < err_mean and abs(float(fit.s) - 3.0) < 0.15 and float(angle) < 5.0
    if args.quick and args.noise == 0.5:
        ok = ok and float(fit.reprojection_error) <= MARGIN * README_QUICK["reprojection_px"]
        ok = ok and float(err_fit) <= MARGIN * README_QUICK["error_3d_mm"]
        print(
            f"README (--quick): reprojection {README_QUICK['reprojection_px']} px, 3D error "
            f"{README_QUICK['error_3d_mm']} mm (+25 % allowed)"
        )
    else:
        print("README figures are for --quick; this run checks only the basic properties")
    print(f"check: fit_landmarks {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
