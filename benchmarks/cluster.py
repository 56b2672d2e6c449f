"""Throughput of the model-building job on a real Dask cluster.

Scans registered per minute with one and with two workers, each a separate ``dask worker`` process
on loopback, against the serial loop in the same run.

    python benchmarks/cluster.py [--scans 12] [--resolution 12] [--repeats 2]

The scheduler and workers are started as processes (``python -m dask scheduler`` / ``worker``),
warmed up with one job (imports, template), then timed over fresh output folders (``resume:
false``), so the figures are steady-state registration throughput, not start-up. The model step
(GPA + PCA) is included; it is a few milliseconds here. On a machine with C cores, W ≤ C workers
approach W times the serial rate; on a shared or loaded machine they cannot.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchcranio.io import save_landmarks, save_mesh  # noqa: E402
from torchcranio.pipeline import build_from_scans  # noqa: E402
from torchcranio.synthetic import population, scan  # noqa: E402


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def local_cluster_processes(n_workers: int, logs: Path):
    """A scheduler and ``n_workers`` single-threaded workers as separate processes."""
    from dask.distributed import Client

    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    procs = []
    try:
        cmds = [["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"]]
        cmds += [
            ["worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
             "--local-directory", str(logs / f"w{i}-space")]
            for i in range(n_workers)
        ]  # fmt: skip
        for i, cmd in enumerate(cmds):
            with (logs / f"{n_workers}-{i}.log").open("wb") as fh:
                procs.append(
                    subprocess.Popen(
                        [sys.executable, "-m", "dask", *cmd], env=env, stdout=fh, stderr=fh
                    )
                )
        with Client(address, timeout="180s") as client:
            client.wait_for_workers(n_workers, timeout=300)
        yield address
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()


def _config(scans: Path, out: Path, res: int, **execution) -> dict:
    return {
        "scans": str(scans),
        "output": str(out),
        "template": {"synthetic": res},
        "registration": {"method": "cpd_lb", "options": {"max_points": 1000}},
        "metrics": {"enabled": False},
        "resume": False,
        "save_meshes": False,
        "execution": {"threads": 1, **execution},
    }


def _rate(cfg: dict, n: int, repeats: int, root: Path, tag: str) -> float:
    """Best scans per minute over ``repeats`` fresh runs."""
    best = 0.0
    for r in range(repeats):
        cfg = {**cfg, "output": str(root / f"{tag}-{r}")}
        t0 = time.perf_counter()
        res = build_from_scans(cfg)
        dt = time.perf_counter() - t0
        assert res.n_failed == 0, [(i["name"], i["error"]) for i in res.items if i["error"]]
        best = max(best, 60.0 * n / dt)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=12)
    ap.add_argument("--resolution", type=int, default=12)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        scans = root / "scans"
        scans.mkdir()
        pop = population(args.scans, seed=11, resolution=args.resolution)
        for i in range(args.scans):
            s = scan(pop.vertices[i], seed=100 + i, noise=0.2, density=14)
            save_mesh(s, scans / f"s{i:03d}.ply")
            save_landmarks(s.landmarks, scans / f"s{i:03d}.json")
        base = _config(scans, root / "warm", args.resolution)
        build_from_scans({**base, "output": str(root / "warm-serial")})  # template, imports
        rates = {"serial": _rate(base, args.scans, args.repeats, root, "serial")}
        for n in (1, 2):
            with local_cluster_processes(n, root) as address:
                cfg = _config(scans, root / "x", args.resolution, executor="dask", address=address)
                build_from_scans({**cfg, "output": str(root / f"warm-{n}")})
                rates[f"dask, {n} worker{'s' if n > 1 else ''}"] = _rate(
                    cfg, args.scans, args.repeats, root, f"dask{n}"
                )
    print(f"{args.scans} scans, template resolution {args.resolution}, method cpd_lb")
    print(f"{'executor':<18} {'scans/min':>10} {'vs serial':>10}")
    for name, rate in rates.items():
        print(f"{name:<18} {rate:10.1f} {rate / rates['serial']:9.2f}x")
    print(f"2 workers / 1 worker: {rates['dask, 2 workers'] / rates['dask, 1 worker']:.2f}x")
    load = " ".join(f"{v:.2f}" for v in os.getloadavg())
    print(f"load average: {load} on {os.cpu_count()} cores")


if __name__ == "__main__":
    main()
