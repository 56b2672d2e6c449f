"""Statistical models as PyTorch layers."""

from torchcranio.models.linear import FlexibilityModes, LinearModel, ShapeTextureModel
from torchcranio.models.symmetry_factored import SymmetryFactoredModel

__all__ = ["LinearModel", "ShapeTextureModel", "FlexibilityModes", "SymmetryFactoredModel"]
