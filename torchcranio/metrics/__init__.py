"""Metrics: model quality (compactness, generalisation, specificity) and correspondence."""

from torchcranio.metrics.model import compactness, generalisation, plot_model_metrics, specificity

__all__ = ["compactness", "generalisation", "specificity", "plot_model_metrics"]
