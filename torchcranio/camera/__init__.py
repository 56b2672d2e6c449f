"""Cameras: scaled orthographic and pinhole projections, rotations and camera estimates.

Scaled orthographic (thesis §6.1.1, eq. 6.2-6.3) and pinhole projections as batched differentiable
functions and layers, rotation conversions (through kornia) and the linear camera estimates that
start landmark fitting.
"""

from torchcranio.camera.estimation import (
    ScaledOrthographic,
    estimate_affine_camera,
    estimate_scaled_orthographic,
    nearest_scaled_orthographic,
)
from torchcranio.camera.modules import PinholeCamera, ScaledOrthographicCamera
from torchcranio.camera.projection import (
    intrinsic_matrix,
    pinhole_projection,
    scaled_orthographic_projection,
)
from torchcranio.camera.rotation import (
    as_rotation_matrix,
    axis_angle_to_matrix,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    quaternion_to_matrix,
)

__all__ = [
    "ScaledOrthographic",
    "ScaledOrthographicCamera",
    "PinholeCamera",
    "scaled_orthographic_projection",
    "pinhole_projection",
    "intrinsic_matrix",
    "estimate_affine_camera",
    "nearest_scaled_orthographic",
    "estimate_scaled_orthographic",
    "as_rotation_matrix",
    "axis_angle_to_matrix",
    "quaternion_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
]
