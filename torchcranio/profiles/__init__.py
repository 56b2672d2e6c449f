"""Orthogonal craniofacial profiles (thesis ch. 3): the public names of the profile pipeline and
the clinical tools on profile models.

Pipeline: :func:`extract_profiles` (3D head → closed outlines) → :func:`profile_landmarks`
(disc operator) → :func:`resample_profile` (corresponding points) → alignment (GPA / ECN) and
model building (:func:`torchcranio.build_profile_model`) → :func:`profile_distance` and
:func:`plot_profile_overlay`.

The outline geometry lives in :mod:`torchcranio.outlines` (below the models, which are built on
it) and is re-exported here; the clinical tools (:mod:`torchcranio.profiles.clinical`) use the
models and sit with the analysis layer. The submodules ``profiles.extraction``,
``profiles.resampling``, ``profiles.landmarks``, ``profiles.alignment`` and
``profiles.correspondence`` are deprecated paths to their ``outlines`` modules.
"""

from __future__ import annotations

from torchcranio.outlines import (
    PROFILE_LANDMARKS,
    SIDE_CHAIN,
    VIEWS,
    ECNResult,
    ProfileLayout,
    align_profiles,
    disc_operator,
    ecn_align,
    extract_profiles,
    fit_ellipse,
    flatten_ears,
    landmark_positions,
    neck_plane,
    outline_normals,
    profile_landmarks,
    profile_layout,
    resample_profile,
    view_coordinates,
)

# The correspondence tools import the registration layer, the clinical ones the models: both are
# imported on first use so that ``import torchcranio.profiles`` stays light.
_LAZY = {
    "tps_correspondence": "torchcranio.outlines.correspondence",
    "cpd_correspondence": "torchcranio.outlines.correspondence",
    "ProfileDistance": "torchcranio.profiles.clinical",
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
