"""Deprecated path: this module moved to :mod:`torchcranio.outlines.resampling`."""

from __future__ import annotations

import warnings
from typing import Any

from torchcranio.outlines import resampling as _moved

__all__ = list(_moved.__all__)

warnings.warn(
    "torchcranio.profiles.resampling is deprecated; import from torchcranio.outlines.resampling",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str) -> Any:
    return getattr(_moved, name)


def __dir__() -> list[str]:
    return dir(_moved)
