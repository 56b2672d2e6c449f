"""Linear camera estimation from 2D-3D correspondences.

The linear start of landmark fitting (thesis §6.1.1): an affine camera by least squares, then the
nearest scaled orthographic camera. This is the "gold standard" affine estimate of Hartley &
Zisserman (Multiple View Geometry, 2nd ed., §7.3) followed by the orthonormalisation used by eos
(Huber et al., "A Multiresolution 3D Morphable Face Model and Fitting Framework", VISAPP 2016):
the two rows of the affine matrix are normalised, their symmetric orthogonalisation (the polar
factor, equivalently the nearest rotation by SVD) gives the first two rows of R, the scale is the
mean of the two row norms and the translation is the affine one. Batched and differentiable.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_point_pair, check_shape
from torchcranio.errors import DegenerateInputError

__all__ = [
    "ScaledOrthographic",
    "estimate_affine_camera",
    "nearest_scaled_orthographic",
    "estimate_scaled_orthographic",
    "affine_camera_unchecked",
    "nearest_sop_unchecked",
]


class ScaledOrthographic(NamedTuple):
    """A scaled orthographic camera ``x = s · (X @ R.T)[..., :2] + t`` (thesis eq. 6.3).

    R: (B, 3, 3) rotation (or (3, 3)); s: (B,) scale (or ()); t: (B, 2) translation (or (2,)).
    """

    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor


def affine_camera_unchecked(
    x: torch.Tensor, X: torch.Tensor, w: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Trusted weighted affine fit: x (B, L, 2), X (B, L, 3), w (B, L) or None.

    Returns ``(M (B, 2, 3), t (B, 2), det (B,))``: the camera minimising
    ``Σ w ||x − X @ M.T − t||²`` and the determinant of the model points' scatter, for
    degeneracy checks. The translation is
    eliminated by centring on the weighted centroids, leaving a 3 x 3 system per camera.
    """
    if w is None:
        xm, Xm = x.mean(1), X.mean(1)
        Xc = X - Xm[:, None]
        C = Xc.transpose(1, 2) @ Xc  # (B, 3, 3) scatter of the model points
        D = Xc.transpose(1, 2) @ (x - xm[:, None])  # (B, 3, 2)
    else:
        wn = w / w.sum(1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
        xm = (wn[..., None] * x).sum(1)
        Xm = (wn[..., None] * X).sum(1)
        Xc = X - Xm[:, None]
        Xw = Xc * w[..., None]
        C = Xw.transpose(1, 2) @ Xc
        D = Xw.transpose(1, 2) @ (x - xm[:, None])
    Mt = torch.linalg.solve_ex(C, D).result  # (B, 3, 2): Mᵀ
    M = Mt.transpose(1, 2)
    t = xm - (M @ Xm[..., None])[..., 0]
    return M, t, torch.linalg.det(C)


def nearest_sop_unchecked(M: torch.Tensor, t: torch.Tensor) -> ScaledOrthographic:
    """Trusted: nearest SOP camera (R (B, 3, 3), s (B,), t (B, 2)) to affine rows M (B, 2, 3)."""
    tiny = torch.finfo(M.dtype).tiny
    n1, n2 = M[:, 0].norm(dim=-1), M[:, 1].norm(dim=-1)
    r1 = M[:, 0] / n1.clamp_min(tiny)[:, None]
    r2 = M[:, 1] / n2.clamp_min(tiny)[:, None]
    # Symmetric orthogonalisation of two unit vectors: the bisectors of (r1 + r2) and (r1 − r2)
    # are orthogonal; rotating them back by 45° gives the orthonormal pair nearest to (r1, r2).
    a, d = r1 + r2, r1 - r2
    a = a / a.norm(dim=-1, keepdim=True).clamp_min(tiny)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(tiny)
    q1 = (a + d) * 0.5**0.5
    q2 = (a - d) * 0.5**0.5
    R = torch.stack([q1, q2, torch.linalg.cross(q1, q2)], dim=1)
    return ScaledOrthographic(R, 0.5 * (n1 + n2), t)


def _check_pairs(
    image_points: Any, model_points: Any, weights: Any
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, bool]:
    x, X, batched = check_point_pair(
        image_points, model_points, ("image_points", "model_points"), dims=(2,), dims_b=(3,),
        promote=False,
    )  # fmt: skip
    b = x.shape[0]
    check_shape(
        X, "model_points", ["B", "L", 3], dims=check_shape(x, "image_points", ["B", "L", 2])
    )
    w = None
    if weights is not None:
        w = as_tensor(weights, "weights").to(dtype=x.dtype, device=x.device)
        check_finite(w, "weights")
        if w.dim() == 1:
            w = w.expand(b, -1)
        check_shape(w, "weights", (b, x.shape[1]))
        if bool((w < 0).any()):
            raise DegenerateInputError("weights: expected non-negative weights")
    n_used = (w > 0).sum(1) if w is not None else torch.full((b,), x.shape[1], device=x.device)
    if bool((n_used < 4).any()):
        raise DegenerateInputError(
            f"image_points: an affine camera needs at least 4 weighted points, got "
            f"{int(n_used.min())}"
        )
    return x, X, w, batched


def estimate_affine_camera(
    image_points: Any, model_points: Any, weights: Any = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares affine camera ``x ≈ X @ M.T + t`` (Hartley & Zisserman §7.3).

    Args:
        image_points: (B, L, 2) or (L, 2) float tensor, image units.
        model_points: (B, L, 3) or (L, 3) float tensor, model units (a (L, 3) set is shared).
        weights: (L,) or (B, L) non-negative per-point weights (0 = missing), or None.

    Returns:
        ``(M (B, 2, 3), t (B, 2))`` (unbatched: (2, 3), (2,)).

    Raises:
        DegenerateInputError: fewer than 4 weighted points, or model points on a plane or line.

    Example:
        >>> X = torch.randn(10, 3)
        >>> M, t = estimate_affine_camera(X[:, :2] * 2 + 1, X)
        >>> torch.allclose(M, torch.tensor([[2.0, 0, 0], [0, 2.0, 0]]), atol=1e-4)
        True
    """
    x, X, w, batched = _check_pairs(image_points, model_points, weights)
    M, t, det = affine_camera_unchecked(x, X, w)
    _check_spread(X, det)
    return (M, t) if batched else (M[0], t[0])


def _check_spread(X: torch.Tensor, det: torch.Tensor) -> None:
    spread = X.detach().std(1).amax(-1).clamp_min(torch.finfo(X.dtype).tiny)
    # The scatter determinant against the cube of the overall spread: zero for coplanar points.
    rel = det.detach().abs() / (X.shape[1] * spread**2) ** 3
    if bool((rel < 1e-10).any()) or not bool(torch.isfinite(det).all()):
        raise DegenerateInputError(
            "model_points: the weighted points lie on a plane or a line; no affine camera is "
            "determined"
        )


def nearest_scaled_orthographic(M: Any, t: Any) -> ScaledOrthographic:
    """The scaled orthographic camera nearest to an affine one (eos's orthonormalisation).

    The rows of ``M`` are normalised, orthogonalised symmetrically (the polar factor, which is
    what the SVD ``U Vᵀ`` of eos gives), completed by their cross product to a proper rotation;
    the scale is the mean of the two row norms and the translation is kept.

    Args:
        M: (B, 2, 3) or (2, 3) affine rows.
        t: (B, 2) or (2,) translation.

    Returns:
        :class:`ScaledOrthographic` ``(R (B, 3, 3), s (B,), t (B, 2))``, unbatched for
        unbatched input.
    """
    m = as_tensor(M, "M")
    if not m.is_floating_point():
        m = m.to(torch.get_default_dtype())
    check_finite(m, "M")
    batched = m.dim() == 3
    m = m if batched else m.unsqueeze(0)
    check_shape(m, "M", (None, 2, 3))
    tt = as_tensor(t, "t").to(m).reshape(-1, 2).expand(m.shape[0], 2)
    check_finite(tt, "t")
    res = nearest_sop_unchecked(m, tt)
    return res if batched else ScaledOrthographic(res.R[0], res.s[0], res.t[0])


def estimate_scaled_orthographic(
    image_points: Any, model_points: Any, weights: Any = None
) -> ScaledOrthographic:
    """Linear scaled orthographic camera from 2D-3D correspondences.

    :func:`estimate_affine_camera` followed by :func:`nearest_scaled_orthographic`; the same
    estimate as eos's ``fitting.estimate_orthographic_projection_linear`` (with ``tx, ty`` of eos
    multiplied by its scale: here ``x ≈ s · (X @ R.T)[..., :2] + t``).

    Args:
        image_points: (B, L, 2) or (L, 2), image units.
        model_points: (B, L, 3) or (L, 3), model units.
        weights: (L,) or (B, L) non-negative weights (0 = missing landmark), or None.

    Returns:
        :class:`ScaledOrthographic` ``(R, s, t)``.

    Example:
        >>> X = torch.randn(8, 3, dtype=torch.float64)
        >>> cam = estimate_scaled_orthographic(3 * X[:, :2] + 5, X)
        >>> round(float(cam.s), 6)
        3.0
    """
    x, X, w, batched = _check_pairs(image_points, model_points, weights)
    M, t, det = affine_camera_unchecked(x, X, w)
    _check_spread(X, det)
    res = nearest_sop_unchecked(M, t)
    return res if batched else ScaledOrthographic(res.R[0], res.s[0], res.t[0])
