"""Metrics: model quality (compactness, generalisation, specificity) and correspondence."""

from torchcranio.metrics.correspondence import (
    landmark_error,
    nearest_point_error,
    symmetry_contour,
    symmetry_contour_error,
    tangential_error,
    true_correspondence_error,
)
from torchcranio.metrics.model import compactness, generalisation, plot_model_metrics, specificity
from torchcranio.metrics.two_sided import (
    ScanToSurfaceError,
    scan_to_surface_error,
    two_sided_error,
)

__all__ = [
    "compactness",
    "generalisation",
    "specificity",
    "plot_model_metrics",
    "nearest_point_error",
    "landmark_error",
    "symmetry_contour",
    "symmetry_contour_error",
    "true_correspondence_error",
    "tangential_error",
    "ScanToSurfaceError",
    "scan_to_surface_error",
    "two_sided_error",
]
