"""Batched CPD speed: B pairs in one call against B sequential calls, in the same run.

16 pairs of about 2 000 points (3D; sizes differ per pair, so the batch is padded and masked),
rigid, affine and non-rigid with a fixed number of EM iterations (``tol = 0``) so that both ways
do the same work. Each time is the median of ``--repeats`` runs; the "diff" column is the largest
distance between the batched and the sequential transformed sources (mm, on ~100 mm shapes).

    python benchmarks/cpd_batched.py [--pairs 16] [--points 2000] [--iters 20] [--repeats 3]
        [--device cpu|cuda]

On a shared machine the process CPU time is the steadier measure; both are printed.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cpd import surface_pair  # noqa: E402

from torchcranio.registration import cpd  # noqa: E402


def _timed(fn, repeats: int, device: str):
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        if device == "cuda":
            torch.cuda.synchronize()
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        if device == "cuda":
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out


def _pairs(n_pairs: int, n_points: int, device: str):
    ys, xs = [], []
    for i in range(n_pairs):
        # Sizes between 90 % and 100 % of n_points, so that every pair is padded differently.
        m = n_points - (i * n_points) // (10 * n_pairs)
        y, x = surface_pair(m, seed=i)
        ys.append(torch.tensor(y, device=device))
        xs.append(torch.tensor(x[: n_points - (i * 7) % 50], device=device))
    m_pad, n_pad = max(y.shape[0] for y in ys), max(x.shape[0] for x in xs)
    src = torch.zeros(n_pairs, m_pad, 3, dtype=torch.float64, device=device)
    tgt = torch.zeros(n_pairs, n_pad, 3, dtype=torch.float64, device=device)
    sm = torch.zeros(n_pairs, m_pad, dtype=torch.bool, device=device)
    tm = torch.zeros(n_pairs, n_pad, dtype=torch.bool, device=device)
    for i, (y, x) in enumerate(zip(ys, xs)):
        src[i, : y.shape[0]], sm[i, : y.shape[0]] = y, True
        tgt[i, : x.shape[0]], tm[i, : x.shape[0]] = x, True
    return ys, xs, src, tgt, sm, tm


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--points", type=int, default=2000)
    ap.add_argument("--iters", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--cases", default="rigid,affine,nonrigid,nonrigid_low_rank")
    args = ap.parse_args()
    ys, xs, src, tgt, sm, tm = _pairs(args.pairs, args.points, args.device)
    kw = {"max_iter": args.iters, "tol": 0.0}
    cases = {
        "rigid": (cpd.rigid, {}),
        "affine": (cpd.affine, {}),
        "nonrigid": (cpd.nonrigid, {}),
        "nonrigid_low_rank": (cpd.nonrigid, {"low_rank": 30}),
    }
    print(
        f"{args.pairs} pairs, M, N in [{min(y.shape[0] for y in ys)}, {src.shape[1]}], "
        f"{args.iters} EM iterations, device {args.device}, torch threads "
        f"{torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f} "
        f"on {os.cpu_count()} cores"
    )
    print(f"{'case':<18}{'batched s':>11}{'sequential s':>14}{'ratio wall':>12}"
          f"{'ratio cpu':>11}{'diff mm':>10}")  # fmt: skip
    for name in args.cases.split(","):
        fn, extra = cases[name]
        # Warm-up: the first call of a LAPACK routine pays its one-off start-up.
        fn(src[:2, :300], tgt[:2, :300], max_iter=2, **extra)
        bw, bc, res_b = _timed(
            lambda fn=fn, extra=extra: fn(src, tgt, source_mask=sm, target_mask=tm, **kw, **extra),
            args.repeats,
            args.device,
        )
        sw, sc, res_s = _timed(
            lambda fn=fn, extra=extra: [fn(y, x, **kw, **extra) for y, x in zip(ys, xs)],
            args.repeats,
            args.device,
        )
        diff = max(
            float((res_b.points[i, : y.shape[0]] - r.points).abs().max())
            for i, (y, r) in enumerate(zip(ys, res_s))
        )
        print(f"{name:<18}{bw:>11.2f}{sw:>14.2f}{sw / bw:>12.2f}{sc / max(bc, 1e-9):>11.2f}"
              f"{diff:>10.1e}")  # fmt: skip


if __name__ == "__main__":
    main()
