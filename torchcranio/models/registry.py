"""The model classes of the native file format: one table, read by ``io`` and the lazy names.

Each built-in class is named here with the module that defines it and imported only when a file
asks for it, so that neither this table nor ``torchcranio.io`` imports the model layer up front.
Further classes (a user's own) join with :func:`register_model_class`.
"""

from __future__ import annotations

import importlib
from typing import Any

from torchcranio.errors import ModelError

__all__ = [
    "MODEL_CLASSES",
    "register_model_class",
    "registered_model_classes",
    "model_class",
    "model_class_name",
]

# name -> module of the built-in model classes (every one round-trips through the native format).
MODEL_CLASSES: dict[str, str] = {
    "LinearModel": "torchcranio.models.linear",
    "ShapeTextureModel": "torchcranio.models.shape_texture",
    "TextureMapModel": "torchcranio.models.texture",
    "SymmetryFactoredModel": "torchcranio.models.symmetry_factored",
    "ProfileModel": "torchcranio.models.profile",
    "JointProfileModel": "torchcranio.models.profile",
}

# name -> class, for the classes resolved or registered so far.
_REGISTRY: dict[str, type] = {}


def register_model_class(name: str, cls: type) -> type:
    """Make ``cls`` loadable from and savable to the native format under ``name``.

    ``cls`` must implement ``to_native(self) -> (dict[str, Tensor], dict)`` (JSON-serialisable
    metadata) and ``@classmethod from_native(cls, tensors, metadata)``. Returns ``cls``.
    """
    if not callable(getattr(cls, "to_native", None)) or not callable(
        getattr(cls, "from_native", None)
    ):
        raise ModelError(f"register_model_class: {cls!r} lacks to_native / from_native")
    _REGISTRY[str(name)] = cls
    return cls


def registered_model_classes() -> dict[str, type]:
    """The classes resolved or registered so far (built-ins appear once they are used)."""
    return dict(_REGISTRY)


def model_class(name: str, module: str | None = None) -> type | None:
    """The class registered under ``name``; None when there is none.

    A built-in (or the library module a file names) is imported on first use.
    """
    if name in _REGISTRY:
        return _REGISTRY[name]
    for mod in (MODEL_CLASSES.get(name), module):
        # Only the library's own modules are imported on the file's say-so.
        if not mod or not (mod == "torchcranio" or mod.startswith("torchcranio.")):
            continue
        try:
            loaded = importlib.import_module(mod)
        except ImportError:
            continue
        cls = getattr(loaded, name, None)
        if isinstance(cls, type):
            try:
                return register_model_class(name, cls)
            except ModelError:
                continue
    return None


def model_class_name(model: Any) -> str | None:
    """The name under which ``type(model)`` is registered (resolving a built-in), or None."""
    for name, cls in _REGISTRY.items():
        if type(model) is cls:
            return name
    name = type(model).__name__
    return name if model_class(name, type(model).__module__) is type(model) else None
