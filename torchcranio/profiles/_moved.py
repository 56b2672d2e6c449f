"""The forwarding behind the deprecated ``torchcranio.profiles.<module>`` paths."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable
from typing import Any


def forward(old: str, new: str) -> tuple[list[str], Callable[[str], Any], Callable[[], list[str]]]:
    """Warn that module ``old`` moved to ``new``.

    Return the ``__all__``, ``__getattr__`` and ``__dir__`` that make ``old`` give ``new``'s objects
    (private helpers included).
    """
    module = importlib.import_module(new)
    # stacklevel 3: past this function and the old module's body, to the importing code.
    warnings.warn(f"{old} is deprecated; import from {new}", DeprecationWarning, stacklevel=3)

    def __getattr__(name: str) -> Any:
        return getattr(module, name)

    def __dir__() -> list[str]:
        return dir(module)

    return list(module.__all__), __getattr__, __dir__
