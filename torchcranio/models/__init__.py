"""Statistical models as PyTorch layers.

The classes are imported on first use, so that importing one model module (say
``torchcranio.models.linear``) does not load the profile models and their signal-processing
dependencies.
"""

from __future__ import annotations

from torchcranio.models.registry import MODEL_CLASSES

# The native-format classes come from the one table in ``registry``; FlexibilityModes is a
# result type, not a stored model.
_LAZY = {**MODEL_CLASSES, "FlexibilityModes": "torchcranio.models.flexibility"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchcranio.models' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [*_LAZY]
