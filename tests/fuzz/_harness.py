"""The fuzz suite's one assertion, shared by every target.

``outcome(target, names, fn, *args)`` runs ``fn`` under a per-case time limit and accepts two
outcomes only: a result without NaN or infinite values (the inputs are finite unless a case
says otherwise), or a :class:`~torchcranio.errors.TorchcranioError` whose message names one of
``names`` (the arguments or the file). Any other exception, a non-finite output or a case over
its time limit fails the test. Each case is counted per target for the long profile's report.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio.errors import TorchcranioError

# Per-case limit, seconds (a hang is a failure, not a slow pass).
CASE_TIMEOUT = float(os.environ.get("TORCHCRANIO_FUZZ_TIMEOUT", "20"))
COUNTS: dict[str, Counter] = {}


class CaseTimeout(BaseException):
    """A case ran past its limit (a BaseException, so no ``except Exception`` swallows it)."""


@contextmanager
def time_limit(seconds: float):
    def expire(signum: int, frame: Any) -> None:
        raise CaseTimeout(f"the case ran longer than {seconds:g} s")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _tensors(obj: Any, depth: int = 0) -> Iterable[torch.Tensor | np.ndarray]:
    if depth > 4:
        return
    if isinstance(obj, (torch.Tensor, np.ndarray)):
        yield obj
    elif isinstance(obj, float):
        yield np.asarray(obj)
    elif isinstance(obj, torch.nn.Module):
        yield from (p for p in obj.parameters())
        yield from (b for b in obj.buffers())
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _tensors(v, depth + 1)
    elif isinstance(obj, (tuple, list)):
        for v in obj:
            yield from _tensors(v, depth + 1)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _tensors(getattr(obj, f.name), depth + 1)


def _finite(obj: Any) -> bool:
    for t in _tensors(obj):
        if isinstance(t, torch.Tensor):
            if t.is_floating_point() and not bool(torch.isfinite(t.detach()).all()):
                return False
        elif t.dtype.kind == "f" and not np.isfinite(t).all():
            return False
    return True


def outcome(
    target: str,
    names: Sequence[str],
    fn: Callable[..., Any],
    *args: Any,
    finite_input: bool = True,
    **kwargs: Any,
) -> Any:
    """Run one case; returns the result (None after a typed error)."""
    counts = COUNTS.setdefault(target, Counter())
    counts["cases"] += 1
    try:
        with time_limit(CASE_TIMEOUT):
            result = fn(*args, **kwargs)
    except TorchcranioError as exc:
        msg = str(exc)
        if not any(str(n) in msg for n in names):
            counts["unnamed"] += 1
            raise AssertionError(
                f"{target}: {type(exc).__name__} names none of {list(names)}: {msg}"
            ) from exc
        counts["typed_error"] += 1
        return None
    except CaseTimeout:
        counts["timeout"] += 1
        raise
    except Exception:
        counts["untyped_error"] += 1
        raise
    if finite_input and not _finite(result):
        counts["non_finite"] += 1
        raise AssertionError(f"{target}: non-finite output from finite input")
    counts["result"] += 1
    return result


def dump_counts(path: str | os.PathLike) -> None:
    """Write the counts of this process (merged by tests/fuzz/run_long.py)."""
    data = {k: dict(v) for k, v in COUNTS.items()}
    Path(path).write_text(json.dumps(data, indent=1))


def finite_floats(low: float = -1e6, high: float = 1e6) -> dict[str, Any]:
    return {"min_value": low, "max_value": high, "allow_nan": False, "allow_infinity": False}
