"""How far a child's head profile lies from the norm (thesis ch. 3: profile models, clinical use).

Side-view outlines of a reference population of young children give a profile model; synthetic
scaphocephaly patients, before and after correction, and unseen controls are measured against it
by ``torchcranio.profiles.profile_distance`` (Mahalanobis distance, in standard deviations).

    python examples/profile_distance.py --quick
"""

from __future__ import annotations

import argparse
import statistics
import sys

import torch

from torchcranio.building.profile import build_profile_model
from torchcranio.profiles import (
    extract_profiles,
    profile_distance,
    profile_layout,
    resample_profile,
)
from torchcranio.synthetic import population, scaphocephaly

# README (Examples): with --quick, the median pre-operative distance of the patients and the
# largest distance of the controls (SD); the check allows 25 % below / above them.
README_QUICK = {"median_pre_sd": 8.5, "max_control_sd": 5.7}
MARGIN = 1.25


def _side(pop) -> list:
    return [
        extract_profiles(pop.vertices[i], pop.triangles, pop.template.landmarks, views=("side",))[
            "side"
        ]
        for i in range(len(pop))
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer, coarser heads")
    args = parser.parse_args()
    res, n_ref, n_pat = (24, 16, 2) if args.quick else (24, 40, 5)
    children = {"age_range": (1.0, 4.0), "child_fraction": 1.0, "resolution": res}

    layout = profile_layout("side", 100)
    ref = _side(population(n_ref, seed=21, **children))
    profiles = torch.stack([resample_profile(o, None, layout=layout) for o in ref])
    model = build_profile_model(profiles, view="side", n_components=min(10, n_ref - 1))
    pair = scaphocephaly(n_pat, seed=5, resolution=res)
    pre = [profile_distance(model, o).sd for o in _side(pair.pre)]
    post = [profile_distance(model, o).sd for o in _side(pair.post)]
    ctrl = [profile_distance(model, o).sd for o in _side(population(n_pat, seed=77, **children))]
    print(f"profile model: {model.n_components} components from {n_ref} children")
    for i, (a, b) in enumerate(zip(pre, post)):
        print(f"patient {i}: {a:.1f} SD before correction, {b:.1f} SD after")
    print(f"controls: {', '.join(f'{d:.1f}' for d in ctrl)} SD")
    ok = all(b < a for a, b in zip(pre, post)) and statistics.median(pre) > max(ctrl)
    if args.quick:
        ok = ok and statistics.median(pre) >= README_QUICK["median_pre_sd"] / MARGIN
        ok = ok and max(ctrl) <= README_QUICK["max_control_sd"] * MARGIN
        print(
            f"README (--quick): patients at a median {README_QUICK['median_pre_sd']} SD before "
            f"correction, controls at most {README_QUICK['max_control_sd']} SD (25 % allowed)"
        )
    else:
        print("README figures are for --quick; this run checks only the basic properties")
    print(f"check: profile_distance {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
