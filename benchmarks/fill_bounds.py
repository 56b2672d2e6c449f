"""How well can a fill guess the head from a perfectly registered face (face-only scans)?

``benchmarks/partial_scans.py`` measures the head size that ``register(..., fill=...)`` gives
from face-only scans. Part of that error is the registration's, part is the fill's: the face
does not determine the cranium. This script measures the second part alone. Each fresh subject's
own face vertices (regions face, eyes, nose and mouth: what a perfect registration of a
face-only scan would give) are handed to the fills directly:

- ``template``: the template, similarity-aligned to the face (Procrustes with scale), deformed
  by the smoothest continuation of the face's displacement
  (:func:`torchcranio.registration.partial.continue_deformation`);
- ``model``: the shape model's conditional mean given the face
  (:func:`torchcranio.registration.partial.model_fill`), the model built as in
  ``partial_scans.py`` from ``population(60, seed=90_000)``.

It prints, per fill, the head length / breadth / height error (percent of the subject's own) in
the statistics of ``partial_scans.py``: the median over all subjects and measures, and per
subject the worst of the three. A bound that even this misses for some subject cannot be met
for every subject by any registration.

    python benchmarks/fill_bounds.py [--subjects 20] [--first-seed 500] [--resolution 12]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from torchcranio.building.build import build_model
from torchcranio.geometry.procrustes import procrustes
from torchcranio.registration.partial import continue_deformation, model_fill, region_mask
from torchcranio.registration.qc import head_sizes
from torchcranio.synthetic import population

FACE = ["face", "eyes", "nose", "mouth"]
MEASURES = ("head_length", "head_breadth", "head_height")


def template_fill(template_vertices, triangles, face_mask, subject) -> torch.Tensor:
    """The template fill from the subject's own face: (V, 3)."""
    R, s, t = procrustes(template_vertices[face_mask], subject[face_mask])
    rest = s * template_vertices @ R.T + t
    return continue_deformation(rest, subject, triangles, face_mask)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=500)
    ap.add_argument("--resolution", type=int, default=12)
    args = ap.parse_args()
    train = population(60, seed=90_000, resolution=args.resolution)
    tpl = train.template
    model = build_model(train.vertices, triangles=tpl.triangles, dtype=torch.float64)
    face = region_mask(tpl, FACE)
    t0 = tpl.vertices.double()
    errors: dict[str, list[list[float]]] = {"template": [], "model": []}
    for k in range(args.subjects):
        subject = population(1, seed=args.first_seed + k, resolution=args.resolution)
        v = subject.vertices[0].double()
        truth = head_sizes(v, tpl.landmarks)
        fills = {
            "template": template_fill(t0, tpl.triangles, face, v),
            "model": model_fill(v, tpl.triangles, face, model),
        }
        for name, out in fills.items():
            got = head_sizes(out, tpl.landmarks)
            errors[name].append([100 * (got[m] / truth[m] - 1) for m in MEASURES])
    last = args.first_seed + args.subjects - 1
    print(
        f"{args.subjects} fresh subjects (seeds {args.first_seed}-{last}), resolution "
        f"{args.resolution}; the fills given each subject's own face vertices"
    )
    for name, rows in errors.items():
        e = np.abs(np.array(rows))
        worst = e.max(1)
        print(
            f"fill={name:8} |size error| %: median {np.median(e):.1f}; worst of the three per "
            f"subject: median {np.median(worst):.1f}, max {worst.max():.1f}; subjects within "
            f"5 %: {(worst <= 5).mean():.0%}, within 10 %: {(worst <= 10).mean():.0%}"
        )


if __name__ == "__main__":
    main()
