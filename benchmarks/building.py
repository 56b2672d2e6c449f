"""Model-building speed and memory: PCA of 1 212 meshes x 11 510 vertices (the LYHM's size).

Targets: under 60 s, with peak memory under 3x the data's size. Ours is the blockwise float64
Gram-matrix PCA of ``torchcranio.building.pca.pca`` (all 1 211 components); the peer is the direct
way to write the same float64 computation in torch (centre a float64 copy of the data, Gram
matrix, eigh, basis), timed in the same run. (A thin LAPACK SVD of the data, the other obvious
baseline, takes minutes at this size on two cores.) A third row times the randomized method
(first 100 components, 4 power iterations) against the exact Gram route cut to 100 components:
at S = 1 212 the Gram route wins, since the passes of the range finder cost about as much as
the S x S Gram matrix itself.

    python benchmarks/building.py [--quick]

Peak memory is the process's peak resident set during the call (sampled every 2 ms from
/proc/self/statm; for ours also ``resource.getrusage``, as ours runs first) above what it held
before, plus the data itself.
"""

from __future__ import annotations

import argparse
import os
import resource
import threading
import time

import numpy as np
import torch

from torchcranio.building.pca import eigh_descending, pca

_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss() -> int:
    """Current resident set size in bytes."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * _PAGE


class PeakSampler:
    """Peak RSS over a block of code, sampled every 2 ms."""

    def __enter__(self) -> PeakSampler:
        self.peak, self._run = rss(), True
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()
        return self

    def _loop(self) -> None:
        while self._run:
            self.peak = max(self.peak, rss())
            time.sleep(0.002)

    def __exit__(self, *exc: object) -> None:
        self._run = False
        self._thread.join()
        self.peak = max(self.peak, rss())


def synthetic_data(s: int, n: int, rank: int = 60, seed: int = 0) -> torch.Tensor:
    """(S, N, 3) float32: a low-rank population plus noise, written block by block in place."""
    gen = torch.Generator().manual_seed(seed)
    modes = torch.randn(rank, n * 3, generator=gen) * torch.logspace(1, -1, rank)[:, None]
    mean = torch.randn(n * 3, generator=gen) * 80
    data = torch.empty(s, n * 3)
    for i in range(0, s, 64):
        rows = min(64, s - i)
        coeffs = torch.randn(rows, rank, generator=gen)
        data[i : i + rows] = mean + coeffs @ modes + 0.1 * torch.randn(rows, n * 3, generator=gen)
    return data.reshape(s, n, 3)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="300 meshes instead of 1 212")
    args = parser.parse_args(argv)
    s, n = (300 if args.quick else 1212), 11510
    data = synthetic_data(s, n)
    size = data.numel() * data.element_size()

    before = rss()
    with PeakSampler() as sampler:
        t0 = time.perf_counter()
        res = pca(data)
        t_ours = time.perf_counter() - t0
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    peak_ours = max(sampler.peak, maxrss) - before + size
    k = res.components.shape[0]
    ortho = res.components.reshape(k, -1).double()
    ortho_err = float((ortho @ ortho.T - torch.eye(k, dtype=torch.float64)).abs().max())
    sd_ours = res.stddev.double().numpy()
    del res, ortho

    before = rss()
    with PeakSampler() as sampler:
        t0 = time.perf_counter()
        y = data.reshape(s, -1).double()
        y -= y.mean(0)
        evals, evecs = eigh_descending(y @ y.T)  # the same one-thread eigh as ours
        evals, evecs = evals[:k], evecs[:, :k]
        basis = ((evecs / evals.sqrt()).T @ y).float()
        t_peer = time.perf_counter() - t0
    peak_peer = sampler.peak - before + size
    sd_peer = (evals / (s - 1)).sqrt().numpy()
    del y, basis
    sd_err = float(np.abs(sd_ours - sd_peer).max() / sd_peer[0])

    # The first 100 components only: randomized range finder against the exact Gram route.
    gen = torch.Generator().manual_seed(0)
    t0 = time.perf_counter()
    fast = pca(data, n_components=100, method="randomized", generator=gen)
    t_rand = time.perf_counter() - t0
    t0 = time.perf_counter()
    exact = pca(data, n_components=100)
    t_exact = time.perf_counter() - t0
    rand_err = float((fast.stddev.double() - exact.stddev.double()).abs().max() / exact.stddev[0])
    del fast, exact

    mib = size / 2**20
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; data {s} x {n} x 3")
    print(f"float32 = {mib:.0f} MiB; {k} components (rows 1-2)")
    print(f"{'case':<44} | {'ours':>10} | {'peer':>10} | {'ratio':>6} | target")
    print("-" * 92)
    ok_t = "ok" if t_ours < 60 else "MISSED"
    ok_m = "ok" if peak_ours < 3 * size else "MISSED"
    r_t, r_m = t_ours / t_peer, peak_ours / peak_peer
    print(f"{'PCA time (s)':<44} | {t_ours:10.2f} | {t_peer:10.2f} | {r_t:6.2f} | < 60 s {ok_t}")
    m_ours, m_peer = peak_ours / size, peak_peer / size
    label = "peak memory / data size"
    print(f"{label:<44} | {m_ours:10.2f} | {m_peer:10.2f} | {r_m:6.2f} | < 3x {ok_m}")
    label = "PCA, 100 components: randomized vs Gram (s)"
    r_r = t_rand / t_exact
    print(
        f"{label:<44} | {t_rand:10.2f} | {t_exact:10.2f} | {r_r:6.2f} | stddev err {rand_err:.0e}"
    )
    print(f"max |ΨᵀΨ - I| = {ortho_err:.1e}; stddevs vs the peer: {sd_err:.1e} (relative)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
