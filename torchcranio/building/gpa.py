"""Deprecated path: generalised Procrustes analysis lives in :mod:`torchcranio.geometry.gpa`."""

from __future__ import annotations

import warnings

from torchcranio.geometry.gpa import GPAResult, generalized_procrustes

__all__ = ["GPAResult", "generalized_procrustes"]

warnings.warn(
    "torchcranio.building.gpa is deprecated; import from torchcranio.geometry.gpa",
    DeprecationWarning,
    stacklevel=2,
)
