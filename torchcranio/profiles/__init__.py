"""Orthogonal craniofacial profiles (thesis ch. 3).

The public names of the profile pipeline and the clinical tools on profile models.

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

from torchcranio import outlines as _outlines

# Every outline name is outlines' own object, looked up on first use; the clinical tools use the
# models and are imported on first use too, so that ``import torchcranio.profiles`` stays light.
_CLINICAL = ("ProfileDistance", "profile_distance", "plot_profile_overlay")


def __getattr__(name: str):
    if name in _CLINICAL:
        from torchcranio.profiles import clinical

        value = getattr(clinical, name)
    elif name in _outlines.__all__:
        value = getattr(_outlines, name)
    else:
        raise AttributeError(f"module 'torchcranio.profiles' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [*_outlines.__all__, *_CLINICAL]
