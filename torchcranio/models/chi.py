"""The χ distribution of a Mahalanobis distance.

Under a Gaussian model with coefficients in units of standard deviations, ``b ~ N(0, I_k)``, the
distance ``D = ‖b‖`` follows a χ distribution with k degrees of freedom, so ``D²/2`` is
Gamma(k/2, 1) distributed and the CDF is the regularised lower incomplete gamma function
``P(k/2, D²/2)`` (``torch.special.gammainc``). A typical member of the population therefore sits
near ``√k`` SDs from the mean, not near 0: a percentile says what a distance means.
"""

from __future__ import annotations

import torch

__all__ = ["chi_cdf", "chi_sf"]


def _prepare(distance: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    d = distance if distance.is_floating_point() else distance.double()
    half_sq = 0.5 * d.double() ** 2
    a = torch.full_like(half_sq, 0.5 * int(k))
    return a, half_sq


def chi_cdf(distance: torch.Tensor, k: int) -> torch.Tensor:
    """P(χ_k ≤ distance) for distances (any shape, ≥ 0) and k ≥ 1 degrees of freedom.

    Computed in float64, returned in the input's floating dtype.
    """
    a, x = _prepare(distance, k)
    out = torch.special.gammainc(a, x)
    return out.to(distance.dtype if distance.is_floating_point() else torch.float64)


def chi_sf(distance: torch.Tensor, k: int) -> torch.Tensor:
    """P(χ_k ≥ distance), the upper tail (the p-value of a distance), as :func:`chi_cdf`."""
    a, x = _prepare(distance, k)
    out = torch.special.gammaincc(a, x)
    return out.to(distance.dtype if distance.is_floating_point() else torch.float64)
