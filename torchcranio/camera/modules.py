"""Cameras as ``nn.Module`` layers: thin holders of parameters that call the projections.

The rotation is stored as an axis-angle parameter (three unconstrained numbers, no
normalisation needed while optimising) and the scale or focal lengths as logarithms (always
positive). Both modules hold a batch of cameras, ``(B, ...)`` parameters.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from torchcranio._checks import check_finite
from torchcranio.camera.projection import _batch_param, _pinhole, _sop, _tensor
from torchcranio.camera.rotation import (
    as_rotation_matrix,
    axis_angle_to_matrix,
    matrix_to_axis_angle,
)
from torchcranio.errors import ParameterError, ShapeError

__all__ = ["ScaledOrthographicCamera", "PinholeCamera"]


def _axis_angle_param(rotation: Any, b: int | None, dtype: torch.dtype) -> torch.Tensor:
    if rotation is None:
        return torch.zeros(b or 1, 3, dtype=dtype)
    R = as_rotation_matrix(rotation).to(dtype)
    R = R.reshape(-1, 3, 3)
    if b is not None and R.shape[0] == 1:
        R = R.expand(b, 3, 3)
    # Matrix → axis-angle through kornia; a quaternion or axis-angle input round-trips exactly.
    return matrix_to_axis_angle(R.contiguous()).detach().clone()


def _positive(x: Any, name: str, b: int, width: int | None, dtype: torch.dtype) -> torch.Tensor:
    v = _tensor(x, name).to(dtype)
    check_finite(v, name)
    v = _batch_param(v, name, b, width)
    if bool((v <= 0).any()):
        raise ParameterError(f"{name}: expected positive values, got minimum {float(v.min()):.3g}")
    return v.clone()


def _device_of(*values: Any) -> torch.device:
    """The device of the first tensor among ``values`` (the CPU when none is a tensor)."""
    return next((v.device for v in values if isinstance(v, torch.Tensor)), torch.device("cpu"))


def _common_batch(sizes: set[int], names: str) -> int:
    """The one batch size above 1 among ``sizes`` (1 when every value is shared)."""
    sizes = sizes - {1}
    if len(sizes) > 1:
        raise ShapeError(f"{names}: batch sizes differ ({sizes})")
    return sizes.pop() if sizes else 1


def _check_points(points: torch.Tensor, b: int) -> tuple[torch.Tensor, bool]:
    if points.dim() == 2:
        points = points.unsqueeze(0)
    if points.dim() != 3 or points.shape[-1] != 3 or points.shape[0] not in (1, b):
        raise ShapeError(
            f"points: expected (N, 3) or ({b}, N, 3) for {b} cameras, got {tuple(points.shape)}"
        )
    return points.expand(b, -1, -1), True


class _RotatedCamera(nn.Module):
    """What both cameras share: a batch of (B, 3) axis-angle rotations, ``axis_angle``."""

    axis_angle: nn.Parameter

    @property
    def batch_size(self) -> int:
        return int(self.axis_angle.shape[0])

    @property
    def R(self) -> torch.Tensor:
        """(B, 3, 3) model-to-camera rotation matrices."""
        return axis_angle_to_matrix(self.axis_angle)


class ScaledOrthographicCamera(_RotatedCamera):
    """A batch of scaled orthographic cameras (thesis eq. 6.3) as a layer.

    ``forward(points (B, N, 3)) → s · (points @ R.T)[..., :2] + t`` of shape (B, N, 2).

    Args:
        rotation: initial rotation(s) in any form ``as_rotation_matrix`` accepts, or None
            (identity).
        scale: initial scale(s), scalar or (B,), image units per model unit.
        translation: initial translation(s), (2,) or (B, 2), image units; None for zero.
        batch_size: number of cameras B when every initial value is shared.

    Parameters: ``axis_angle`` (B, 3), ``log_scale`` (B,), ``translation`` (B, 2).

    Example:
        >>> cam = ScaledOrthographicCamera(scale=2.0, translation=[10.0, 0.0])
        >>> cam(torch.ones(1, 5, 3)).shape
        torch.Size([1, 5, 2])
    """

    def __init__(
        self,
        rotation: Any = None,
        scale: Any = 1.0,
        translation: Any = None,
        batch_size: int | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        dtype = dtype or torch.get_default_dtype()
        aa = _axis_angle_param(rotation, batch_size, dtype)
        sizes = {aa.shape[0], batch_size or 1}
        sc = _tensor(scale, "scale")
        if sc.dim() == 1:
            sizes.add(sc.shape[0])
        if translation is not None and _tensor(translation, "translation").dim() == 2:
            sizes.add(_tensor(translation, "translation").shape[0])
        b = _common_batch(sizes, "rotation, scale, translation")
        tr = torch.zeros(2) if translation is None else translation
        self.axis_angle = nn.Parameter(aa.expand(b, 3).clone())
        self.log_scale = nn.Parameter(_positive(scale, "scale", b, None, dtype).log())
        self.translation = nn.Parameter(
            _batch_param(_tensor(tr, "translation").to(dtype), "translation", b, 2).clone()
        )
        self.to(_device_of(rotation, scale, translation))  # the parameters follow the inputs

    @property
    def s(self) -> torch.Tensor:
        """(B,) scales."""
        return self.log_scale.exp()

    @property
    def t(self) -> torch.Tensor:
        """(B, 2) translations."""
        return self.translation

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Project (B, N, 3) (or shared (N, 3)) points to (B, N, 2) image points."""
        pts, _ = _check_points(points.to(self.translation.dtype), self.batch_size)
        return _sop(pts, self.R, self.s, self.t)

    def extra_repr(self) -> str:
        """Return the batch size for the module's printout."""
        return f"batch_size={self.batch_size}"


