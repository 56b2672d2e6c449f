"""Progress bars for the long loops of the library (tqdm), on a terminal by default."""

from __future__ import annotations

import sys
from typing import Any

__all__ = ["progress_bar", "show_progress"]


def show_progress(progress: bool | None) -> bool:
    """Whether to show a bar: ``progress`` when given, else whether stderr is a terminal."""
    if progress is None:
        return bool(getattr(sys.stderr, "isatty", lambda: False)())
    return bool(progress)


class _Silent:
    """The calls of a tqdm bar, doing nothing (no bar wanted)."""

    def update(self, n: int = 1) -> None:
        """Do nothing."""

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        """Do nothing."""

    def close(self) -> None:
        """Do nothing."""


def progress_bar(total: int, desc: str, unit: str, progress: bool | None) -> Any:
    """A tqdm bar of ``total`` steps on stderr, or a silent stand-in when none is wanted.

    Args:
        total: number of steps.
        desc: label in front of the bar.
        unit: name of one step ("scan", "iter").
        progress: True shows the bar, False never, None when stderr is a terminal.

    Returns:
        An object with tqdm's ``update``, ``set_postfix_str`` and ``close``.
    """
    if not show_progress(progress):
        return _Silent()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit=unit, leave=False)
