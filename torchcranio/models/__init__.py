"""Statistical models as PyTorch layers."""

from torchcranio.models.linear import FlexibilityModes, LinearModel, ShapeTextureModel
from torchcranio.models.profile import JointProfileModel, ProfileModel
from torchcranio.models.symmetry_factored import SymmetryFactoredModel
from torchcranio.models.texture import TextureMapModel

__all__ = ["LinearModel", "ShapeTextureModel", "FlexibilityModes", "SymmetryFactoredModel"]
__all__ += ["ProfileModel", "JointProfileModel", "TextureMapModel"]
