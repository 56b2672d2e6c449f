"""Coherent Point Drift speed: torchcranio.registration.cpd against pycpd (and probreg) in one run.

Cases (3D, M = N = 5 000 unless --quick): rigid, affine and non-rigid on the same inputs with
the same settings and the same number of EM iterations for both libraries (``tol = 0`` and a
fixed iteration cap, so neither stops earlier), plus a 40 000 × 40 000 low-rank non-rigid
registration of ours alone, with its time and peak memory.

    python benchmarks/cpd.py [--quick]

Each "ours" time is the median of repeats; pycpd is run once per case (seconds per call). The
"diff" column is the largest distance between the two libraries' transformed sources, in units of
the target's scale, showing both reach the same transformation. The large case runs in a fresh
child process whose peak resident set (VmHWM) above its start is the memory reported.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from torchcranio.registration import cpd


def surface_pair(n: int, seed: int = 0, move: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Sample a bumpy closed surface (~100 mm) twice, independently, with 0.5 mm noise.

    The second sampling is deformed (and rotated and shifted when ``move``).
    """
    g = np.random.default_rng(seed)

    def sample(k: int) -> np.ndarray:
        d = g.standard_normal((k, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        r = 1.0 + 0.15 * np.sin(3 * d[:, 0]) * np.cos(2 * d[:, 1])
        return 100.0 * d * r[:, None] * np.array([1.0, 1.2, 0.9])

    y = sample(n)
    x = sample(n)
    # A smooth deformation, a rotation and a shift, then scanner-like noise.
    x = x + 6.0 * np.sin(x / 40.0)
    if move:
        rot = Rotation.from_euler("xyz", [12, -8, 20], degrees=True).as_matrix()
        x = x @ rot.T + [5.0, -3.0, 8.0]
    x += 0.5 * g.standard_normal(x.shape)
    return y, x


def median_time(fn, repeats: int) -> tuple[float, float, object]:
    """Median wall-clock and process CPU seconds of ``fn()`` over ``repeats`` calls.

    On a shared machine the CPU time is the steadier measure of the work done (with one thread
    it is the wall time an idle machine would show).
    """
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus), out


def pycpd_run(kind: str, y: np.ndarray, x: np.ndarray, iters: int, beta: float, lam: float):
    import pycpd

    if kind == "rigid":
        reg = pycpd.RigidRegistration(X=x, Y=y, max_iterations=iters, tolerance=0.0)
    elif kind == "affine":
        reg = pycpd.AffineRegistration(X=x, Y=y, max_iterations=iters, tolerance=0.0)
    else:
        reg = pycpd.DeformableRegistration(
            X=x, Y=y, max_iterations=iters, tolerance=0.0, beta=beta, alpha=lam
        )
    ty, _ = reg.register()
    return ty


def ours_run(kind: str, y, x, iters: int, beta: float, lam: float, **kw):
    if kind == "rigid":
        return cpd.rigid(y, x, max_iter=iters, tol=0.0, **kw)
    if kind == "affine":
        return cpd.affine(y, x, max_iter=iters, tol=0.0, **kw)
    return cpd.nonrigid(y, x, beta=beta, lam=lam, max_iter=iters, tol=0.0, **kw)


def normalised(p: np.ndarray) -> np.ndarray:
    p = p - p.mean(0)
    return p / np.sqrt((p**2).sum(1).mean())


def large_child(n: int, iters: int, rank: int) -> None:
    """Run the large low-rank case and print one JSON line (time, peak RSS growth)."""
    # A pre-aligned scan (as after a rigid step) with σ² started at (10 mm)².
    y, x = surface_pair(n, seed=1, move=False)
    ys = torch.tensor(y, dtype=torch.float32)
    xs = torch.tensor(x, dtype=torch.float32)
    with open("/proc/self/statm") as fh:
        start = int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    t, c = time.perf_counter(), time.process_time()
    res = cpd.nonrigid(ys, xs, low_rank=rank, max_iter=iters, tol=0.0, sigma2=100.0)
    elapsed, cpu = time.perf_counter() - t, time.process_time() - c
    # VmHWM, not ru_maxrss: the latter keeps the parent's peak across fork + exec.
    with open("/proc/self/status") as fh:
        peak = next(int(ln.split()[1]) * 1024 for ln in fh if ln.startswith("VmHWM:"))
    # The two samplings share no points: the residual is to the nearest target point.
    err = float(np.median(cKDTree(x).query(res.points.double().numpy())[0]))
    before = float(np.median(cKDTree(x).query(y)[0]))
    print(
        json.dumps(
            {
                "time": elapsed,
                "cpu": cpu,
                "peak_growth": max(peak - start, 0),
                "iters": int(res.iterations),
                "median_residual_mm": err,
                "median_before_mm": before,
            }  # fmt: skip
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes, a few seconds")
    ap.add_argument("--large-child", nargs=3, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.large_child:
        large_child(*args.large_child)
        return
    n = 800 if args.quick else 5000
    iters = {"rigid": 10, "affine": 10, "nonrigid": 3 if not args.quick else 5}
    big_n, big_iters, rank = (6000, 5, 50) if args.quick else (40000, 8, 100)
    repeats = 3
    beta, lam = 2.0, 2.0
    # Normalised inputs so that pycpd (which does not normalise) and ours see the same problem.
    y, x = (normalised(p) for p in surface_pair(n))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, load {os.getloadavg()}")
    rows = []
    for kind in ("rigid", "affine", "nonrigid"):
        it = iters[kind]
        t_ours, c_ours, res = median_time(
            lambda kind=kind, it=it: ours_run(kind, y, x, it, beta, lam), repeats
        )
        t32, c32, _ = median_time(
            lambda kind=kind, it=it: ours_run(
                kind, y.astype(np.float32), x.astype(np.float32), it, beta, lam
            ),
            repeats,
        )
        t_peer, c_peer, ty = median_time(
            lambda kind=kind, it=it: pycpd_run(kind, y, x, it, beta, lam), 1
        )
        diff = float(np.abs(res.points.numpy() - ty).max())
        label = f"{kind} {n}x{n} 3D, {it} iters"
        rows.append((label + " (float64)", t_ours, c_ours, "pycpd", t_peer, c_peer, diff))
        rows.append((label + " (float32)", t32, c32, "pycpd", t_peer, c_peer, float("nan")))
        print(f"  done: {label}", flush=True)
    try:
        import probreg  # noqa: F401  (its open3d needs system libraries that may be absent)

        have_probreg = True
    except Exception as exc:  # ImportError, OSError from a missing shared library
        have_probreg = False
        print(f"probreg not importable here ({type(exc).__name__}); its rows are skipped")
    if have_probreg:
        from probreg import cpd as pcpd

        for kind, ours_kind in (("rigid", "rigid"), ("affine", "affine")):
            it = iters[kind]
            t_ours, c_ours, _ = median_time(
                lambda k=ours_kind, it=it: ours_run(k, y, x, it, beta, lam), 3
            )
            t_peer, c_peer, _ = median_time(
                lambda kind=kind, it=it: pcpd.registration_cpd(
                    y, x, tf_type_name=kind, maxiter=it, tol=0.0
                ),
                1,
            )
            label = f"{kind} {n}x{n} 3D, {it} iters"
            rows.append((label, t_ours, c_ours, "probreg", t_peer, c_peer, float("nan")))

    cmd = [sys.executable, __file__, "--large-child", str(big_n), str(big_iters), str(rank)]
    info = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)

    print()
    print("| case | ours s (cpu s) | peer | peer s (cpu s) | ratio wall (cpu) | diff |")
    print("|---|---|---|---|---|---|")
    for label, t_o, c_o, peer, t_p, c_p, diff in rows:
        d = "" if diff != diff else f"{diff:.1e}"
        print(
            f"| {label} | {t_o:.3f} ({c_o:.3f}) | {peer} | {t_p:.2f} ({c_p:.2f}) | "
            f"{t_p / t_o:.1f}x ({c_p / c_o:.1f}x) | {d} |"
        )
    print(
        f"| nonrigid low-rank k={rank} {big_n}x{big_n} 3D float32, {info['iters']} iters | "
        f"{info['time']:.1f} ({info['cpu']:.1f}) | — | — | "
        f"peak RSS +{info['peak_growth'] / 2**30:.2f} GiB | "
        f"median distance to target {info['median_before_mm']:.1f} → "
        f"{info['median_residual_mm']:.2f} mm |"
    )


if __name__ == "__main__":
    main()
