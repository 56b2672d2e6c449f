"""Camera projections as batched, differentiable functions.

Scaled orthographic projection (SOP), thesis §6.1.1 eq. 6.2-6.3:
``SOP(X; R, t, s) = s · P_o R X + t`` with ``P_o`` keeping the first two coordinates, so for row
vectors ``x = s · (X @ R.T)[..., :2] + t``. The depth is dropped: SOP is the limit of a pinhole
camera whose distance to the object is large against the object's depth, with
``s = focal / distance``.

Pinhole projection (OpenCV convention, as ``cv2.projectPoints`` without distortion): camera-frame
points ``X_c = X @ R.T + T`` with ``z_c > 0`` in front of the camera, and
``u = f_x · x_c / z_c + c_x``, ``v = f_y · y_c / z_c + c_y``.
"""

from __future__ import annotations

from typing import Any

import torch

from torchcranio._checks import as_tensor, check_finite, check_points
from torchcranio.camera.rotation import as_rotation_matrix
from torchcranio.errors import ShapeError

__all__ = [
    "scaled_orthographic_projection",
    "pinhole_projection",
    "intrinsic_matrix",
]


def _tensor(x: Any, name: str) -> torch.Tensor:
    """``as_tensor`` that keeps a Python number 0-dimensional.

    Numpy's ``ascontiguousarray`` would make it (1,), which reads as a batch of one.
    """
    if isinstance(x, (int, float)) and not isinstance(x, bool):
        return torch.tensor(float(x))
    return as_tensor(x, name)


