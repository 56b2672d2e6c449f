"""Orthogonal Procrustes: the rigid or similarity motion that best maps one point set onto another.

Closed form of Umeyama, "Least-squares estimation of transformation parameters between two point
patterns", IEEE TPAMI 13(4), 1991: the rotation comes from the SVD of the weighted cross-covariance,
with the sign of the last singular direction flipped when needed so that the result is a proper
rotation (never a reflection). Batched over leading dimensions, any dimension D ≥ 2.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_points, check_shape
from torchcranio.errors import DegenerateInputError, ShapeError

__all__ = ["Similarity", "procrustes", "apply_similarity", "procrustes_align"]


class Similarity(NamedTuple):
    """A similarity ``x ↦ s · x @ R.T + t``.

    R: (B, D, D) or (D, D) rotation; s: (B,) or () scale; t: (B, D) or (D,) translation.
    """

    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor


def _check_pair(source: Any, target: Any, weights: Any) -> tuple[torch.Tensor, ...]:
    src, batched = check_points(source, "source", dims=range(2, 16))
    tgt, tbatched = check_points(target, "target", dims=range(2, 16), dtype=src.dtype)
    if tbatched != batched or tgt.shape[-2:] != src.shape[-2:]:
        raise ShapeError(
            f"target: expected the shape of source {tuple(source.shape)}, got {tuple(target.shape)}"
        )
    if tgt.shape[0] != src.shape[0]:
        if src.shape[0] == 1:
            src = src.expand_as(tgt)
        else:
            raise ShapeError(
                f"target: expected batch {src.shape[0]} to match source, got {tgt.shape[0]}"
            )
    w = None
    if weights is not None:
        w = as_tensor(weights, "weights").to(dtype=src.dtype, device=src.device)
        n = src.shape[1]
        check_shape(w, "weights", ["B?", "N"], dims={"B": src.shape[0], "N": n})
        w = w.expand(src.shape[0], n)
        check_finite(w, "weights")
        if bool((w < 0).any()) or bool((w.sum(-1) <= 0).any()):
            raise DegenerateInputError("weights: expected non-negative weights with positive sum")
    return src, tgt.to(src.device), w, batched


def _similarity(
    src: torch.Tensor, tgt: torch.Tensor, w: torch.Tensor | None, scale: bool
) -> Similarity:
    """Umeyama on trusted batched inputs (B, N, D); float64 inside, input dtype out."""
    x, y = src.double(), tgt.double()
    if w is None:
        w = torch.ones(x.shape[:2], dtype=torch.float64, device=x.device)
    w = w.double() / w.double().sum(-1, keepdim=True)
    mx = (w[..., None] * x).sum(1)
    my = (w[..., None] * y).sum(1)
    xc, yc = x - mx[:, None], y - my[:, None]
    var_x = (w * xc.square().sum(-1)).sum(-1)  # (B,)
    var_y = (w * yc.square().sum(-1)).sum(-1)
    if bool((var_x <= 1e-300).any()) or (scale and bool((var_y <= 1e-300).any())):
        raise DegenerateInputError(
            "source, target: a point set has all its (weighted) points at one place; "
            "no rotation is defined"
        )
    cov = (yc * w[..., None]).transpose(1, 2) @ xc  # (B, D, D): Σ w y xᵀ
    u, sig, vh = torch.linalg.svd(cov)
    # Flip the weakest direction when U Vᵀ would be a reflection (Umeyama eq. 39-40).
    d = torch.sign(torch.linalg.det(u @ vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    flip = torch.ones_like(sig)
    flip[:, -1] = d
    rot = (u * flip[:, None, :]) @ vh
    s = (sig * flip).sum(-1) / var_x if scale else torch.ones_like(var_x)
    t = my - s[:, None] * (rot @ mx[..., None])[..., 0]
    dt = src.dtype
    return Similarity(rot.to(dt), s.to(dt), t.to(dt))


def procrustes(source: Any, target: Any, scale: bool = True, weights: Any = None) -> Similarity:
    """The rotation, scale and translation best mapping ``source`` onto ``target``.

    Minimises ``Σ_i w_i ||target_i - (s · R source_i + t)||²`` over proper rotations R (det +1),
    s > 0 (fixed to 1 when ``scale=False``: a rigid fit) and t (Umeyama 1991).

    Args:
        source: (B, N, D) or (N, D) points, D ≥ 2 (millimetres).
        target: same shape as ``source`` (a (N, D) source broadcasts over a batched target).
        scale: fit a similarity (True) or a rigid motion (False).
        weights: (N,) or (B, N) non-negative per-point weights, or None.

    Returns:
        :class:`Similarity` ``(R (B, D, D), s (B,), t (B, D))`` with
        ``target ≈ s * source @ R.T + t``; unbatched inputs give ``(D, D), (), (D,)``.

    Example:
        >>> R, s, t = procrustes(torch.randn(10, 3), torch.randn(10, 3))
        >>> R.shape, s.shape, t.shape
        (torch.Size([3, 3]), torch.Size([]), torch.Size([3]))
    """
    src, tgt, w, batched = _check_pair(source, target, weights)
    res = _similarity(src, tgt, w, scale)
    return res if batched else Similarity(res.R[0], res.s[0], res.t[0])


def apply_similarity(points: Any, R: Any, s: Any, t: Any) -> torch.Tensor:
    """``s * points @ R.T + t`` for points (B, N, D) / (N, D) and a (batched) similarity."""
    pts, batched = check_points(points, "points", dims=range(2, 16))
    rot = as_tensor(R, "R").to(pts)
    d = pts.shape[-1]
    check_shape(rot, "R", ["B?", "D", "D"], dims={"D": d})
    sc = as_tensor(s, "s").to(pts).reshape(-1, 1, 1)
    tr = as_tensor(t, "t").to(pts).reshape(-1, 1, d)
    out = sc * (pts @ rot.reshape(-1, d, d).transpose(1, 2)) + tr
    return out if batched or out.shape[0] > 1 else out[0]


def procrustes_align(
    source: Any, target: Any, scale: bool = True, weights: Any = None
) -> torch.Tensor:
    """``source`` moved onto ``target`` by its best similarity (or rigid motion): same shape.

    Args:
        source: (B, N, D) or (N, D) points, D ≥ 2 (millimetres).
        target: same shape as ``source`` (a (N, D) source broadcasts over a batched target).
        scale: estimate the scale (False: a rigid motion).
        weights: (N,) or (B, N) non-negative per-point weights, or None.

    Returns:
        The moved source, the shape of ``target``: (B, N, D) or (N, D).
    """
    src, tgt, w, batched = _check_pair(source, target, weights)
    r, s, t = _similarity(src, tgt, w, scale)
    out = s[:, None, None] * (src @ r.transpose(1, 2)) + t[:, None, :]
    return out if batched else out[0]
