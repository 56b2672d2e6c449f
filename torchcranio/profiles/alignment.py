"""Deprecated path: this module moved to :mod:`torchcranio.outlines.alignment`."""

from __future__ import annotations

import warnings
from typing import Any

from torchcranio.outlines import alignment as _moved

__all__ = list(_moved.__all__)

warnings.warn(
    "torchcranio.profiles.alignment is deprecated; import from torchcranio.outlines.alignment",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str) -> Any:
    return getattr(_moved, name)


def __dir__() -> list[str]:
    return dir(_moved)
