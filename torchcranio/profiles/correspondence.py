"""Deprecated path: this module moved to :mod:`torchcranio.outlines.correspondence`."""

from __future__ import annotations

import warnings
from typing import Any

from torchcranio.outlines import correspondence as _moved

__all__ = list(_moved.__all__)

warnings.warn(
    "torchcranio.profiles.correspondence is deprecated; "
    "import from torchcranio.outlines.correspondence",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str) -> Any:
    return getattr(_moved, name)


def __dir__() -> list[str]:
    return dir(_moved)
