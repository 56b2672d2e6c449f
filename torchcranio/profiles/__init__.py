"""Orthogonal craniofacial profiles (thesis ch. 3): outlines of 3D heads in the side, top and front
views, profile landmarks, resampling into correspondence, alignment and clinical tools.

Pipeline: :func:`extract_profiles` (3D head → closed outlines) → :func:`profile_landmarks`
(disc operator) → :func:`resample_profile` (corresponding points) → alignment (GPA / ECN) and
model building (:func:`torchcranio.build_profile_model`) → :func:`profile_distance` and
:func:`plot_profile_overlay`. The clinical and correspondence tools use the model and registration
layers, so they are imported on first use.
"""

from __future__ import annotations

from torchcranio.profiles.extraction import (
    VIEWS,
    extract_profiles,
    flatten_ears,
    landmark_positions,
    neck_plane,
    view_coordinates,
)
from torchcranio.profiles.landmarks import PROFILE_LANDMARKS, disc_operator, profile_landmarks
from torchcranio.profiles.resampling import (
    SIDE_CHAIN,
    ProfileLayout,
    fit_ellipse,
    profile_layout,
    resample_profile,
)

_LAZY = {
    "ECNResult": "torchcranio.profiles.alignment",
    "ecn_align": "torchcranio.profiles.alignment",
    "align_profiles": "torchcranio.profiles.alignment",
    "tps_correspondence": "torchcranio.profiles.correspondence",
    "cpd_correspondence": "torchcranio.profiles.correspondence",
    "ProfileDistance": "torchcranio.profiles.clinical",
    "outline_normals": "torchcranio.profiles.clinical",
    "profile_distance": "torchcranio.profiles.clinical",
    "plot_profile_overlay": "torchcranio.profiles.clinical",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchcranio.profiles' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "VIEWS",
    "PROFILE_LANDMARKS",
    "SIDE_CHAIN",
    "ProfileLayout",
    "extract_profiles",
    "flatten_ears",
    "landmark_positions",
    "neck_plane",
    "view_coordinates",
    "disc_operator",
    "profile_landmarks",
    "fit_ellipse",
    "profile_layout",
    "resample_profile",
    *_LAZY,
]
