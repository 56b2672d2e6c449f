"""Deprecated path: this module moved to :mod:`torchcranio.outlines.landmarks`."""

from __future__ import annotations

import warnings
from typing import Any

from torchcranio.outlines import landmarks as _moved

__all__ = list(_moved.__all__)

warnings.warn(
    "torchcranio.profiles.landmarks is deprecated; import from torchcranio.outlines.landmarks",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str) -> Any:
    return getattr(_moved, name)


def __dir__() -> list[str]:
    return dir(_moved)
