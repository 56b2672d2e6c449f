"""Fitting models to data: 2D and 3D landmarks and whole scans; batched and differentiable.

2D landmarks through a scaled orthographic camera (thesis §6.1.1), 3D landmarks through a
similarity, and whole scans by trimmed-ICP dense fitting.
"""

from torchcranio.fitting.dense import DenseFit, fit_dense, pad_scans
from torchcranio.fitting.landmarks import LandmarkFit, fit_landmarks_2d, fit_landmarks_3d

__all__ = [
    "LandmarkFit",
    "DenseFit",
    "fit_landmarks_2d",
    "fit_landmarks_3d",
    "fit_dense",
    "pad_scans",
]