def _sop(points: torch.Tensor, R: torch.Tensor, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Trusted SOP: points (B, N, 3), R (B, 3, 3), s (B,), t (B, 2) → (B, N, 2)."""
    # Only the first two rows of R are needed: (B, N, 3) @ (B, 3, 2).
    return s[:, None, None] * (points @ R[:, :2].transpose(1, 2)) + t[:, None, :]


def _pinhole(
    points: torch.Tensor,
    R: torch.Tensor,
    T: torch.Tensor,
    focal: torch.Tensor,
    principal: torch.Tensor,
) -> torch.Tensor:
    """Trusted pinhole: points (B, N, 3), R (B, 3, 3), T (B, 3), focal (B, 2), principal (B, 2)."""
    xc = points @ R.transpose(1, 2) + T[:, None, :]
    return focal[:, None, :] * xc[..., :2] / xc[..., 2:3] + principal[:, None, :]


def _batch_param(v: torch.Tensor, name: str, b: int, width: int | None) -> torch.Tensor:
    """A per-camera parameter as (B,) (``width`` None) or (B, width), broadcasting a shared one."""
    if width is None:
        if v.dim() == 0 or v.shape == (1,):
            return v.reshape(1).expand(b)
        if v.shape == (b,):
            return v
        raise ShapeError(f"{name}: expected a scalar or shape ({b},), got {tuple(v.shape)}")
    if v.dim() == 0:  # one value for every coordinate (a single focal length, say)
        return v.reshape(1, 1).expand(b, width)
    if v.shape == (width,):
        return v.reshape(1, width).expand(b, width)
    if v.dim() == 2 and v.shape[0] in (1, b) and v.shape[1] in (1, width):
        return v.expand(b, width)
    raise ShapeError(f"{name}: expected shape ({width},) or ({b}, {width}), got {tuple(v.shape)}")


def _camera_inputs(
    points: Any, rotation: Any, params: dict[str, tuple[Any, int]]
) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor], bool]:
    """Validate points, rotation and camera parameters; broadcast them to one batch size.

    ``params`` maps a name to ``(value, batched_dim)``: the value is batched when it has
    ``batched_dim`` dimensions. Returns ``(points (B, N, 3), R (B, 3, 3), params, batched)``.
    """
    pts, pts_batched = check_points(points, "points", dims=(3,))
    R = as_rotation_matrix(rotation).to(dtype=pts.dtype, device=pts.device)
    if R.dim() > 3:
        raise ShapeError(
            f"rotation: expected one rotation or a (B, ...) batch, got {tuple(R.shape)}"
        )
    vals = {}
    # int(): under tracing (ONNX export) sizes are 0-dim tensors, which a set cannot compare.
    sizes = {int(pts.shape[0])} if pts_batched else set()
    if R.dim() == 3:
        sizes.add(int(R.shape[0]))
    for name, (value, bdim) in params.items():
        v = _tensor(value, name).to(dtype=pts.dtype, device=pts.device)
        check_finite(v, name)
        vals[name] = v
        if v.dim() == bdim:
            sizes.add(int(v.shape[0]))
    sizes.discard(1)
    if len(sizes) > 1:
        raise ShapeError(f"points, rotation and camera parameters: batch sizes differ ({sizes})")
    batched = pts_batched or R.dim() == 3 or any(v.dim() == params[n][1] for n, v in vals.items())
    b = sizes.pop() if sizes else 1
    if pts.shape[0] not in (1, b):
        raise ShapeError(f"points: expected batch 1 or {b}, got shape {tuple(pts.shape)}")
    # Expand only what is shared: expanding an already batched tensor would write its batch size
    # into a traced graph as a constant.
    if pts.shape[0] != b:
        pts = pts.expand(b, -1, -1)
    R = R.reshape(-1, 3, 3)
    if R.shape[0] != b:
        R = R.expand(b, 3, 3)
    return pts, R, vals, batched


def scaled_orthographic_projection(
    points: Any, rotation: Any, scale: Any, translation: Any
) -> torch.Tensor:
    """Scaled orthographic projection, thesis eq. 6.3: ``s · (points @ R.T)[..., :2] + t``.

    Args:
        points: (B, N, 3) or (N, 3) float tensor, model units (millimetres).
        rotation: (B, 3, 3) / (3, 3) matrix, (B, 4) / (4,) quaternion ``(w, x, y, z)`` or
            (B, 3) / (3,) axis-angle (see :func:`~torchcranio.camera.as_rotation_matrix`).
        scale: (B,) or scalar, image units per model unit (focal length / distance).
        translation: (B, 2) or (2,), image units.

    Returns:
        (B, N, 2) image points, or (N, 2) when nothing was batched.

    Example:
        >>> scaled_orthographic_projection(torch.ones(4, 3), torch.eye(3), 2.0, torch.zeros(2))[0]
        tensor([2., 2.])
    """
    pts, R, v, batched = _camera_inputs(
        points, rotation, {"scale": (scale, 1), "translation": (translation, 2)}
    )
    b = pts.shape[0]
    s = _batch_param(v["scale"], "scale", b, None)
    t = _batch_param(v["translation"], "translation", b, 2)
    out = _sop(pts, R, s, t)
    return out if batched else out[0]


def pinhole_projection(
    points: Any,
    rotation: Any,
    translation: Any,
    focal: Any,
    principal_point: Any = 0.0,
) -> torch.Tensor:
    """Pinhole projection (OpenCV convention, no distortion).

    ``X_c = points @ R.T + T``; ``u = f_x x_c / z_c + c_x``, ``v = f_y y_c / z_c + c_y``. Points
    must lie in front of the camera (``z_c > 0``); others project to meaningless positions.

    Args:
        points: (B, N, 3) or (N, 3) float tensor, model units.
        rotation: model-to-camera rotation, any form accepted by ``as_rotation_matrix``.
        translation: (B, 3) or (3,) model-to-camera translation T, model units.
        focal: scalar, (2,) or (B, 2) focal lengths in image units (pixels).
        principal_point: scalar, (2,) or (B, 2), image units.

    Returns:
        (B, N, 2) image points, or (N, 2) when nothing was batched.

    Example:
        >>> pinhole_projection(torch.tensor([[0.0, 0.0, 1.0]]), torch.eye(3), torch.zeros(3),
        ...                    500.0, torch.tensor([320.0, 240.0]))
        tensor([[320., 240.]])
    """
    pts, R, v, batched = _camera_inputs(
        points,
        rotation,
        {
            "translation": (translation, 2),
            "focal": (focal, 2),
            "principal_point": (principal_point, 2),
        },
    )
    b = pts.shape[0]
    T = _batch_param(v["translation"], "translation", b, 3)
    f = _batch_param(v["focal"], "focal", b, 2)
    c = _batch_param(v["principal_point"], "principal_point", b, 2)
    out = _pinhole(pts, R, T, f, c)
    return out if batched else out[0]


def intrinsic_matrix(focal: Any, principal_point: Any = 0.0) -> torch.Tensor:
    """The (3, 3) or (B, 3, 3) intrinsic matrix ``[[f_x, 0, c_x], [0, f_y, c_y], [0, 0, 1]]``.

    Args:
        focal: scalar, (2,) or (B, 2) focal lengths.
        principal_point: scalar, (2,) or (B, 2).
    """
    f = _tensor(focal, "focal")
    if not f.is_floating_point():
        f = f.to(torch.get_default_dtype())
    pp = _tensor(principal_point, "principal_point").to(f)
    f2 = f.reshape(1, 1).expand(1, 2) if f.dim() == 0 else f.reshape(-1, 2)
    pp2 = pp.reshape(1, 1).expand(1, 2) if pp.dim() == 0 else pp.reshape(-1, 2)
    b = max(f2.shape[0], pp2.shape[0])
    f2, pp2 = f2.expand(b, 2), pp2.expand(b, 2)
    K = torch.zeros(b, 3, 3, dtype=f.dtype, device=f.device)
    K[:, 0, 0], K[:, 1, 1] = f2[:, 0], f2[:, 1]
    K[:, 0, 2], K[:, 1, 2] = pp2[:, 0], pp2[:, 1]
    K[:, 2, 2] = 1.0
    return K if (f.dim() == 2 or pp.dim() == 2) else K[0]
