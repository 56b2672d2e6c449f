"""Rotation parametrisations: axis-angle, unit quaternion and matrix, through kornia.

Every camera of :mod:`torchcranio.camera` accepts its rotation in any of the three forms and works
with the matrix inside. The conversions are kornia's (``kornia.geometry.conversions``); axis-angle
goes to a matrix through the unit quaternion, which keeps the matrix orthonormal to rounding and
its gradient finite at the zero rotation. Quaternions are ``(w, x, y, z)``, scalar first, as in
kornia. Rotations act on row vectors as ``points @ R.T`` (docs/CONVENTIONS.md).
"""

from __future__ import annotations

from typing import Any

import torch
from kornia.geometry import conversions

from torchcranio._checks import as_tensor, check_finite, check_shape
from torchcranio.errors import ParameterError, ShapeError

__all__ = [
    "as_rotation_matrix",
    "axis_angle_to_matrix",
    "quaternion_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
]

_KINDS = ("axis_angle", "quaternion", "matrix")


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of axis-angle vectors (..., 3), angle in radians.

    Goes through the unit quaternion (kornia), which is exact for every angle, and keeps the
    result orthonormal and its gradient finite at the zero rotation. Only the shape is checked.

    Example:
        >>> axis_angle_to_matrix(torch.tensor([0.0, 0.0, torch.pi / 2])).round() + 0.0  # no -0.
        tensor([[ 0., -1.,  0.],
                [ 1.,  0.,  0.],
                [ 0.,  0.,  1.]])
    """
    check_shape(axis_angle, "axis_angle", ["...", 3])
    return conversions.quaternion_to_rotation_matrix(
        conversions.axis_angle_to_quaternion(axis_angle)
    )


def quaternion_to_matrix(quaternion: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) ``(w, x, y, z)``, normalised first."""
    check_shape(quaternion, "quaternion", ["...", 4])
    return conversions.quaternion_to_rotation_matrix(quaternion)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (..., 3), angle in [0, π], of rotation matrices (..., 3, 3)."""
    check_shape(R, "R", ["...", 3, 3])
    return conversions.rotation_matrix_to_axis_angle(R)


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (..., 4) ``(w, x, y, z)`` of rotation matrices (..., 3, 3)."""
    check_shape(R, "R", ["...", 3, 3])
    return conversions.rotation_matrix_to_quaternion(R)


def as_rotation_matrix(
    rotation: Any, kind: str | None = None, name: str = "rotation"
) -> torch.Tensor:
    """Rotation matrices from any of the three parametrisations.

    Args:
        rotation: (..., 3) axis-angle (radians), (..., 4) quaternion ``(w, x, y, z)`` or
            (..., 3, 3) matrix.
        kind: "axis_angle", "quaternion" or "matrix"; None guesses from the trailing shape
            (a trailing (3, 3) is read as a matrix: pass ``kind="axis_angle"`` for three
            axis-angle vectors).
        name: argument name used in error messages.

    Returns:
        (..., 3, 3) rotation matrices, floating dtype of the input (integers become the default
        float dtype).

    Raises:
        ShapeError: the trailing shape fits none of the forms or contradicts ``kind``.
        ParameterError: unknown ``kind``, or a matrix that is not a proper rotation.
        NonFiniteError: NaN or Inf values.

    Example:
        >>> as_rotation_matrix(torch.tensor([1.0, 0.0, 0.0, 0.0]))
        tensor([[1., 0., 0.],
                [0., 1., 0.],
                [0., 0., 1.]])
    """
    r = as_tensor(rotation, name)
    if not r.is_floating_point():
        r = r.to(torch.get_default_dtype())
    check_finite(r, name)
    if kind is None:
        if r.dim() >= 2 and r.shape[-2:] == (3, 3):
            kind = "matrix"
        elif r.dim() >= 1 and r.shape[-1] == 4:
            kind = "quaternion"
        elif r.dim() >= 1 and r.shape[-1] == 3:
            kind = "axis_angle"
        else:
            raise ShapeError(
                f"{name}: expected (..., 3) axis-angle, (..., 4) quaternion or (..., 3, 3) "
                f"matrix, got shape {tuple(r.shape)}"
            )
    if kind not in _KINDS:
        raise ParameterError(f"kind: expected one of {_KINDS} or None, got {kind!r}")
    if kind == "matrix":
        check_shape(r, name, ["...", 3, 3])
        _check_proper_rotation(r, name)
        return r
    want = 3 if kind == "axis_angle" else 4
    check_shape(r, f"{name} (kind={kind!r})", ["...", want])
    if kind == "quaternion":
        if bool((r.norm(dim=-1) == 0).any()):
            raise ParameterError(f"{name}: a quaternion of norm 0 is not a rotation")
        return quaternion_to_matrix(r)
    return axis_angle_to_matrix(r)


def _check_proper_rotation(R: torch.Tensor, name: str) -> None:
    """Raise :class:`ParameterError` unless ``RᵀR = I`` and ``det R = +1`` to a loose tolerance."""
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    tol = 1e-3 if R.dtype in (torch.float16, torch.bfloat16) else 1e-4
    err = (R.detach().transpose(-1, -2) @ R.detach() - eye).abs().amax() if R.numel() else 0.0
    if float(err) > tol:
        raise ParameterError(f"{name}: not orthonormal (max |RᵀR − I| = {float(err):.3g})")
    if R.numel() and bool((torch.linalg.det(R.detach()) < 0).any()):
        raise ParameterError(f"{name}: determinant −1, a reflection, not a rotation")
