"""Model building: Procrustes alignment of collections, PCA and weighted PCA, build_model."""

from torchcranio.building.build import build_model, vertex_mass
from torchcranio.building.pca import PCAResult
from torchcranio.building.profile import build_joint_profile_model, build_profile_model
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.building.texture import build_texture_model
from torchcranio.geometry.gpa import GPAResult, generalized_procrustes

# ``pca`` stays the module (torchcranio.building.pca.pca is the function), so it is not re-bound.

__all__ = [
    "build_texture_model",
    "build_model",
    "vertex_mass",
    "generalized_procrustes",
    "GPAResult",
    "PCAResult",
    "build_symmetry_factored_model",
    "build_profile_model",
    "build_joint_profile_model",
]
