"""torchcranio: statistical modelling of craniofacial shape in PyTorch.

Frame and units used throughout: millimetres; x towards the subject's left, y up, z forward;
symmetry plane x = 0; rigid motions act as ``points @ R.T + t``; model coefficients are in units of
standard deviations.
"""

from __future__ import annotations

from torchcranio.errors import (
    ConvergenceError,
    DegenerateInputError,
    DependencyError,
    FileFormatError,
    MeshError,
    ModelError,
    NonFiniteError,
    NotOrthonormalError,
    NumericalError,
    OutputError,
    ParameterError,
    ShapeError,
    TorchcranioError,
    UnitsError,
)
from torchcranio.models.registry import MODEL_CLASSES
from torchcranio.structures import Mesh, TextureAtlas, as_mesh

__version__ = "0.1.0"

# Public names that live in subpackages, imported on first use so that ``import torchcranio`` stays
# cheap and a subpackage's optional dependencies load only when that part is used.
# The model classes come from the one table of them (torchcranio.models.registry).
_LAZY: dict[str, str] = {
    **MODEL_CLASSES,
    "build_texture_model": "torchcranio.building.texture",
    "load": "torchcranio.io.model_files",
    "save": "torchcranio.io.model_files",
    "build_model": "torchcranio.building.build",
    "build_symmetry_factored_model": "torchcranio.building.symmetry_factored",
    "build_profile_model": "torchcranio.building.profile",
    "build_joint_profile_model": "torchcranio.building.profile",
    "render": "torchcranio.rendering",
    "fit_landmarks_2d": "torchcranio.fitting.landmarks",
    "fit_landmarks_3d": "torchcranio.fitting.landmarks",
    "fit_dense": "torchcranio.fitting.dense",
    "register": "torchcranio.registration.register",
    "ICPD": "torchcranio.registration.options",
    "CPDLB": "torchcranio.registration.options",
    "SACPDLB": "torchcranio.registration.options",
    "build_from_scans": "torchcranio.pipeline.build",
    "build_ear_model": "torchcranio.pipeline.ear",
    "merge_ear_model": "torchcranio.pipeline.ear",
}
_SUBMODULES = {
    "analysis",
    "building",
    "camera",
    "export",
    "fitting",
    "geometry",
    "io",
    "metrics",
    "models",
    "outlines",
    "profiles",
    "registration",
    "rendering",
    "symmetry",
    "synthetic",
    "texture",
}


def __getattr__(name: str):
    import importlib

    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        module = importlib.import_module(f"torchcranio.{name}")
        globals()[name] = module
        return module
    raise AttributeError(f"module 'torchcranio' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY) | _SUBMODULES)


__all__ = [
    "__version__",
    *_LAZY,
    "Mesh",
    "TextureAtlas",
    "as_mesh",
    "TorchcranioError",
    "ShapeError",
    "NonFiniteError",
    "ParameterError",
    "ModelError",
    "NotOrthonormalError",
    "FileFormatError",
    "MeshError",
    "DegenerateInputError",
    "NumericalError",
    "ConvergenceError",
    "DependencyError",
    "OutputError",
    "UnitsError",
]
