"""Statistical models as PyTorch layers."""

from torchcranio.models.linear import FlexibilityModes, LinearModel, ShapeTextureModel

__all__ = ["LinearModel", "ShapeTextureModel", "FlexibilityModes"]
