"""The E-step of Coherent Point Drift, chunked so that the M×N posterior is never held at once.

Myronenko & Song, "Point Set Registration: Coherent Point Drift", IEEE TPAMI 2010, eq. (6)-(7) and
Fig. 2-4: every M-step needs only four reductions of the posterior matrix P (M, N),

    P1 = P 1 (M,),   Pt1 = Pᵀ 1 (N,),   PX = P X (M, D),   Np = 1ᵀ P 1,

so the E-step walks over blocks of target columns, builds one (M, n) block of exponents with a
single matrix product into a reused buffer, and folds the block into the four sums.

Every function also takes B pairs at once, padded to common sizes ``(B, M, D)`` / ``(B, N, D)``
with boolean masks: one batched product per block serves every pair, and padded rows get no
posterior mass, so each pair's reductions equal those of its unpadded points alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["Posterior", "e_step", "e_step_batched", "initial_sigma2", "exp_floor"]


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

    Attributes (a batched E-step gives a leading B axis on each):
        p1: (M,) row sums ``P 1``.
        pt1: (N,) column sums ``Pᵀ 1``.
        px: (M, D) ``P X``.
        np: scalar tensor ``1ᵀ P 1``.
    """

    p1: torch.Tensor
    pt1: torch.Tensor
    px: torch.Tensor
    np: torch.Tensor


def initial_sigma2(
    x: torch.Tensor,
    y: torch.Tensor,
    x_mask: torch.Tensor | None = None,
    y_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Mean squared distance over all pairs, ``Σ_mn ‖x_n − y_m‖² / (D M N)`` (CPD Fig. 2).

    Computed in closed form from the sums and squared norms, in O((M + N) D).

    Args:
        x: (N, D) or (B, N, D) target points.
        y: (M, D) or (B, M, D) source points.
        x_mask: optional (B, N) bool, True = real target point.
        y_mask: optional (B, M) bool, True = real source point.

    Returns:
        Scalar or (B,) tensor, squared units of the points.
    """
    d = x.shape[-1]
    n, m = x.shape[-2], y.shape[-2]
    if x_mask is not None:
        x, n = x * x_mask[..., None], x_mask.sum(-1).to(x.dtype)
    if y_mask is not None:
        y, m = y * y_mask[..., None], y_mask.sum(-1).to(x.dtype)
    sx, sy = x.sum(-2), y.sum(-2)
    total = m * (x * x).sum((-2, -1)) + n * (y * y).sum((-2, -1)) - 2.0 * (sx * sy).sum(-1)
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
    s2 = torch.as_tensor(sigma2, dtype=torch.float64, device=x.device).reshape(1)
    post = e_step_batched(x[None], ty[None], s2, w, block=block)
    return Posterior(p1=post.p1[0], pt1=post.pt1[0], px=post.px[0], np=post.np[0])


def e_step_batched(
    x: torch.Tensor,
    ty: torch.Tensor,
    sigma2: torch.Tensor,
    w: float,
    x_mask: torch.Tensor | None = None,
    y_mask: torch.Tensor | None = None,
    block: int = DEFAULT_BLOCK,
) -> Posterior:
    """:func:`e_step` for B padded pairs in one pass over blocks of target columns.

    Args:
        x: (B, N, D) targets; padded rows must be finite (zero is best).
        ty: (B, M, D) transformed sources; padded rows finite.
        sigma2: (B,) variances (float64 keeps a float32 E-step's constants exact).
        w: uniform outlier weight in [0, 1), shared by the pairs.
        x_mask: (B, N) bool, True = real target point (None: all real).
        y_mask: (B, M) bool, True = real source point (None: all real).
        block: elements of the reused (B, M, n) buffer.

    Returns:
        :class:`Posterior` with ``p1`` (B, M), ``pt1`` (B, N), ``px`` (B, M, D), ``np`` (B,);
        zero on padded rows, so each pair's values are those of its real points alone.
    """
    n_batch, n_pts, d = x.shape
    m_pts = ty.shape[1]
    dtype, device = x.dtype, x.device
    xm = None if x_mask is None else x_mask.to(dtype)
    ym = None if y_mask is None else y_mask.to(dtype)
    inv = (0.5 / sigma2).to(dtype)[:, None, None]
    if w > 0:
        n_b = n_pts if xm is None else xm.sum(1).to(sigma2.dtype)
        m_b = m_pts if ym is None else ym.sum(1).to(sigma2.dtype)
        c = ((2.0 * math.pi * sigma2) ** (d / 2.0) * (w / (1.0 - w)) * m_b / n_b).to(dtype)
    else:
        c = torch.zeros(n_batch, dtype=dtype, device=device)
    # The exponent −‖x − y‖²/2σ² = (2 y·x − ‖y‖² − ‖x‖²)/2σ² as one product of augmented rows:
    # [2y/2σ², −‖y‖²/2σ², 1] · [x, 1, −‖x‖²/2σ²].
    ones_m = torch.ones(n_batch, m_pts, 1, dtype=dtype, device=device)
    ones_n = torch.ones(n_batch, n_pts, 1, dtype=dtype, device=device)
    ya = torch.cat([ty * (2.0 * inv), (ty * ty).sum(2, keepdim=True) * (-inv), ones_m], 2)
    xa = torch.cat([x, ones_n, (x * x).sum(2, keepdim=True) * (-inv)], 2)
    # P X and P 1 come out of one product: P [X, 1]; padded targets get a zero row.
    x1 = torch.cat([x, ones_n], 2)
    if xm is not None:
        x1 = x1 * xm[:, :, None]
    # Column sums as a (masked) vector-matrix product: padded sources leave the denominator.
    row_weight = (ones_m if ym is None else ym[:, :, None]).transpose(1, 2)
    acc = torch.zeros(n_batch, m_pts, d + 1, dtype=dtype, device=device)
    pt1 = torch.empty(n_batch, n_pts, dtype=dtype, device=device)
    cols = max(1, min(n_pts, block // max(n_batch * m_pts, 1)))
    buf = torch.empty(n_batch * m_pts * cols, dtype=dtype, device=device)
    # pycpd's guard for a column whose every term underflows: its posterior goes to zero.
    tiny = torch.finfo(torch.float64).eps
    floor = exp_floor(dtype)
    for start in range(0, n_pts, cols):
        stop = min(n_pts, start + cols)
        k = buf[: n_batch * m_pts * (stop - start)].view(n_batch, m_pts, stop - start)
        torch.bmm(ya, xa[:, start:stop].transpose(1, 2), out=k)
        # The true exponent is ≤ 0; the upper clamp also stops rounding from overflowing exp.
        k.clamp_(floor, 0.0).exp_()
        col = torch.bmm(row_weight, k)[:, 0]
        scale = col.clamp(min=tiny).add_(c[:, None]).reciprocal_()
        pt1[:, start:stop] = col * scale
        acc.baddbmm_(k, x1[:, start:stop] * scale[:, :, None])
    if ym is not None:
        acc = acc * ym[:, :, None]
    if xm is not None:
        pt1 = pt1 * xm
    p1 = acc[:, :, d].contiguous()
    return Posterior(p1=p1, pt1=pt1, px=acc[:, :, :d].contiguous(), np=pt1.sum(1))
