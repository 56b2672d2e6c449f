"""The E-step of Coherent Point Drift, chunked so that the M×N posterior is never held at once.

Myronenko & Song, "Point Set Registration: Coherent Point Drift", IEEE TPAMI 2010, eq. (6)-(7) and
Fig. 2-4: every M-step needs only four reductions of the posterior matrix P (M, N),

    P1 = P 1 (M,),   Pt1 = Pᵀ 1 (N,),   PX = P X (M, D),   Np = 1ᵀ P 1,

so the E-step walks over blocks of target columns, builds one (M, n) block of exponents with a
single matrix product into a reused buffer, and folds the block into the four sums.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["Posterior", "e_step", "initial_sigma2", "exp_floor"]


def exp_floor(dtype: torch.dtype) -> float:
    """Lowest exponent passed to ``exp``: smaller terms are zero for the EM anyway.

    Below about -87 torch's float32 ``exp`` leaves its fast path (20x slower here), and float32
    terms near exp(-80) times small coordinates make subnormal products that slow the following
    matrix product 2-3x; float32 therefore stops at -60 (1e-26, far below its resolution).
    """
    return -60.0 if dtype == torch.float32 else -80.0


# Elements of the (M, n) block buffer: 1 Mi floats (4 MB in float32) keeps the block's passes
# (product, clamp, exp, column sum, product) cache-friendly and memory small at any M and N.
DEFAULT_BLOCK = 1 << 20


@dataclass
class Posterior:
    """The reductions of the CPD posterior P (M, N) that the M-steps use.

    Attributes:
        p1: (M,) row sums ``P 1``.
        pt1: (N,) column sums ``Pᵀ 1``.
        px: (M, D) ``P X``.
        np: scalar tensor ``1ᵀ P 1``.
    """

    p1: torch.Tensor
    pt1: torch.Tensor
    px: torch.Tensor
    np: torch.Tensor


def initial_sigma2(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean squared distance over all pairs, ``Σ_mn ‖x_n − y_m‖² / (D M N)`` (CPD Fig. 2).

    Computed in closed form from the sums and squared norms, in O((M + N) D).

    Args:
        x: (N, D) target points.
        y: (M, D) source points.

    Returns:
        Scalar tensor, squared units of the points.
    """
    n, d = x.shape
    m = y.shape[0]
    sx, sy = x.sum(0), y.sum(0)
    total = m * (x * x).sum() + n * (y * y).sum() - 2.0 * (sx @ sy)
    return total / (d * m * n)


def e_step(
    x: torch.Tensor,
    ty: torch.Tensor,
    sigma2: float,
    w: float,
    block: int = DEFAULT_BLOCK,
) -> Posterior:
    """Posterior reductions of CPD's E-step for one pair of point sets (CPD eq. 7).

    ``P[m, n] = exp(−‖x_n − ty_m‖² / 2σ²) / (Σ_k exp(−‖x_n − ty_k‖² / 2σ²) + c)`` with the
    uniform-outlier constant ``c = (2πσ²)^(D/2) · w / (1 − w) · M / N``. P is never formed: target
    columns are processed in blocks of about ``block / M`` columns.

    Args:
        x: (N, D) target points (float32 or float64).
        ty: (M, D) transformed source points, same dtype.
        sigma2: the current variance σ², squared units of the points.
        w: uniform outlier weight in [0, 1).
        block: elements of the reused (M, n) buffer.

    Returns:
        :class:`Posterior` with ``p1`` (M,), ``pt1`` (N,), ``px`` (M, D) and ``np``.
    """
    n_pts, d = x.shape
    m_pts = ty.shape[0]
    dtype = x.dtype
    inv = 0.5 / sigma2
    c = (2.0 * math.pi * sigma2) ** (d / 2.0) * w / (1.0 - w) * m_pts / n_pts if w > 0 else 0.0
    # The exponent −‖x − y‖²/2σ² = (2 y·x − ‖y‖² − ‖x‖²)/2σ² as one product of augmented rows:
    # [2y/2σ², −‖y‖²/2σ², 1] · [x, 1, −‖x‖²/2σ²].
    ones_m = torch.ones(m_pts, 1, dtype=dtype)
    ones_n = torch.ones(n_pts, 1, dtype=dtype)
    ya = torch.cat([ty * (2.0 * inv), (ty * ty).sum(1, keepdim=True) * (-inv), ones_m], 1)
    xa = torch.cat([x, ones_n, (x * x).sum(1, keepdim=True) * (-inv)], 1)
    # P X and P 1 come out of one product: P [X, 1].
    x1 = torch.cat([x, ones_n], 1)
    acc = torch.zeros(m_pts, d + 1, dtype=dtype)
    pt1 = torch.empty(n_pts, dtype=dtype)
    cols = max(1, min(n_pts, block // max(m_pts, 1)))
    buf = torch.empty(m_pts * cols, dtype=dtype)
    # pycpd's guard for a column whose every term underflows: its posterior goes to zero.
    tiny = torch.finfo(torch.float64).eps
    floor = exp_floor(dtype)
    for start in range(0, n_pts, cols):
        stop = min(n_pts, start + cols)
        k = buf[: m_pts * (stop - start)].view(m_pts, stop - start)
        torch.mm(ya, xa[start:stop].T, out=k)
        # The true exponent is ≤ 0; the upper clamp also stops rounding from overflowing exp.
        k.clamp_(floor, 0.0).exp_()
        # Column sums as a vector-matrix product: much faster than a strided k.sum(0).
        col = ones_m[:, 0] @ k
        den = col.clamp(min=tiny).add_(c)
        scale = den.reciprocal_()
        pt1[start:stop] = col * scale
        acc.addmm_(k, x1[start:stop] * scale[:, None])
    p1 = acc[:, d].contiguous()
    return Posterior(p1=p1, pt1=pt1, px=acc[:, :d].contiguous(), np=pt1.sum())
