"""Deprecated path: this module moved to :mod:`torchcranio.outlines.extraction`."""

from __future__ import annotations

import warnings
from typing import Any

from torchcranio.outlines import extraction as _moved

__all__ = list(_moved.__all__)

warnings.warn(
    "torchcranio.profiles.extraction is deprecated; import from torchcranio.outlines.extraction",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str) -> Any:
    return getattr(_moved, name)


def __dir__() -> list[str]:
    return dir(_moved)
