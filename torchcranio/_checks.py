"""Input validation shared by every public function.

Public entry points validate once, through these helpers, and raise typed errors whose messages
name the argument, what was expected and what was received. Inner functions trust their inputs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from torchcranio.errors import NonFiniteError, ParameterError, ShapeError

__all__ = ["as_tensor", "check_finite", "check_points", "check_indices", "check_shape"]


def as_tensor(
    x: Any,
    name: str,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Convert ``x`` (tensor, numpy array or nested sequence) to a tensor.

    Float inputs keep their precision unless ``dtype`` is given; integer or boolean inputs are
    converted to ``dtype`` when it is given. Raises :class:`ShapeError` if ``x`` cannot be read as
    a numeric array.
    """
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            arr = np.asarray(x)
        except Exception as exc:  # ragged sequences and the like
            raise ShapeError(
                f"{name}: expected an array-like of numbers, got {type(x).__name__}"
            ) from exc
        if arr.dtype == object or not (
            np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_
        ):
            raise ShapeError(f"{name}: expected numbers, got an array of dtype {arr.dtype}")
        # np.ascontiguousarray would promote 0-d arrays to 1-d; keep scalars scalar.
        t = torch.from_numpy(np.array(arr, order="C", copy=True))
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device)
    return t


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise :class:`NonFiniteError` if ``x`` holds NaN or Inf."""
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        n_bad = int((~torch.isfinite(x)).sum())
        raise NonFiniteError(f"{name}: {n_bad} of {x.numel()} values are NaN or infinite")


def check_shape(x: torch.Tensor, name: str, shape: Sequence[int | None]) -> None:
    """Check ``x.shape`` against a pattern where ``None`` matches any size.

    Example: ``check_shape(R, "R", (None, 3, 3))``.
    """
    if x.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


def check_points(
    x: Any,
    name: str,
    dims: Sequence[int] = (2, 3),
    dtype: torch.dtype | None = None,
    min_points: int = 1,
) -> tuple[torch.Tensor, bool]:
    """Validate a point set given as ``(N, D)`` or batched ``(B, N, D)``.

    Returns the points as a floating tensor of shape ``(B, N, D)`` and whether the input was
    batched, so that callers can return unbatched results for unbatched inputs. Integer inputs
    become the default float dtype unless ``dtype`` is given.
    """
    t = as_tensor(x, name)
    if not t.is_floating_point():
        t = t.to(dtype or torch.get_default_dtype())
    elif dtype is not None:
        t = t.to(dtype)
    if t.dim() not in (2, 3):
        raise ShapeError(f"{name}: expected (N, D) or (B, N, D) points, got shape {tuple(t.shape)}")
    if t.shape[-1] not in dims:
        raise ShapeError(
            f"{name}: expected the last dimension D in {tuple(dims)}, got shape {tuple(t.shape)}"
        )
    if t.shape[-2] < min_points:
        raise ShapeError(
            f"{name}: expected at least {min_points} points, got shape {tuple(t.shape)}"
        )
    check_finite(t, name)
    batched = t.dim() == 3
    return (t if batched else t.unsqueeze(0)), batched


def check_indices(idx: Any, n: int, name: str) -> torch.Tensor:
    """Validate a 1-D integer index tensor into a range of size ``n``; returns it as int64."""
    t = as_tensor(idx, name)
    if t.is_floating_point() or t.dtype == torch.bool:
        raise ShapeError(f"{name}: expected integer indices, got dtype {t.dtype}")
    t = t.long().reshape(-1) if t.dim() == 0 else t.long()
    if t.dim() != 1:
        raise ShapeError(f"{name}: expected a 1-D index array, got shape {tuple(t.shape)}")
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n):
        raise ParameterError(
            f"{name}: indices must lie in [0, {n}), got range [{int(t.min())}, {int(t.max())}]"
        )
    return t
