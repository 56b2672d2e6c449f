"""Closed 2D outlines of 3D heads (thesis ch. 3).

Extraction in the side, top and front views, outline landmarks, resampling into correspondence,
alignment (GPA / ECN), outline normals and correspondence by template deformation (TPS, 2D CPD).

This is the geometry under the profile models (:mod:`torchcranio.models.profile`); the clinical
tools on those models live in :mod:`torchcranio.profiles`, which also re-exports these names.
The correspondence tools use the registration layer, so they are imported on first use.
"""

from __future__ import annotations

from torchcranio.outlines.alignment import ECNResult, align_profiles, ecn_align
from torchcranio.outlines.extraction import (
    VIEWS,
    extract_profiles,
    flatten_ears,
    landmark_positions,
    neck_plane,
    view_coordinates,
)
from torchcranio.outlines.landmarks import PROFILE_LANDMARKS, disc_operator, profile_landmarks
from torchcranio.outlines.normals import outline_normals
from torchcranio.outlines.resampling import (
    SIDE_CHAIN,
    ProfileLayout,
    fit_ellipse,
    profile_layout,
    resample_profile,
)

_LAZY = {
    "tps_correspondence": "torchcranio.outlines.correspondence",
    "cpd_correspondence": "torchcranio.outlines.correspondence",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchcranio.outlines' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "VIEWS",
    "PROFILE_LANDMARKS",
    "SIDE_CHAIN",
    "ProfileLayout",
    "ECNResult",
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
    "ecn_align",
    "align_profiles",
    "outline_normals",
    *_LAZY,
]
