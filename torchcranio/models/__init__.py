"""Statistical models as PyTorch layers.

The classes are imported on first use, so that importing one model module (say
``torchcranio.models.linear``) does not load the profile models and their signal-processing
dependencies.
"""

from __future__ import annotations

_LAZY = {
    "LinearModel": "torchcranio.models.linear",
    "ShapeTextureModel": "torchcranio.models.linear",
    "FlexibilityModes": "torchcranio.models.linear",
    "SymmetryFactoredModel": "torchcranio.models.symmetry_factored",
    "ProfileModel": "torchcranio.models.profile",
    "JointProfileModel": "torchcranio.models.profile",
    "TextureMapModel": "torchcranio.models.texture",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchcranio.models' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = ["LinearModel", "ShapeTextureModel", "FlexibilityModes", "SymmetryFactoredModel"]
__all__ += ["ProfileModel", "JointProfileModel", "TextureMapModel"]
