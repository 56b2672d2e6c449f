"""Flexibility modes of a linear model: how the rest of a shape varies while a part stays put.

Thesis §4.4.2, eq. 4.10-4.11. :meth:`torchcranio.models.LinearModel.flexibility_modes` checks
its inputs and calls :func:`flexibility_modes` on the model's basis.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torchcranio.models.basis import _coord_weights, _gram

__all__ = ["FlexibilityModes", "flexibility_modes"]


class FlexibilityModes(NamedTuple):
    """Modes of variation of a shape's free part while a given part moves least.

    Attributes:
        modes: (k, N, D) displacement fields, each the displacement of the model shape at one
            standard deviation (Mahalanobis distance 1) along the mode; show ``mean + t * mode``.
        magnitudes: (k,) generalised eigenvalues μ of thesis eq. 4.11: the ratio of the squared
            (mass-weighted) displacement of the free part to that of the fixed part, largest
            first. A large μ means the fixed part barely moves.
    """

    modes: torch.Tensor
    magnitudes: torch.Tensor


def flexibility_modes(
    components: torch.Tensor,
    stddev: torch.Tensor,
    fixed: torch.Tensor,
    k: int,
    weights: torch.Tensor | None = None,
) -> FlexibilityModes:
    """Modes of the free part of a basis while the ``fixed`` part moves least.

    Maximises the displacement of the free part ``a`` subject to a fixed displacement of the
    part ``b``: the generalised eigenproblem ``Ψ_aᵀ M_a Ψ_a p = μ Ψ_bᵀ M_b Ψ_b p``. It is solved
    as ``Ψ_aᵀ M_a Ψ_a p = ν G p`` with ``G = Ψᵀ M Ψ`` (the identity for an orthonormal basis)
    and ``μ = ν / (1 - ν)``, which stays well posed when the part alone does not determine all
    coefficients. Inputs are trusted (checked by the model).

    Args:
        components: (K, N, D) basis.
        stddev: (K,) standard deviations; components with 0 take no part.
        fixed: (N,) bool, True on the part that should stay (nearly) fixed, not on every vertex.
        k: number of modes, 1 ≤ k ≤ K.
        weights: (N,) per-vertex mass, or None.

    Returns:
        :class:`FlexibilityModes` ``(modes (k, N, D), magnitudes (k,))`` in the dtype of
        ``components``, each mode scaled to one standard deviation of the model along it.
    """
    _, n, d = components.shape
    sd = stddev.detach().double()
    live = sd > 0
    flat = components.detach().double()[live].reshape(int(live.sum()), n * d)
    mass = weights.detach().double() if weights is not None else None
    free_w = (~fixed).double() if mass is None else mass * (~fixed).double()
    all_w = torch.ones(n, dtype=torch.float64, device=flat.device) if mass is None else mass
    a = _gram(flat, _coord_weights(free_w, d))
    g = _gram(flat, _coord_weights(all_w, d))
    chol = torch.linalg.cholesky(g)
    # L⁻¹ A L⁻ᵀ q = ν q, p = L⁻ᵀ q.
    tmp = torch.linalg.solve_triangular(chol, a, upper=False)
    sym_a = torch.linalg.solve_triangular(chol, tmp.T, upper=False)
    nu, q = torch.linalg.eigh(0.5 * (sym_a + sym_a.T))
    nu, q = nu.flip(0)[:k], q.flip(1)[:, :k]
    p = torch.linalg.solve_triangular(chol.T, q, upper=True)  # (K_live, k)
    # Coefficients in SD units b = p / σ, scaled to unit Mahalanobis norm.
    b = p / sd[live][:, None]
    b = b / b.norm(dim=0, keepdim=True)
    modes = (b.T * sd[live]) @ flat  # (k, N·D)
    nu = nu.clamp(0.0, 1.0 - 1e-12)
    mu = nu / (1.0 - nu)
    dtype = components.dtype
    return FlexibilityModes(modes.reshape(-1, n, d).to(dtype), mu.to(dtype))
