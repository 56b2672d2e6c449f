"""Files: model files (native safetensors + JSON, LYHM .mat, statismo .h5), meshes, landmarks."""

from torchcranio.io.landmarks import load_landmarks, save_landmarks
from torchcranio.io.meshes import load_mesh, save_mesh
from torchcranio.io.model_files import (
    describe,
    detect_format,
    load,
    register_model_class,
    save,
)

__all__ = [
    "load",
    "save",
    "describe",
    "detect_format",
    "register_model_class",
    "load_mesh",
    "save_mesh",
    "load_landmarks",
    "save_landmarks",
]
