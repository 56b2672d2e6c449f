"""Atomic file writes: write a hidden temporary beside the target, then rename it over the target.

A reader never sees half a file, and a process killed mid-write leaves only a temporary named
``.<stem>.<pid>.tmp<suffix>``, which :data:`TEMPORARY_NAME` recognises (with the writer's process
id, so that a later run can tell a dead writer's leftovers from a live one's).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["TEMPORARY_NAME", "temporary_path", "atomic_write"]

# ``.<stem>.<pid>.tmp`` plus the target's suffix, which writers that pick a format by extension
# (PLY, PNG, safetensors) need.
TEMPORARY_NAME = re.compile(r"^\.(?P<stem>.+)\.(?P<pid>\d+)\.tmp(\..+)?$")


def temporary_path(path: str | os.PathLike) -> Path:
    """Return the hidden sibling ``.<stem>.<pid>.tmp<suffix>`` of ``path``.

    :func:`atomic_write` writes this file first.
    """
    p = Path(path)
    return p.with_name(f".{p.stem}.{os.getpid()}.tmp{p.suffix}")


@contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Give a temporary path to write in place of ``path``.

    Rename it over ``path`` when the block ends normally, delete it when the block raises.

    The rename (``os.replace``) is atomic within one filesystem, which the sibling guarantees.

    Example:
        >>> import tempfile
        >>> target = Path(tempfile.mkdtemp()) / "report.md"
        >>> with atomic_write(target) as tmp:
        ...     _ = tmp.write_text("done")
        >>> target.read_text()
        'done'
    """
    target = Path(path)
    tmp = temporary_path(target)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
