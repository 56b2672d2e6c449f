"""Worker lifecycle of the ``processes`` executor, with the command line as users run it.

The job killed by PID leaves no worker behind (within 5 s), and SIGTERM or a terminal's Ctrl-C
cancels the pending scans, keeps the finished ones and writes the report.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

psutil = pytest.importorskip("psutil")


ROOT = Path(__file__).resolve().parents[2]
RES = 8
N_SCANS = 20
START_TIMEOUT = 180.0  # spawning two workers that import torch, on a loaded machine


@pytest.fixture(scope="module")
def scans(tmp_path_factory, scan_writer):
    folder = tmp_path_factory.mktemp("scans")
    scan_writer(
        folder, N_SCANS, population_seed=6, scan_seed=40, resolution=RES, name="head_{i:02d}"
    )
    return folder


def _start(scans: Path, out: Path, new_session: bool = False) -> subprocess.Popen:
    import yaml

    cfg = {
        "scans": str(scans),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"max_points": 600}},
        "metrics": {"enabled": False},
        "execution": {"executor": "processes", "workers": 2, "threads": 1},
    }
    path = out.parent / f"{out.name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "torchcranio.cli", "build", str(path)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=new_session,
    )


def _workers_busy(job: subprocess.Popen, out: Path) -> list:
    """Wait until both pool workers exist and the first result is on disk; the descendants."""
    parent = psutil.Process(job.pid)
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        assert job.poll() is None, job.communicate()
        kids = parent.children(recursive=True)
        workers = [p for p in kids if "spawn_main" in " ".join(p.cmdline())]
        done = list((out / "registered").glob("*.safetensors"))
        # Signal while most scans are still pending: under heavy load this process may be
        # starved for seconds while the workers run on, and a job that has already finished
        # exits 0 whatever it is sent.
        if len(workers) == 2 and done and len(done) <= N_SCANS // 2:
            return kids
        time.sleep(0.1)
    raise AssertionError("the pool never started working")


def _none_alive(procs: list, within: float) -> list:
    deadline = time.monotonic() + within
    alive = procs
    while alive and time.monotonic() < deadline:
        alive = [p for p in alive if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
        time.sleep(0.05)
    return alive


def _cleanup(job: subprocess.Popen, procs: list) -> None:
    for p in [*procs]:
        try:
            p.kill()
        except psutil.Error:
            pass
    if job.poll() is None:
        job.kill()
    job.communicate(timeout=30)


def test_killing_the_job_by_pid_leaves_no_worker(scans, tmp_path):
    out = tmp_path / "kill"
    job = _start(scans, out)
    kids: list = []
    try:
        kids = _workers_busy(job, out)
        os.kill(job.pid, signal.SIGKILL)
        job.wait(timeout=30)
        alive = _none_alive(kids, within=5.0)
        assert not alive, [(p.pid, p.cmdline()) for p in alive]
    finally:
        _cleanup(job, kids)


@pytest.mark.parametrize("how", ["sigterm", "ctrl-c"])
def test_signals_cancel_pending_items_and_keep_finished_ones(scans, tmp_path, how):
    out = tmp_path / how
    job = _start(scans, out, new_session=how == "ctrl-c")
    kids: list = []
    try:
        kids = _workers_busy(job, out)
        if how == "sigterm":
            os.kill(job.pid, signal.SIGTERM)
        else:  # a terminal sends SIGINT to the whole foreground process group
            os.killpg(job.pid, signal.SIGINT)
        _, err = job.communicate(timeout=60)
        assert job.returncode == (143 if how == "sigterm" else 130), err.decode()
        assert "interrupted" in err.decode() and "Traceback" not in err.decode()
        assert re.search(
            rf"interrupted: \d+ of {N_SCANS} scans saved; rerun the same command to resume",
            err.decode(),
        ), err.decode()
        alive = _none_alive(kids, within=5.0)
        assert not alive, [(p.pid, p.cmdline()) for p in alive]
        report = json.loads((out / "report.json").read_text())
        status = {r["name"]: r["status"] for r in report["items"]}
        assert len(status) == N_SCANS
        assert "cancelled" in status.values()
        finished = {p.stem for p in (out / "registered").glob("*.safetensors")}
        assert finished and {n for n, s in status.items() if s == "done"} <= finished
    finally:
        _cleanup(job, kids)
