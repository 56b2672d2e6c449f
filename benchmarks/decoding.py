"""Decoding speed: the LinearModel layer against a bare matmul, and onnxruntime against torch.

The case of the LYHM's size: B = 1024 coefficient sets, K = 100 components, N = 11 510 vertices.
Targets: the module takes at most 1.25x the time of a bare ``torch.matmul`` of the same shapes
((B, K) @ (K, 3N), no mean, no scaling); onnxruntime takes at most 1.5x the torch module.

    python benchmarks/decoding.py [--quick] [--threads T]

Timings are medians of interleaved repeats (ours and the peer alternate, so machine load hits
both alike).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from torchcranio import LinearModel
from torchcranio.export import OnnxModel, to_onnx


def interleaved(ours: Callable[[], object], peer: Callable[[], object], repeats: int):
    ours(), peer()  # warm-up (allocations, caches, lazy packing)
    t_ours, t_peer = [], []
    for i in range(repeats):
        pair = ((ours, t_ours), (peer, t_peer))
        for fn, out in pair if i % 2 == 0 else pair[::-1]:  # alternate who goes first
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    MINIMA.append((min(t_ours), min(t_peer)))
    return float(np.median(t_ours)), float(np.median(t_peer))


MINIMA: list[tuple[float, float]] = []  # best-of-repeats, printed as a load-robust cross-check


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller batch")
    parser.add_argument("--threads", type=int, default=None, help="torch/onnxruntime threads")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    b, k, n = (256 if args.quick else 1024), 100, 11510
    repeats = 5 if args.quick else 25
    gen = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(3 * n, k, generator=gen, dtype=torch.float64))
    model = LinearModel(
        torch.randn(n, 3, generator=gen) * 80, q.T.reshape(k, n, 3), torch.linspace(30, 1, k)
    )
    coeffs = torch.randn(b, k, generator=gen)
    basis = model.components.detach().reshape(k, -1).contiguous()
    rows = []
    with torch.no_grad():
        t_mod, t_mm = interleaved(
            lambda: model(coeffs), lambda: torch.matmul(coeffs, basis), repeats
        )
        rows.append((f"decode B={b} K={k} N={n}: module vs torch.matmul", t_mod, t_mm, 1.25))
        one = coeffs[:1]
        t1, t1mm = interleaved(lambda: model(one), lambda: torch.matmul(one, basis), repeats * 10)
        rows.append(("decode B=1: module vs torch.matmul", t1, t1mm, None))
        with tempfile.TemporaryDirectory() as tmp:
            path = to_onnx(model, Path(tmp) / "model.onnx")
            runner = OnnxModel(path, threads=args.threads)
            c_np = coeffs.numpy()
            t_ort, t_torch = interleaved(lambda: runner(c_np), lambda: model(coeffs), repeats)
            rows.append((f"decode B={b}: onnxruntime vs torch module", t_ort, t_torch, 1.5))
            err = float(np.abs(runner(c_np) - model(coeffs).numpy()).max())
    model.requires_grad_(True)
    t_tr, t_mm2 = interleaved(lambda: model(coeffs), lambda: torch.matmul(coeffs, basis), repeats)
    rows.append(("trainable forward (autograd on) vs torch.matmul", t_tr, t_mm2, None))

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; medians of {repeats}")
    print(f"{'case':<58} | {'ours':>10} | {'peer':>10} | {'ratio':>6} | target")
    print("-" * 100)
    for case, ours, peer, target in rows:
        ratio = ours / peer
        verdict = "" if target is None else f"≤ {target}  {'ok' if ratio <= target else 'MISSED'}"
        print(f"{case:<58} | {ours * 1e3:8.2f}ms | {peer * 1e3:8.2f}ms | {ratio:6.2f} | {verdict}")
    mins = ", ".join(f"{o / p:.2f}" for o, p in MINIMA)
    print(f"ratios of the best-of-{repeats} times (same rows): {mins}")
    print(f"onnxruntime max |difference| from torch: {err:.2e} (mm)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
