"""The Dask executor on a real cluster.

A scheduler and two workers started as separate processes on loopback (``dask scheduler``, ``dask
worker tcp://127.0.0.1:PORT``), the job pointed at it with ``execution.address``. The model equals
the serial one; a worker killed by PID mid-job costs nothing: the job finishes with every scan
present once.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

distributed = pytest.importorskip("dask.distributed")

from torchcranio.pipeline import build_from_scans  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
RES = 8
N_SCANS = 8
START_TIMEOUT = 180.0  # three processes importing dask (and then torch) on a loaded machine


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def scans(tmp_path_factory, scan_writer):
    folder = tmp_path_factory.mktemp("scans")
    scan_writer(folder, N_SCANS, population_seed=7, scan_seed=60, resolution=RES)
    return folder


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """(address, worker processes) of a scheduler and two single-threaded workers."""
    logs = tmp_path_factory.mktemp("dask")
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    dask = [sys.executable, "-m", "dask"]
    procs: list[subprocess.Popen] = []

    def start(args: list[str], log: str) -> subprocess.Popen:
        with (logs / log).open("wb") as fh:
            p = subprocess.Popen([*dask, *args], env=env, stdout=fh, stderr=subprocess.STDOUT)
        procs.append(p)
        return p

    try:
        start(["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"], "s.log")
        workers = [
            start(
                [
                    "worker",
                    address,
                    "--nthreads",
                    "1",
                    "--no-nanny",
                    "--no-dashboard",
                    "--name",
                    f"w{i}",
                    "--local-directory",
                    str(logs / f"w{i}-space"),
                ],
                f"w{i}.log",
            )
            for i in range(2)
        ]
        with distributed.Client(address, timeout=f"{START_TIMEOUT}s") as client:
            deadline = time.monotonic() + START_TIMEOUT
            while len(client.scheduler_info()["workers"]) < 2:
                dead = [p.args for p in procs if p.poll() is not None]
                assert not dead, f"{dead} exited; logs in {logs}"
                assert time.monotonic() < deadline, f"workers did not arrive; logs in {logs}"
                time.sleep(0.2)
        yield address, workers
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=20)


def _config(folder: Path, out: Path, **execution) -> dict:
    return {
        "scans": str(folder),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"max_points": 600}},
        "metrics": {"enabled": False},
        "execution": {"threads": 1, **execution},
    }


def _same_model(a, b) -> None:
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(a.stddev, b.stddev, rtol=1e-6, atol=1e-8)
    sign = (a.components * b.components).flatten(1).sum(1).sign()
    torch.testing.assert_close(a.components * sign[:, None, None], b.components, rtol=0, atol=1e-6)


def test_real_cluster_gives_the_serial_model(scans, cluster, tmp_path):
    address, _ = cluster
    serial = build_from_scans(_config(scans, tmp_path / "serial"))
    got = build_from_scans(_config(scans, tmp_path / "dask", executor="dask", address=address))
    assert [r["status"] for r in got.items] == ["done"] * N_SCANS
    _same_model(got.model, serial.model)


def test_killing_a_worker_mid_job(scans, cluster, tmp_path):
    import json

    import yaml

    address, workers = cluster
    out = tmp_path / "kill"
    path = tmp_path / "kill.yaml"
    path.write_text(yaml.safe_dump(_config(scans, out)))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    # The job as users run it, in its own process; this process only watches the scheduler.
    job = subprocess.Popen(
        [sys.executable, "-m", "torchcranio.cli", "build", str(path), "--address", address],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    try:
        with distributed.Client(address, timeout="60s") as client:
            pids = client.run(os.getpid)  # worker address → PID
            victim = None
            deadline = time.monotonic() + START_TIMEOUT
            while victim is None and time.monotonic() < deadline and job.poll() is None:
                busy = [w for w, keys in client.processing().items() if keys]
                done = list((out / "registered").glob("*.safetensors"))
                if len(busy) == 2 and done and len(done) < N_SCANS - 2:
                    victim = pids[busy[0]]
                time.sleep(0.05)
        assert victim is not None, "the cluster never had both workers busy"
        assert victim in {w.pid for w in workers}
        os.kill(victim, signal.SIGKILL)
        _, err = job.communicate(timeout=600)
        assert job.returncode == 0, err.decode()
    finally:
        if job.poll() is None:
            job.kill()
            job.communicate()
    report = json.loads((out / "report.json").read_text())
    names = [r["name"] for r in report["items"]]
    assert sorted(names) == sorted(f"head_{i}" for i in range(N_SCANS))  # each once
    assert [r["status"] for r in report["items"]] == ["done"] * N_SCANS
    files = sorted(p.stem for p in (out / "registered").glob("*.safetensors"))
    assert files == sorted(names)
    assert report["model"]["n_scans"] == N_SCANS
