"""Landmark-free registration in any pose, end to end: how often the landmarks end within 5 mm.

``benchmarks/placement.py`` judges the rigid placement alone, whose landmark error still holds
the subject's shape difference from the template. A user who gives no landmarks gets the
registration that starts from that placement, so this script judges that: each fresh subject
is scanned (whole, or face-only with the face regions as ``template_region``), turned by a
uniformly random rotation and shifted by up to 200 mm, and registered with no landmarks.

Per scan, the landmark error is the mean distance between the registered template's landmark
vertices and the scan's true landmarks, millimetres: all of them for a whole head, those on
the face regions for a face-only scan (the rest are the fill's guess, not the registration's).
Success is below 5 mm. The same scan registered without landmarks in its own pose (the head
frame, upright and centred) is the reference ("own pose" columns): the difference is what the
unknown pose costs. (Given landmarks are met to 0.03 mm, so they make no reference.)

    python benchmarks/placement_registration.py --n 100          # full heads and face-only scans
    python benchmarks/placement_registration.py --n 20 --kinds face --verbose

Subjects: ``population(n, seed=91_000)`` (no test uses it; a different ``n`` draws other
subjects); scan noise and rotations (scipy's ``Rotation.random``) take seeds 91 000 + i.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from torchcranio.registration import CPDLB, register
from torchcranio.structures import Mesh
from torchcranio.synthetic import head_template, population
from torchcranio.synthetic.scan import scan

FRESH = 91_000
FACE = ["face", "eyes", "nose", "mouth"]


def _pose(k: int) -> tuple[torch.Tensor, torch.Tensor]:
    return _pose_for(FRESH, k)


def _pose_for(seed: int, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Scan ``k``'s rotation (3, 3) and shift (3,) in the cohort of ``seed``."""
    rot = torch.from_numpy(Rotation.random(random_state=seed + k).as_matrix())
    rng = np.random.default_rng(seed + k)
    d = rng.normal(size=3)
    return rot, torch.from_numpy(d / np.linalg.norm(d) * 200.0 * rng.uniform() ** (1 / 3))


def _face_names(tpl: Mesh) -> list[str]:
    face = set()
    for r in FACE:
        face |= set(tpl.regions[r].tolist())
    return [k for k, i in tpl.landmarks.items() if int(i) in face]


def _error(res_vertices: torch.Tensor, tpl: Mesh, names: list[str], true: dict) -> float:
    ids = torch.tensor([tpl.landmarks[k] for k in names])
    want = torch.stack([torch.as_tensor(true[k]).double() for k in names])
    return float((res_vertices.double()[ids] - want).norm(dim=1).mean())


def run(n: int, resolution: int, kinds: list[str], verbose: bool, own_pose: bool = True) -> None:
    """Register ``n`` fresh turned scans of each kind without landmarks; print the table.

    ``own_pose=False`` skips the own-pose reference (its columns read nan).
    """
    tpl = head_template(resolution)
    pop = population(n, seed=FRESH, resolution=resolution)
    print(f"template: {tpl.n_vertices} vertices; {n} fresh subjects (population({n}, seed="
          f"{FRESH}), scan and rotation seeds {FRESH}-{FRESH + n - 1}), cpd_lb, fine "
          "stage")  # fmt: skip
    print("| scans | landmarks scored | landmark error < 5 mm, no landmarks, any pose | "
          "median / p95 (mm) | QC passed | own pose: < 5 mm | own pose: median / p95 (mm) | "
          "s / scan (no landmarks) | wrong (>= 5 mm) but QC passed | placement retried | "
          "mean s / scan |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for kind in kinds:
        names = list(tpl.landmarks) if kind == "full" else _face_names(tpl)
        region = None if kind == "full" else FACE
        free, given, passed, times, retried = [], [], [], [], []
        for i in range(n):
            sc = scan(pop.vertices[i], seed=FRESH + i, partial=None if kind == "full" else "face",
                      template=tpl, atlas_size=0)  # fmt: skip
            rot, shift = _pose(i)
            turned = Mesh(sc.vertices.double() @ rot.T + shift, sc.triangles)
            true = {k: torch.as_tensor(sc.landmarks[k]).double() @ rot.T + shift for k in names}
            start = time.perf_counter()
            res = register(tpl, turned, method=CPDLB(seed=i), template_region=region)
            times.append(time.perf_counter() - start)
            free.append(_error(res.vertices, tpl, names, true))
            passed.append(bool(res.qc["passed"]))
            retried.append(res.qc.get("placement_retried", 0.0) == 1.0)
            given.append(float("nan"))
            if own_pose:
                own = Mesh(sc.vertices, sc.triangles)  # no landmarks, the head frame
                ref = register(tpl, own, method=CPDLB(seed=i), template_region=region)
                given[-1] = _error(ref.vertices, tpl, names, sc.landmarks)
            if verbose:
                print(f"  {kind} {i}: any pose {free[-1]:.2f} mm (QC {passed[-1]}, retried "
                      f"{retried[-1]}), own pose {given[-1]:.2f} mm, {times[-1]:.1f} s",
                      flush=True)  # fmt: skip
        f, g = np.array(free), np.array(given)
        own = (f"{100 * (g < 5).mean():.1f} % | {np.median(g):.2f} / {np.percentile(g, 95):.2f}"
               if own_pose else "- | -")  # fmt: skip
        print(f"| {kind} ({n}) | {len(names)} | {100 * (f < 5).mean():.1f} % | "
              f"{np.median(f):.2f} / {np.percentile(f, 95):.2f} | {100 * np.mean(passed):.0f} % | "
              f"{own} | "
              f"{statistics.median(times):.2f} | {int(((f >= 5) & np.array(passed)).sum())} | "
              f"{sum(retried)} | {statistics.mean(times):.2f} |")  # fmt: skip


def main() -> None:
    """Run the benchmark."""
    global FRESH
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100, help="scans of each kind")
    ap.add_argument("--resolution", type=int, default=12, help="template resolution")
    ap.add_argument("--kinds", default="full,face", help="scan kinds: full, face")
    ap.add_argument("--verbose", action="store_true", help="one line per scan")
    ap.add_argument("--no-own-pose", action="store_true", help="skip the own-pose reference")
    ap.add_argument("--seed", type=int, default=FRESH, help="population seed (another cohort)")
    args = ap.parse_args()
    FRESH = args.seed
    run(args.n, args.resolution, args.kinds.split(","), args.verbose, not args.no_own_pose)


if __name__ == "__main__":
    main()
