"""Batched 2D landmark fitting against a per-image Python loop over eos-py.

Case: 68 landmarks, a K = 100 component model (float32), noisy landmarks (1 px) of random
shapes seen by random scaled orthographic cameras (yaw/pitch/roll up to ±35°). Targets: at least
5 000 fits/s on 2 cores and at least 10x the eos loop's throughput, same run.

* ours: ``torchcranio.fitting.fit_landmarks_2d`` with its default iterations (linear start, then
  Levenberg-Marquardt with early stopping), one call on the whole batch.
* peer: eos-py per image in a Python loop: ``estimate_orthographic_projection_linear`` then
  ``fit_shape_to_landmarks_linear``, alternated 5 times (the iteration count of eos's own
  ``fit_shape_and_pose``), with the same prior (``lambda = prior``, detector SD 1).

Both fit the same landmarks with the same model; the table also reports throughput per CPU-second
(process time, which a loaded machine distorts less than wall time) and each method's mean RMS
reprojection error (ours minimises the energy exactly, so it is at most eos's).

    python benchmarks/fitting.py [--quick]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np
import torch

from torchcranio import LinearModel
from torchcranio.camera import axis_angle_to_matrix
from torchcranio.fitting import fit_landmarks_2d

N_VERTICES, K, L = 2000, 100, 68
PRIOR = 1.0
EOS_ALTERNATIONS = 5


def make_model(seed: int = 0) -> LinearModel:
    """A head-sized random model: ellipsoid mean (mm), orthonormal components, decaying SDs."""
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(N_VERTICES, 3, generator=g, dtype=torch.float64)
    mean = d / d.norm(dim=1, keepdim=True) * torch.tensor([75.0, 100.0, 90.0], dtype=torch.float64)
    q, _ = torch.linalg.qr(torch.randn(3 * N_VERTICES, K, generator=g, dtype=torch.float64))
    sd = 3.0 * math.sqrt(N_VERTICES) / torch.arange(1, K + 1, dtype=torch.float64)
    return LinearModel(mean, q.T.reshape(K, N_VERTICES, 3), sd, dtype=torch.float32)


def make_landmarks(model: LinearModel, ids: torch.Tensor, b: int, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    c = torch.randn(b, K, generator=g)
    R = axis_angle_to_matrix((torch.rand(b, 3, generator=g) * 2 - 1) * math.radians(35))
    s = 2 + torch.rand(b, generator=g) * 2
    t = torch.randn(b, 2, generator=g) * 50 + 300
    X = model(c)[:, ids]
    x = s[:, None, None] * (X @ R.transpose(1, 2))[..., :2] + t[:, None]
    return x + torch.randn(x.shape, generator=g)


def eos_fit(eos, pca, mean: np.ndarray, basis: np.ndarray, x: np.ndarray, ids: list[int]) -> float:
    """One image with eos-py; returns its RMS reprojection error."""
    img = [np.asarray(p, dtype=np.float32).reshape(2, 1) for p in x]
    c = np.zeros(K, dtype=np.float32)
    P = np.zeros((3, 4), dtype=np.float32)
    P[2, 3] = 1.0
    for _ in range(EOS_ALTERNATIONS):
        X = mean + np.einsum("k,kld->ld", c, basis)  # (L, 3) current landmarks
        mp = [np.asarray([*p, 1.0], dtype=np.float32).reshape(4, 1) for p in X]
        cam = eos.fitting.estimate_orthographic_projection_linear(img, mp, False, 0)
        P[:2, :3] = cam.s * np.asarray(cam.R)[:2]
        P[:2, 3] = cam.s * np.array([cam.tx, cam.ty])
        c = np.asarray(
            eos.fitting.fit_shape_to_landmarks_linear(
                pca, P, img, ids, np.array([], dtype=np.float32), PRIOR, None, 1.0, 0.0
            ),
            dtype=np.float32,
        )
    X = mean + np.einsum("k,kld->ld", c, basis)
    proj = (X @ P[:2, :3].T) + P[:2, 3]
    return float(np.sqrt(((proj - x) ** 2).sum(-1).mean()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller batch, fewer repeats")
    args = parser.parse_args()
    batch, repeats, n_eos = (1024, 3, 30) if args.quick else (4096, 3, 100)

    model = make_model()
    ids = torch.randperm(N_VERTICES, generator=torch.Generator().manual_seed(2))[:L]
    x = make_landmarks(model, ids, batch)

    fit_landmarks_2d(model, x[:512], ids, prior=PRIOR)  # warm-up
    times, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fit = fit_landmarks_2d(model, x, ids, prior=PRIOR)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    ours = batch / statistics.median(times)
    ours_cpu = batch / statistics.median(cpu)
    # The same with one thread: on a loaded machine the second core may not be there.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    one = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fit_landmarks_2d(model, x, ids, prior=PRIOR)
        one.append(time.perf_counter() - t0)
    torch.set_num_threads(threads)
    ours_one = batch / statistics.median(one)
    ours_rms = float(fit.reprojection_error[:n_eos].mean())

    try:
        import eos
    except ImportError:  # pragma: no cover - eos-py is a test extra
        eos = None
    peer, peer_rms, peer_cpu = float("nan"), float("nan"), float("nan")
    if eos is not None:
        comps = model.components.detach()
        pca = eos.morphablemodel.PcaModel(
            model.mean.detach().reshape(-1).numpy(),
            comps.reshape(K, -1).T.contiguous().numpy(),
            (model.stddev.detach() ** 2).numpy(),
            [[0, 1, 2]],
        )
        mean = model.mean.detach()[ids].numpy()
        basis = (comps[:, ids] * model.stddev.detach()[:, None, None]).numpy()  # (K, L, 3)
        xs, idl = x[:n_eos].numpy(), [int(i) for i in ids]
        eos_times, eos_cpu, errs = [], [], []
        for _ in range(max(1, repeats // 2)):
            t0, c0 = time.perf_counter(), time.process_time()
            errs = [eos_fit(eos, pca, mean, basis, xi, idl) for xi in xs]
            eos_times.append(time.perf_counter() - t0)
            eos_cpu.append(time.process_time() - c0)
        peer = n_eos / statistics.median(eos_times)
        peer_cpu = n_eos / statistics.median(eos_cpu)
        peer_rms = float(np.mean(errs))

    print(f"threads: {threads}, batch {batch}, eos images {n_eos}, load {os.getloadavg()[0]:.1f}")
    print(f"{'case':58s} | {'ours':>9s} | {'peer':>9s} | {'ratio':>6s}")
    print("-" * 92)
    name = f"2D fit, {L} landmarks, K={K}: fits/s (eos-py loop)"
    print(f"{name:58s} | {ours:9.0f} | {peer:9.0f} | {ours / peer:6.1f}")
    name = "same, ours on 1 thread"
    print(f"{name:58s} | {ours_one:9.0f} | {peer:9.0f} | {ours_one / peer:6.1f}")
    name = "same, fits per CPU-second (less sensitive to machine load)"
    print(f"{name:58s} | {ours_cpu:9.0f} | {peer_cpu:9.0f} | {ours_cpu / peer_cpu:6.1f}")
    name = "mean RMS reprojection error, px (lower is better)"
    print(f"{name:58s} | {ours_rms:9.4f} | {peer_rms:9.4f} | {ours_rms / peer_rms:6.3f}")
    print(
        f"ours: {fit.iterations} LM iterations, converged {float(fit.converged.float().mean()):.3f}"
    )


if __name__ == "__main__":
    main()
