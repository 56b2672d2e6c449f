"""Validation and normalisation of CPD inputs: B padded pairs, their masks and the options.

Every pair is moved to zero mean and unit scale (the root mean squared distance to its centroid)
over its real points only, so that ``beta``, ``lam`` and ``tol`` mean the same at any scale
(pycpd issue 33) and padding changes nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_indices, check_point_pair
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError

__all__ = [
    "normalise",
    "normalise_batched",
    "Batch",
    "Options",
    "prepare",
    "options",
    "check_float",
]


def normalise(
    points: torch.Tensor, name: str = "points"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Centre and scale one point set: ``(points − mean) / scale``.

    ``scale`` is the root mean squared distance to the centroid. Both are computed in float64
    and the normalised points returned in the input dtype, so float32 data far from the origin
    (a 1e6 offset) or at any scale (1e-8) reach the float32 E-step without cancellation.

    Args:
        points: (N, D).
        name: the argument the points came from, for the error message.

    Returns:
        ``(normalised (N, D), mean (D,), scale scalar)``; raises
        :class:`DegenerateInputError` when all points coincide (their spread is at the rounding
        level of their coordinates).
    """
    mask = torch.ones(1, points.shape[0], dtype=torch.bool, device=points.device)
    xn, mean, scale = normalise_batched(points[None], mask, name)
    return xn[0], mean[0], scale[0]


