"""Where the items of the model-building job run: a loop, a local process pool, a Dask cluster.

Each executor is a generator of item records (:func:`torchcranio.pipeline.jobs.register_item`)
in completion order. Closing it early, which is what happens when the job is interrupted
(Ctrl-C, SIGTERM), cancels the items not yet started and stops the ones running; finished
results are already on disk and a rerun resumes from them.

Pool workers never outlive the job: each blocks, in a thread, on a pipe whose only write end the
job holds, and exits the moment it reads end-of-file, which happens when the job stops them or
dies (killed, even by SIGKILL: the kernel closes the pipe). They ignore SIGINT, so a Ctrl-C in
the terminal reaches the job alone, which then cancels the pending items and stops them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

from torchcranio.errors import DependencyError

__all__ = ["EXECUTORS", "JobCancelled", "cancel_on_sigterm", "failed_record"]

# How long a stopped pool's workers get to exit before they are killed, seconds.
_STOP_GRACE = 2.0


class JobCancelled(KeyboardInterrupt):
    """The job was stopped by a signal (SIGTERM; Ctrl-C raises KeyboardInterrupt itself)."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by signal {signal.Signals(signum).name}")
        self.signum = signum


@contextlib.contextmanager
def cancel_on_sigterm() -> Iterator[None]:
    """Turn SIGTERM into :class:`JobCancelled` in the main thread while the job runs.

    Then ``kill PID`` stops it the way Ctrl-C does (pending items cancelled, report written).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, _frame: Any) -> None:
        raise JobCancelled(signum)

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def failed_record(task: dict[str, Any], exc: BaseException) -> dict[str, Any]:
    """The record of an item that failed outside :func:`register_item` (a dead worker...)."""
    return {
        "name": task["name"],
        "status": "failed",
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": None,
        "qc": {},
        "timings": {},
        "file": None,
        "seconds": 0.0,
        "fingerprint": task["fingerprint"],
    }


Item = Callable[[dict[str, Any]], dict[str, Any]]


def run_serial(
    tasks: list[dict[str, Any]], _cfg: Any, _client: Any, item: Item
) -> Iterator[dict[str, Any]]:
    for task in tasks:
        yield item(task)


# -- process pool ------------------------------------------------------------------------------
def _watch_parent(lifeline: Any) -> None:
    """Block on the read end of a pipe whose only write end the job holds.

    It reports EOF the moment the job closes it (stop) or dies, even by SIGKILL; then this worker
    exits at once.
    """
    try:
        while True:
            lifeline.recv_bytes()
    except (EOFError, OSError):
        pass
    os._exit(3)


def _worker_init(lifeline: Any) -> None:
    """Runs first in every pool worker: SIGINT belongs to the job; exit with it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_watch_parent, args=(lifeline,), daemon=True).start()


def _stop_pool(pool: Any, lifeline: Any) -> None:
    """Cancel what has not started, stop the workers, reap them."""
    procs = getattr(pool, "_processes", None)  # shutdown() drops the handles: take them first
    procs = list(procs.values()) if isinstance(procs, dict) else []
    lifeline.close()  # every worker sees EOF and exits
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        p.join(_STOP_GRACE)
        if p.is_alive():
            p.kill()
            p.join(_STOP_GRACE)


def run_processes(
    tasks: list[dict[str, Any]], cfg: Any, _client: Any, item: Item
) -> Iterator[dict[str, Any]]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: a forked child would inherit the parent's torch thread pools in an unknown state.
    ctx = multiprocessing.get_context("spawn")
    reader, lifeline = ctx.Pipe(duplex=False)
    pool = ProcessPoolExecutor(
        cfg.execution["workers"], mp_context=ctx, initializer=_worker_init, initargs=(reader,)
    )
    finished = False
    try:
        futures = {pool.submit(item, t): t for t in tasks}
        reader.close()  # the workers hold their own copies of the read end
        for fut in as_completed(futures):
            try:
                record = fut.result()
            except Exception as exc:  # a worker that died (memory, signal) fails its item only
                record = failed_record(futures[fut], exc)
            yield record
        finished = True
    finally:
        if finished:
            pool.shutdown(wait=True)
            lifeline.close()
        else:  # interrupted, or the consumer stopped early
            _stop_pool(pool, lifeline)


# -- Dask --------------------------------------------------------------------------------------
def run_dask(
    tasks: list[dict[str, Any]], cfg: Any, client: Any, item: Item
) -> Iterator[dict[str, Any]]:
    """Run items as Dask tasks.

    On ``client``, on the scheduler at ``execution.address`` or on a LocalCluster. A worker lost
    mid-item is survived: the scheduler runs its items again elsewhere, and since each result lands
    in one file by an atomic rename, each scan is present once.
    """
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise DependencyError(
            "execution.executor='dask' needs dask.distributed: pip install 'torchcranio[cluster]'"
        ) from exc
    own: list[Any] = []
    if client is None:
        if cfg.execution["address"] is not None:
            client = _connect(Client, cfg.execution["address"])
        else:
            cluster = LocalCluster(
                n_workers=cfg.execution["workers"],
                threads_per_worker=1,
                processes=cfg.execution["dask_processes"],
                dashboard_address=None,
            )
            own.append(cluster)
            client = Client(cluster)
        own.insert(0, client)
    futures: dict[Any, dict[str, Any]] = {}
    try:
        futures = {
            client.submit(item, t, key=f"register-{t['name']}-{t['fingerprint']}"): t for t in tasks
        }
        for fut in as_completed(list(futures)):
            try:
                record = fut.result()
            except Exception as exc:
                record = failed_record(futures[fut], exc)
            yield record
    finally:
        pending = [f for f in futures if not f.done()]
        if pending:
            with contextlib.suppress(Exception):
                client.cancel(pending)
        for obj in own:
            with contextlib.suppress(Exception):
                obj.close()


def _connect(client_cls: Any, address: str) -> Any:
    from torchcranio.errors import ParameterError

    try:
        return client_cls(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise ParameterError(
            f"config.execution.address: no Dask scheduler answers at {address!r} ({exc})"
        ) from exc


EXECUTORS: dict[str, Callable[..., Iterator[dict[str, Any]]]] = {
    "serial": run_serial,
    "processes": run_processes,
    "dask": run_dask,
}
