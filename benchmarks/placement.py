"""Landmark-free placement in any pose: success rate, time, and the rotation on real faces.

Success rate and time over fresh synthetic scans, and the recovered rotation on real faces.

    python benchmarks/placement.py                 # 200 full heads + 200 face-only scans
    python benchmarks/placement.py --n 20          # fewer scans
    python benchmarks/placement.py --real 5        # 5 random rotations of each real face

Data: fresh subjects of the synthetic population (seeds no test uses; ages 1-90, 30 % children),
each scanned whole and face-only (``synthetic.scan(..., partial="face")``), then turned by a
uniformly random rotation (scipy's ``Rotation.random``) and shifted by up to 200 mm. The
template is ``head_template(resolution)``.

Per scan (all errors are the mean over the template's landmarks, millimetres):
- landmark error (the issue's literal criterion, success below 5 mm): the template's landmarks
  mapped through the placement against the scan's true landmarks (the cranium's included for a
  face-only scan). It includes the subject's shape difference from the template, which no
  similarity removes: the "oracle" column is the same error for the best similarity from the
  true landmarks, and even that is below 5 mm for only about 90-94 % of the subjects.
- pose error: the template's landmarks mapped through the placement against the same landmarks
  mapped through that oracle similarity; success below 5 mm. A surface fit has another optimum
  than the landmark fit: point-to-point or point-to-plane ICP converged from the oracle pose
  itself lies more than 5 mm from it for a third of the subjects.
- placement success (the criterion for a placement, "same optimum as from the true pose"): the
  placement against the placement's own final refinement (trimmed similarity ICP, the same
  steps) started from the oracle similarity, below 5 mm. This is what a landmark-free search can
  reach: it found the optimum of its surface fit that lies at the true pose, and not a flipped,
  turned or shrunken one. The "gross" column counts rotations more than 15° off the oracle.

Peer: plain similarity CPD from the identity (``cpd.rigid(template, scan, scale=True)`` on 1000
points each, what ``register`` did without landmarks before), timed in the same run on the first
``--peer`` scans of each kind.

Real faces (``../shared/data/real/facefuns_composites.npz``, skipped when absent): the 12
composites are in the head frame, so placing the template on a face turned by Q should give a
rotation R ≈ Q; the angle of R Qᵀ is reported.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from torchcranio.geometry.procrustes import procrustes
from torchcranio.registration import cpd, placement
from torchcranio.registration.placement import place
from torchcranio.synthetic import head_template, population
from torchcranio.synthetic.scan import scan

FRESH = 90_210  # seeds from here on are used by no test (the report set; --first-seed changes it)
REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"


def _pose(k: int) -> tuple[torch.Tensor, torch.Tensor]:
    rot = torch.from_numpy(Rotation.random(random_state=FRESH + k).as_matrix())
    rng = np.random.default_rng(FRESH + k)
    d = rng.normal(size=3)
    shift = d / np.linalg.norm(d) * 200.0 * rng.uniform() ** (1 / 3)
    return rot, torch.from_numpy(shift)


def _peer(tpl: torch.Tensor, x: torch.Tensor, seed: int):
    g = torch.Generator().manual_seed(seed)
    a = torch.randperm(tpl.shape[0], generator=g)[:1000]
    b = torch.randperm(x.shape[0], generator=g)[:1000]
    res = cpd.rigid(tpl[a], x[b], scale=True)
    return res.R.double(), res.s.double(), res.t.double()


def _refined_oracle(v, x, R0, s0, t0, steps):
    """Run the placement's own final refinement (trimmed ICP) from the oracle similarity.

    This is the pose the search should find, with the subject's shape difference left in.
    """
    tree = cKDTree(v.numpy())
    R, s, t = placement._icp(tree, v, x, R0.double(), float(s0), t0.double(), steps, keep=0.9)
    return R, s, t


def _angle(a: torch.Tensor, b: torch.Tensor) -> float:
    cos = (float(torch.trace(a.T @ b)) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def _row(kind: str, method: str, r: dict[str, list[float]], oracle: list[float]) -> str:
    lm, pose, basin = np.array(r["lm"]), np.array(r["pose"]), np.array(r["basin"])
    gross = np.array(r["angle"]) > 15
    return (f"| {kind} ({lm.size}) | {method} | {100 * (lm < 5).mean():.1f} % | "
            f"{100 * (pose < 5).mean():.1f} % | {100 * (basin < 5).mean():.1f} % | "
            f"{100 * gross.mean():.1f} % | {np.median(lm):.2f} / {np.percentile(lm, 95):.1f} | "
            f"{np.median(oracle):.2f} ({100 * (np.array(oracle) < 5).mean():.0f} % < 5) | "
            f"{np.median(pose):.2f} / {np.percentile(pose, 95):.1f} | "
            f"{statistics.median(r['t']):.2f} |")  # fmt: skip


def synthetic(
    n: int, resolution: int, kinds: list[str], peer: int, verbose: bool, budget: float
) -> None:
    """Place the template on ``n`` fresh scans of each kind, print the success table.

    A kind stops early, with the table over the scans done, after ``budget`` seconds.
    """
    tpl = head_template(resolution)
    v = tpl.vertices.double()
    names = list(tpl.landmarks)
    ids = torch.tensor([tpl.landmarks[k] for k in names])
    pop = population(n, seed=FRESH, resolution=resolution)
    print(
        f"template: {tpl.n_vertices} vertices; {n} fresh subjects (ages 1-90, seeds {FRESH}-"
        f"{FRESH + n - 1}), each kind"
    )
    print(
        "| scans | method | landmark < 5 mm | pose < 5 mm | placement success: same optimum as "
        "from the oracle (< 5 mm) "
        "| gross (rotation > 15°) | landmark error median / p95 (mm) | oracle landmark error "
        "median (mm) | pose error median / p95 (mm) | s / scan |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind in kinds:
        rec: dict[str, dict[str, list[float]]] = {
            m: {"lm": [], "pose": [], "basin": [], "angle": [], "t": []}
            for m in ("placement", "cpd from identity")
        }
        oracle = []
        start = time.perf_counter()
        for i in range(n):
            if time.perf_counter() - start > budget:
                print(f"  {kind}: time budget spent after {i} scans")
                break
            sc = scan(pop.vertices[i], seed=FRESH + i, partial=None if kind == "full" else "face",
                      template=tpl, atlas_size=0)  # fmt: skip
            rot, shift = _pose(i)
            x = sc.vertices.double() @ rot.T + shift
            true = torch.stack([torch.as_tensor(sc.landmarks[k]).double() for k in names])
            true = true @ rot.T + shift
            R0, s0, t0 = procrustes(v[ids], true, scale=True)
            best = s0 * v[ids] @ R0.T + t0
            oracle.append(float((best - true).norm(dim=1).mean()))
            Rr, sr, tr = _refined_oracle(v, x, R0, s0, t0, 4 * 40)  # place()'s final ICP
            refined = sr * v[ids] @ Rr.T + tr
            for method in rec if i < peer else ["placement"]:
                t_start = time.perf_counter()
                if method == "placement":
                    R, s, t = place(v, x, seed=i)[:3]
                else:
                    R, s, t = _peer(v, x, i)
                rec[method]["t"].append(time.perf_counter() - t_start)
                moved = s * v[ids] @ R.T + t
                rec[method]["lm"].append(float((moved - true).norm(dim=1).mean()))
                rec[method]["pose"].append(float((moved - best).norm(dim=1).mean()))
                rec[method]["basin"].append(float((moved - refined).norm(dim=1).mean()))
                rec[method]["angle"].append(_angle(R, R0.double()))
            if verbose:
                r = rec["placement"]
                print(f"  {kind} {i}: landmark {r['lm'][-1]:.1f} mm (oracle {oracle[-1]:.1f}), "
                      f"pose {r['pose'][-1]:.1f}, basin {r['basin'][-1]:.1f}, "
                      f"rotation {r['angle'][-1]:.1f} deg", flush=True)  # fmt: skip
        for method, r in rec.items():
            if r["t"]:
                print(_row(kind, method, r, oracle))
        if rec["cpd from identity"]["t"]:
            ratio = statistics.median(rec["placement"]["t"]) / statistics.median(
                rec["cpd from identity"]["t"]
            )
            print(f"| {kind} | time ratio placement / cpd | | | | | | | | {ratio:.2f} |")


def real(rotations: int, resolution: int) -> None:
    """Place the template on each real face turned by random rotations; print the angle errors."""
    path = REAL / "facefuns_composites.npz"
    if not path.exists():
        print(f"real faces: {path} not found, skipped")
        return
    data = np.load(path, allow_pickle=False)
    faces, names = data["vertices"], data["names"]
    v = head_template(resolution).vertices.double()
    angles, times, scales = [], [], []
    for f in range(faces.shape[0]):
        x0 = torch.from_numpy(faces[f].astype(np.float64))
        for k in range(rotations):
            rot, shift = _pose(10_000 + f * rotations + k)
            x = x0 @ rot.T + shift
            t_start = time.perf_counter()
            R, s, _, _ = place(v, x, seed=k)
            times.append(time.perf_counter() - t_start)
            cos = (float(torch.trace(R @ rot.T)) - 1) / 2
            angles.append(math.degrees(math.acos(max(-1.0, min(1.0, cos)))))
            scales.append(float(s))
        print(f"  {names[f]}: angle error {', '.join(f'{a:.1f}' for a in angles[-rotations:])} deg")
    a = np.array(angles)
    print(f"real faces ({faces.shape[0]} x {rotations} random rotations): angle error median "
          f"{np.median(a):.1f} deg, p95 {np.percentile(a, 95):.1f}, max {a.max():.1f}; "
          f"{100 * (a < 10).mean():.0f} % within 10 deg; scale median {np.median(scales):.3f}; "
          f"{statistics.median(times):.2f} s a face")  # fmt: skip


def main() -> None:
    """Run the benchmark."""
    global FRESH
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200, help="scans of each kind")
    ap.add_argument("--resolution", type=int, default=16, help="template resolution")
    ap.add_argument("--real", type=int, default=3, help="random rotations per real face")
    ap.add_argument("--kinds", default="full,face", help="scan kinds: full, face")
    ap.add_argument("--peer", type=int, default=50, help="scans of each kind the peer runs on")
    ap.add_argument("--verbose", action="store_true", help="one line per scan")
    ap.add_argument("--budget", type=float, default=float("inf"), help="seconds per kind")
    ap.add_argument("--first-seed", type=int, default=FRESH, help="first subject's seed")
    args = ap.parse_args()
    FRESH = args.first_seed
    torch.set_num_threads(1)
    print("torch threads: 1 (the machine may be loaded: compare times within this run only)")
    if args.n:
        synthetic(
            args.n, args.resolution, args.kinds.split(","), args.peer, args.verbose, args.budget
        )
    if args.real:
        real(args.real, args.resolution)


if __name__ == "__main__":
    main()