class PinholeCamera(_RotatedCamera):
    """A batch of pinhole cameras (OpenCV convention, no distortion) as a layer.

    ``forward(points (B, N, 3))``: ``X_c = points @ R.T + T``, ``u = f_x x_c / z_c + c_x``,
    ``v = f_y y_c / z_c + c_y``; (B, N, 2).

    Args:
        rotation: model-to-camera rotation(s), any form ``as_rotation_matrix`` accepts, or None.
        translation: (3,) or (B, 3) model-to-camera translation, model units.
        focal: scalar, (2,), or (B, 2) focal lengths, image units (pixels).
        principal_point: (2,) or (B, 2), image units.
        batch_size: number of cameras when every initial value is shared.

    Parameters: ``axis_angle`` (B, 3), ``translation`` (B, 3), ``log_focal`` (B, 2),
    ``principal_point`` (B, 2).
    """

    def __init__(
        self,
        rotation: Any = None,
        translation: Any = (0.0, 0.0, 1.0),
        focal: Any = 1.0,
        principal_point: Any = (0.0, 0.0),
        batch_size: int | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        dtype = dtype or torch.get_default_dtype()
        aa = _axis_angle_param(rotation, batch_size, dtype)
        sizes = {aa.shape[0], batch_size or 1}
        for name, v in (("translation", translation), ("focal", focal), ("pp", principal_point)):
            vt = _tensor(v, name)
            if vt.dim() == 2:
                sizes.add(vt.shape[0])
        b = _common_batch(sizes, "rotation, translation, focal, principal_point")
        self.axis_angle = nn.Parameter(aa.expand(b, 3).clone())
        tr = _tensor(translation, "translation").to(dtype)
        check_finite(tr, "translation")
        self.translation = nn.Parameter(_batch_param(tr, "translation", b, 3).clone())
        self.log_focal = nn.Parameter(_positive(focal, "focal", b, 2, dtype).log())
        pp = _tensor(principal_point, "principal_point").to(dtype)
        check_finite(pp, "principal_point")
        self.principal_point = nn.Parameter(_batch_param(pp, "principal_point", b, 2).clone())
        self.to(_device_of(rotation, translation, focal, principal_point))

    @property
    def focal(self) -> torch.Tensor:
        """(B, 2) focal lengths."""
        return self.log_focal.exp()

    @property
    def K(self) -> torch.Tensor:
        """(B, 3, 3) intrinsic matrices."""
        from torchcranio.camera.projection import intrinsic_matrix

        return intrinsic_matrix(self.focal, self.principal_point)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """Project (B, N, 3) (or shared (N, 3)) points to (B, N, 2) image points."""
        pts, _ = _check_points(points.to(self.translation.dtype), self.batch_size)
        return _pinhole(pts, self.R, self.translation, self.focal, self.principal_point)

    def extra_repr(self) -> str:
        """Return the batch size for the module's printout."""
        return f"batch_size={self.batch_size}"
