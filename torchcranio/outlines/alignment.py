"""Similarity alignment of corresponding profiles: 2D GPA and the Ellipse-Centre-Nasion frame.

Thesis §3.1.3. GPA (Gower 1975, via :func:`torchcranio.geometry.gpa.generalized_procrustes`)
aligns every profile to the common mean. The ECN frame of Pears and Duncan instead fixes each
profile by its own cranium: the origin at the centre of the ellipse fitted to the cranial points,
the rotation such that the centre-to-nasion direction is a common direction, and (optionally) the
scale such that the centre-to-nasion distance is a common size. The face, which varies most, then
no longer pulls the cranial alignment.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_points
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.outlines.resampling import ProfileLayout, _fit_ellipse

__all__ = ["ECNResult", "ecn_align", "align_profiles"]


class ECNResult(NamedTuple):
    """Result of :func:`ecn_align` (``aligned = s * (profiles - centre) @ R.T``).

    Attributes:
        aligned: (S, P, 2) or (P, 2) aligned profiles.
        centre: (S, 2) ellipse centres, millimetres.
        R: (S, 2, 2) rotations.
        s: (S,) scales (ones without ``scale``).
        direction: (2,) unit direction the centre-to-reference vectors are turned to.
        size: centre-to-reference distance after scaling, millimetres.
    """

    aligned: torch.Tensor
    centre: torch.Tensor
    R: torch.Tensor
    s: torch.Tensor
    direction: torch.Tensor
    size: float


def _rotation(angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def ecn_align(
    profiles: Any,
    layout: ProfileLayout,
    scale: bool = True,
    direction: Any = None,
    size: float | None = None,
) -> ECNResult:
    """Ellipse-Centre-Nasion alignment of resampled profiles (§3.1.3, Pears and Duncan).

    Args:
        profiles: (S, P, 2) or (P, 2) profiles resampled with ``layout``, millimetres.
        layout: the :class:`ProfileLayout` they follow (its ``ellipse`` points carry the ellipse,
            its ``reference`` point -- nasion in the side view -- fixes the rotation).
        scale: also normalise the centre-to-reference distance to ``size``.
        direction: (2,) direction to turn the centre-to-reference vectors to; default their mean
            direction over the profiles (so that a set keeps its average pose).
        size: the centre-to-reference distance after scaling; default their mean.

    Returns:
        :class:`ECNResult`; ``aligned`` unbatched for unbatched input.

    Example:
        >>> res = ecn_align(resampled, profile_layout("side", 200))  # doctest: +SKIP
        >>> res.aligned.shape  # doctest: +SKIP
        torch.Size([50, 200, 2])
    """
    pts, batched = check_points(profiles, "profiles", dims=(2,))
    if pts.shape[1] != layout.n_points:
        raise ShapeError(
            f"profiles: expected {layout.n_points} points per profile (the layout), got shape "
            f"{tuple(pts.shape)}"
        )
    x = pts.detach().cpu().double().numpy()
    ell = list(layout.ellipse)
    centre = np.stack([_fit_ellipse(p[ell])[0] for p in x])  # (S, 2)
    ref = x[:, layout.reference] - centre
    dist = np.linalg.norm(ref, axis=1)
    if not (dist > 0).all():
        raise ParameterError("profiles: a reference point lies on its ellipse centre")
    unit = ref / dist[:, None]
    if direction is None:
        target = unit.mean(0)
    else:
        target = as_tensor(direction, "direction").double().reshape(-1).numpy()
        if target.shape != (2,):
            raise ShapeError(f"direction: expected a (2,) vector, got shape {target.shape}")
    if not np.linalg.norm(target) > 0:
        raise ParameterError("direction: expected a non-zero direction")
    target = target / np.linalg.norm(target)
    angle = np.arctan2(target[1], target[0]) - np.arctan2(unit[:, 1], unit[:, 0])
    rot = _rotation(angle)
    size_out = float(dist.mean()) if size is None else float(size)
    if not size_out > 0:
        raise ParameterError(f"size: expected a positive distance, got {size}")
    s = size_out / dist if scale else np.ones(len(x))
    aligned = s[:, None, None] * np.einsum("spd,sed->spe", x - centre[:, None], rot)
    dtype = pts.dtype
    out = torch.from_numpy(aligned).to(dtype)
    return ECNResult(
        out if batched else out[0],
        torch.from_numpy(centre).to(dtype),
        torch.from_numpy(rot).to(dtype),
        torch.from_numpy(s).to(dtype),
        torch.from_numpy(target).to(dtype),
        size_out if scale else float(dist.mean()),
    )


def align_profiles(
    profiles: Any, layout: ProfileLayout, method: str = "gpa", scale: bool = True
) -> torch.Tensor:
    """(S, P, 2) corresponding profiles aligned by ``"gpa"`` or ``"ecn"`` (§3.1.3).

    GPA keeps the first profile's frame and, with ``scale``, the mean centroid size; ECN centres
    every profile on its cranial ellipse (see :func:`ecn_align`).
    """
    x = as_tensor(profiles, "profiles")
    if x.dim() != 3 or x.shape[-1] != 2:
        raise ShapeError(f"profiles: expected shape (S, P, 2), got {tuple(x.shape)}")
    if method == "gpa":
        return generalized_procrustes(x, scale=scale).aligned
    if method == "ecn":
        return ecn_align(x, layout, scale=scale).aligned
    raise ParameterError(f"method: expected 'gpa' or 'ecn', got {method!r}")