def normalise_batched(
    points: torch.Tensor, mask: torch.Tensor, name: str = "points"
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`normalise` for B padded sets, each over its real points.

    Args:
        points: (B, N, D).
        mask: (B, N) bool, True = real point.
        name: for the error message.

    Returns:
        ``(normalised (B, N, D) with padded rows zero, mean (B, D), scale (B,))``.
    """
    x = points.double()
    mf = mask.to(torch.float64)[:, :, None]
    count = mf.sum(1)
    mean = (x * mf).sum(1) / count
    centred = (x - mean[:, None]) * mf
    scale = (centred.pow(2).sum(2, keepdim=True).sum(1) / count)[:, 0].sqrt()
    magnitude = (x.abs() * mf).amax((1, 2))
    eps = torch.finfo(points.dtype).eps
    bad = ~((scale > 4.0 * eps * magnitude) & (scale > 0.0))
    if bool(bad.any()):
        b = int(bad.nonzero()[0, 0])
        where = f" (batch element {b})" if points.shape[0] > 1 else ""
        raise DegenerateInputError(
            f"{name}: all {int(count[b, 0])} points coincide{where} (RMS spread "
            f"{float(scale[b]):.3g} at coordinates of magnitude {float(magnitude[b]):.3g}): "
            "nothing to register"
        )
    dtype = points.dtype
    return (centred / scale[:, None, None]).to(dtype), mean.to(dtype), scale.to(dtype)


def check_float(value: Any, name: str, low: float, high: float | None = None, *, open_low=True):
    """``value`` as a finite float in ``(low, high)`` (``[low, …`` when not ``open_low``)."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"{name}: expected a number, got {value!r}") from exc
    bad_low = v <= low if open_low else v < low
    if not math.isfinite(v) or bad_low or (high is not None and v >= high):
        rng = f"({low}, {high})" if high is not None else f"> {low}"
        if not open_low:
            rng = f"[{low}, {high})" if high is not None else f">= {low}"
        raise ParameterError(f"{name}: expected a value in {rng}, got {value!r}")
    return v


def _mask(mask: Any, name: str, batch: int, n: int, device: torch.device) -> torch.Tensor:
    if mask is None:
        return torch.ones(batch, n, dtype=torch.bool, device=device)
    m = as_tensor(mask, name)
    if m.dtype != torch.bool:
        raise ShapeError(f"{name}: expected a boolean mask, got dtype {m.dtype}")
    if m.dim() == 1:
        m = m.expand(batch, -1)
    if tuple(m.shape) != (batch, n):
        raise ShapeError(f"{name}: expected shape ({batch}, {n}) or ({n},), got {tuple(m.shape)}")
    return m.to(device)


@dataclass
class Batch:
    """B pairs, padded: the caller's source and the validated pieces the EM needs."""

    source: torch.Tensor  # (B, M, D) the caller's source rows, padding included
    x: torch.Tensor  # (B, N, D) targets, padded rows zero
    y: torch.Tensor  # (B, M, D) sources, padded rows zero
    x_mask: torch.Tensor  # (B, N) bool
    y_mask: torch.Tensor  # (B, M) bool
    prior: tuple[torch.Tensor, torch.Tensor] | None  # (K,) rows of the padded arrays
    batched: bool  # whether the caller passed a batch


def _prior(prior: Any, ym: torch.Tensor, xm: torch.Tensor):
    if prior is None:
        return None
    if not isinstance(prior, (tuple, list)) or len(prior) != 2:
        raise ParameterError("prior: expected a pair (source_ids, target_ids)")
    sid = check_indices(prior[0], ym.shape[1], "prior[0] (source_ids)").to(ym.device)
    tid = check_indices(prior[1], xm.shape[1], "prior[1] (target_ids)").to(ym.device)
    if sid.shape != tid.shape:
        raise ShapeError(
            f"prior: source_ids and target_ids differ in length, got {sid.shape[0]} and "
            f"{tid.shape[0]}"
        )
    if not bool(ym[:, sid].all() and xm[:, tid].all()):
        raise ParameterError("prior: known pairs must refer to unmasked points")
    return sid, tid


def prepare(
    source: Any, target: Any, source_mask: Any, target_mask: Any, prior: Any, extra_points: int
) -> Batch:
    """Validate the public arguments into a :class:`Batch` (D + ``extra_points`` points each)."""
    ys, xs, batched = check_point_pair(source, target, ("source", "target"))
    if ys.dtype not in (torch.float32, torch.float64):
        raise ShapeError(f"source, target: expected float32 or float64, got {ys.dtype}")
    batch = ys.shape[0]
    ym = _mask(source_mask, "source_mask", batch, ys.shape[1], ys.device)
    xm = _mask(target_mask, "target_mask", batch, xs.shape[1], ys.device)
    prior_ids = _prior(prior, ym, xm)
    d = ys.shape[-1]
    # At least D points (D + 1 for an affine map) in each set.
    min_points = d + extra_points
    for name, m in (("source", ym), ("target", xm)):
        counts = m.sum(1)
        if bool((counts < min_points).any()):
            b = int((counts < min_points).nonzero()[0, 0])
            raise DegenerateInputError(
                f"{name}: expected at least {min_points} points for D = {d}, got "
                f"{int(counts[b])}" + (f" in batch element {b}" if batch > 1 else "")
            )
    return Batch(
        source=ys,
        x=torch.where(xm[:, :, None], xs, 0.0),
        y=torch.where(ym[:, :, None], ys, 0.0),
        x_mask=xm,
        y_mask=ym,
        prior=prior_ids,
        batched=batched,
    )


@dataclass
class Options:
    """The EM options shared by the three CPD variants."""

    w: float
    max_iter: int
    tol: float
    sigma2: float | None
    sigma2_min: float | None
    prior_weight: float


def options(w, max_iter, tol, sigma2, sigma2_min, prior_weight) -> Options:
    """Validate the shared EM options."""
    w = check_float(w, "w", 0.0, 1.0, open_low=False)
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
        raise ParameterError(f"max_iter: expected a non-negative int, got {max_iter!r}")
    tol = check_float(tol, "tol", 0.0, open_low=False)
    if sigma2 is not None:
        sigma2 = check_float(sigma2, "sigma2", 0.0)
    if sigma2_min is not None:
        sigma2_min = check_float(sigma2_min, "sigma2_min", 0.0, open_low=False)
    prior_weight = check_float(prior_weight, "prior_weight", 0.0)
    return Options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)
