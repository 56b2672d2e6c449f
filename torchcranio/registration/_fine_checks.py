"""Checks of :func:`~torchcranio.registration.fine.fine_fit`'s inputs and options.

Also the small numeric helpers that shape its inputs: the affine fit of the stiffness reference
and the distance cut-off of a step's closest-point pairs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from torchcranio._checks import (
    as_tensor,
    check_finite,
    check_indices,
    check_points,
    check_triangles,
    check_vertex_mask,
)
from torchcranio.errors import ParameterError, ShapeError


def _check_schedule(schedule: Sequence[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(s) for s in schedule)
    except TypeError as exc:
        raise ParameterError(
            f"schedule: expected a sequence of stiffnesses, got {schedule!r}"
        ) from exc
    if not out or not all(math.isfinite(s) and s > 0 for s in out):
        raise ParameterError(
            f"schedule: expected one or more positive finite stiffnesses, got {schedule!r}"
        )
    return out


def _check_target(target_points: Any, target_triangles: Any) -> tuple[torch.Tensor, Any]:
    """The scan as (N, 3) float64 points and its (F', 3) triangles, or None for a cloud."""
    x, xb = check_points(target_points, "target_points", dims=(3,), dtype=torch.float64)
    if xb:
        raise ShapeError(f"target_points: expected (N, 3), got shape {tuple(x.shape)}")
    x = x[0]
    ft = (
        None
        if target_triangles is None
        else check_triangles(target_triangles, x.shape[0], "target_triangles")
    )
    if ft is not None and ft.numel() == 0:
        ft = None
    return x, ft


def _check_reference(reference: Any, v: torch.Tensor, affine_reference: bool) -> torch.Tensor:
    """The (V, 3) stiffness reference, affinely fitted to ``v`` (V, 3) when asked."""
    ref = v if reference is None else as_tensor(reference, "reference", dtype=torch.float64)
    if ref.shape != v.shape:
        raise ShapeError(f"reference: expected {tuple(v.shape)}, got {tuple(ref.shape)}")
    check_finite(ref, "reference")
    if affine_reference:
        # The stiffness term penalises any deformation of a curved surface, scaling included:
        # the reference is first moved by the affine map that best fits it to the input.
        ref = _affine_fit(ref, v)
    return ref


def _check_observed(observed: Any, n_v: int) -> np.ndarray | None:
    """The optional (V,) bool mask of supported vertices, as numpy."""
    return None if observed is None else check_vertex_mask(observed, n_v, "observed").numpy()


def _check_options(
    schedule: Sequence[float],
    landmark_weight: float,
    point_weight: float,
    hold: float,
    iterations: int,
    max_angle: float,
    step: str,
    max_distance: float | None,
) -> tuple[float, ...]:
    """Check :func:`fine_fit`'s numeric options; return the stiffness schedule."""
    alphas = _check_schedule(schedule)
    for name, value in (
        ("landmark_weight", landmark_weight),
        ("point_weight", point_weight),
        ("hold", hold),
    ):
        if not (math.isfinite(float(value)) and float(value) >= 0):
            raise ParameterError(f"{name}: expected a finite number >= 0, got {value!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ParameterError(f"iterations: expected an integer >= 1, got {iterations!r}")
    if not 0 < float(max_angle) <= 180:
        raise ParameterError(f"max_angle: expected degrees in (0, 180], got {max_angle!r}")
    if step not in ("normal", "plane"):
        raise ParameterError(f"step: expected 'normal' or 'plane', got {step!r}")
    if max_distance is not None and not float(max_distance) > 0:
        raise ParameterError(f"max_distance: expected a positive number, got {max_distance!r}")
    return alphas


def _check_landmarks(
    landmark_ids: Any, landmark_targets: Any, n_v: int
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Check the optional landmarks: (L,) template ids and their (L, 3) scan positions."""
    lm_ids = lm_pos = None
    if (landmark_ids is None) != (landmark_targets is None):
        raise ParameterError("landmark_ids and landmark_targets: give both or neither")
    if landmark_ids is not None:
        lm_ids = check_indices(landmark_ids, n_v, "landmark_ids")
        lm_pos = as_tensor(landmark_targets, "landmark_targets", dtype=torch.float64)
        if lm_pos.shape != (lm_ids.numel(), 3):
            raise ShapeError(
                f"landmark_targets: expected ({lm_ids.numel()}, 3), got {tuple(lm_pos.shape)}"
            )
        check_finite(lm_pos, "landmark_targets")

    return lm_ids, lm_pos


def _cut(d: np.ndarray, max_distance: float | None, floor: float) -> float:
    if max_distance is not None:
        return float(max_distance)
    return max(3.0 * float(np.median(d)), floor) if d.size else floor


def _affine_fit(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``source`` (V, 3) moved by the affine map minimising ‖A·source + t − target‖."""
    h = torch.cat([source, torch.ones_like(source[:, :1])], 1)
    coef = torch.linalg.lstsq(h, target).solution  # (4, 3)
    return h @ coef
