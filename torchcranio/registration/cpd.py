"""Coherent Point Drift: rigid, affine and non-rigid point-set registration in batched torch.

Myronenko & Song, "Point Set Registration: Coherent Point Drift", IEEE TPAMI 32(12), 2010; thesis
§2.6.3, §4.3.2. The source (M points, the GMM centroids) moves onto the target (N points, the
data). Each public function:

- validates ``(M, D)`` / ``(N, D)`` or batched ``(B, M, D)`` / ``(B, N, D)`` inputs (D = 2 or 3,
  float32 or float64) with optional boolean masks for padded sets;
- moves each set to zero mean and unit scale (the root mean squared distance to the centroid), so
  that ``beta``, ``lam`` and ``tol`` mean the same at any scale (pycpd issue 33);
- runs EM with the chunked E-step of :mod:`._cpd_estep` (never an M×N matrix) and the M-steps of
  :mod:`._cpd_mstep`;
- returns a result in the caller's units whose ``transform`` applies the recovered motion, the
  non-rigid field included, to any other points (pycpd issue 86).

Convergence follows pycpd so that iteration counts compare: rigid and affine stop when the EM
objective changes by at most ``tol`` between iterations, non-rigid when σ² does (both in the
normalised frame). Known correspondences ``prior=(source_ids, target_ids)`` follow pycpd's
constrained registration: ``prior_weight`` is its ``1 / e_alpha``.

The building blocks (:func:`e_step`, :func:`update_rigid`, :func:`update_affine`,
:func:`update_nonrigid`, :func:`low_rank_kernel`, :func:`normalise`) are public so that other
registration methods (SA-CPD) can alternate steps themselves.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_indices, check_points
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError
from torchcranio.registration._cpd_estep import Posterior, e_step, initial_sigma2
from torchcranio.registration._cpd_kernel import (
    DENSE_KERNEL_BYTES,
    LowRankKernel,
    gaussian_kernel,
    kernel_matmul,
    low_rank_kernel,
)
from torchcranio.registration._cpd_mstep import (
    add_prior,
    residual_sum,
    update_affine,
    update_nonrigid,
    update_rigid,
)

__all__ = [
    "rigid",
    "affine",
    "nonrigid",
    "RigidResult",
    "AffineResult",
    "NonrigidResult",
    "Posterior",
    "e_step",
    "initial_sigma2",
    "update_rigid",
    "update_affine",
    "update_nonrigid",
    "residual_sum",
    "add_prior",
    "gaussian_kernel",
    "kernel_matmul",
    "low_rank_kernel",
    "LowRankKernel",
    "normalise",
]

# Default σ² floor in the normalised frame: where float32 rounding of the E-step's exponent
# (about 1e-7 / σ²) is still small; float64 may go much lower.
_SIGMA2_FLOOR = {torch.float32: 1e-6, torch.float64: 1e-10}
# Dense non-rigid solves (the paper's) are used up to this many source points; CG above.
_DIRECT_LIMIT = 600
# Rank of the Nyström preconditioner of the CG solve: measured at M = 5 000 in 3D, it cuts CG
# from 40-1000 products with G per EM iteration to 2-6.
_PRECOND_RANK = 100


# --------------------------------------------------------------------------------------------
# Results


def _unbatch(x: torch.Tensor, batched: bool) -> torch.Tensor:
    return x if batched else x[0]


def _points_for(result_batched: bool, points: Any, dtype: torch.dtype, dim: int):
    pts, pb = check_points(points, "points", dims=(dim,), dtype=dtype, min_points=0)
    return pts, (result_batched or pb)


@dataclass
class RigidResult:
    """A rigid or similarity CPD result, ``points = s · source @ Rᵀ + t``.

    Attributes (batched inputs give a leading B axis on each):
        points: (M, D) transformed source, caller's units.
        R: (D, D) rotation (det +1). s: scalar scale (1 when ``scale=False``). t: (D,) translation.
        sigma2: final GMM variance, caller's units squared.
        iterations: EM iterations run. converged: whether the tolerance was met.
    """

    points: torch.Tensor
    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    sigma2: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor

    def transform(self, points: Any) -> torch.Tensor:
        """Apply the motion to other points: (P, D) or (B, P, D) → same layout (B when batched)."""
        batched = self.R.dim() == 3
        pts, out_b = _points_for(batched, points, self.R.dtype, self.R.shape[-1])
        r = self.R if batched else self.R[None]
        s = self.s.reshape(-1, 1, 1)
        t = self.t.reshape(-1, 1, self.R.shape[-1])
        return _unbatch(s * pts @ r.transpose(-1, -2) + t, out_b)


@dataclass
class AffineResult:
    """An affine CPD result, ``points = source @ Bᵀ + t``.

    Attributes (batched inputs give a leading B axis on each):
        points: (M, D) transformed source. B: (D, D) linear part. t: (D,) translation.
        sigma2, iterations, converged: as for :class:`RigidResult`.
    """

    points: torch.Tensor
    B: torch.Tensor
    t: torch.Tensor
    sigma2: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor

    def transform(self, points: Any) -> torch.Tensor:
        """Apply the affine map to other points: (P, D) or (B, P, D)."""
        batched = self.B.dim() == 3
        pts, out_b = _points_for(batched, points, self.B.dtype, self.B.shape[-1])
        b = self.B if batched else self.B[None]
        t = self.t.reshape(-1, 1, self.B.shape[-1])
        return _unbatch(pts @ b.transpose(-1, -2) + t, out_b)


@dataclass
class NonrigidResult:
    """A non-rigid CPD result: the displacement field of a Gaussian kernel, in caller's units.

    ``transform(z) = s · z + t + Σ_j exp(−‖z − support_j‖² / 2 width²) · W_j``: the similarity
    ``(s, t)`` is the one between the two normalisations, ``support`` the kernel centres (the
    source points, or the Nyström landmarks of a low-rank run), ``W`` their coefficients.

    Attributes (batched inputs give a leading B axis on each):
        points: (M, D) transformed source. W: (S, D) coefficients, target units.
        support: (S, D) kernel centres, source units. width: kernel width β in source units.
        s: scalar, t: (D,): the similarity part. sigma2, iterations, converged: as for rigid.
    """

    points: torch.Tensor
    W: torch.Tensor
    support: torch.Tensor
    width: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    sigma2: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor

    def transform(self, points: Any) -> torch.Tensor:
        """Apply the similarity and the kernel field to other points: (P, D) or (B, P, D)."""
        batched = self.W.dim() == 3
        d = self.W.shape[-1]
        pts, out_b = _points_for(batched, points, self.W.dtype, d)
        w = self.W if batched else self.W[None]
        sup = self.support if batched else self.support[None]
        width = self.width.reshape(-1)
        s = self.s.reshape(-1)
        t = self.t.reshape(-1, d)
        n_batch = max(pts.shape[0], w.shape[0])
        out = []
        for b in range(n_batch):
            z = pts[b if pts.shape[0] > 1 else 0]
            bb = b if w.shape[0] > 1 else 0
            # Centre before the kernel so the exponent's expansion keeps its precision.
            c = sup[bb].mean(0)
            field = kernel_matmul(z - c, sup[bb] - c, w[bb], float(width[bb]))
            out.append(s[bb] * z + t[bb] + field)
        return _unbatch(torch.stack(out), out_b)


# --------------------------------------------------------------------------------------------
# Normalisation and validation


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
    x = points.double()
    mean = x.mean(0)
    centred = x - mean
    scale = centred.pow(2).sum(1).mean().sqrt()
    magnitude = float(x.abs().max())
    eps = torch.finfo(points.dtype).eps
    if not float(scale) > 4.0 * eps * magnitude or not float(scale) > 0.0:
        raise DegenerateInputError(
            f"{name}: all {points.shape[0]} points coincide (RMS spread {float(scale):.3g} at "
            f"coordinates of magnitude {magnitude:.3g}): nothing to register"
        )
    dtype = points.dtype
    return (centred / scale).to(dtype), mean.to(dtype), scale.to(dtype)


@dataclass
class _Pair:
    x: torch.Tensor  # (N, D) valid targets of one element
    y: torch.Tensor  # (M, D) valid sources
    y_all: torch.Tensor  # (M_all, D) every source row (padding included)
    y_valid: torch.Tensor  # (M_all,) bool
    prior: tuple[torch.Tensor, torch.Tensor] | None


def _check_float(value: Any, name: str, low: float, high: float | None = None, *, open_low=True):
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


def _mask(mask: Any, name: str, batch: int, n: int) -> torch.Tensor:
    if mask is None:
        return torch.ones(batch, n, dtype=torch.bool)
    m = as_tensor(mask, name)
    if m.dtype != torch.bool:
        raise ShapeError(f"{name}: expected a boolean mask, got dtype {m.dtype}")
    if m.dim() == 1:
        m = m.expand(batch, -1)
    if tuple(m.shape) != (batch, n):
        raise ShapeError(f"{name}: expected shape ({batch}, {n}) or ({n},), got {tuple(m.shape)}")
    return m


def _prepare(
    source: Any,
    target: Any,
    source_mask: Any,
    target_mask: Any,
    prior: Any,
    extra_points: int,
) -> tuple[list[_Pair], bool, torch.Tensor]:
    ys, yb = check_points(source, "source")
    xs, xb = check_points(target, "target")
    dtype = torch.promote_types(ys.dtype, xs.dtype)
    if dtype not in (torch.float32, torch.float64):
        raise ShapeError(f"source, target: expected float32 or float64, got {dtype}")
    ys, xs = ys.to(dtype), xs.to(dtype)
    if ys.shape[-1] != xs.shape[-1]:
        raise ShapeError(
            f"source and target: expected the same dimension D, got {ys.shape[-1]} and "
            f"{xs.shape[-1]}"
        )
    batch = max(ys.shape[0], xs.shape[0])
    if ys.shape[0] not in (1, batch) or xs.shape[0] not in (1, batch):
        raise ShapeError(
            f"source and target: batch sizes differ, got {ys.shape[0]} and {xs.shape[0]}"
        )
    ys, xs = ys.expand(batch, -1, -1), xs.expand(batch, -1, -1)
    ym = _mask(source_mask, "source_mask", batch, ys.shape[1])
    xm = _mask(target_mask, "target_mask", batch, xs.shape[1])
    prior_ids = None
    if prior is not None:
        if not isinstance(prior, (tuple, list)) or len(prior) != 2:
            raise ParameterError("prior: expected a pair (source_ids, target_ids)")
        sid = check_indices(prior[0], ys.shape[1], "prior[0] (source_ids)")
        tid = check_indices(prior[1], xs.shape[1], "prior[1] (target_ids)")
        if sid.shape != tid.shape:
            raise ShapeError(
                f"prior: source_ids and target_ids differ in length, got {sid.shape[0]} and "
                f"{tid.shape[0]}"
            )
        prior_ids = (sid, tid)
    d = ys.shape[-1]
    # At least D points (D + 1 for an affine map) in each set.
    min_points = d + extra_points
    pairs = []
    for b in range(batch):
        for name, m in (("source", ym[b]), ("target", xm[b])):
            if int(m.sum()) < min_points:
                raise DegenerateInputError(
                    f"{name}: expected at least {min_points} points for D = {d}, got "
                    f"{int(m.sum())}" + (f" in batch element {b}" if batch > 1 else "")
                )
        pr = None
        if prior_ids is not None:
            sid, tid = prior_ids
            if not bool(ym[b][sid].all() and xm[b][tid].all()):
                raise ParameterError("prior: known pairs must refer to unmasked points")
            # Indices into the unmasked subsets.
            pr = ((ym[b].cumsum(0) - 1)[sid], (xm[b].cumsum(0) - 1)[tid])
        pairs.append(_Pair(x=xs[b][xm[b]], y=ys[b][ym[b]], y_all=ys[b], y_valid=ym[b], prior=pr))
    return pairs, (yb or xb), ys


@dataclass
class _Options:
    w: float
    max_iter: int
    tol: float
    sigma2: float | None
    sigma2_min: float | None
    prior_weight: float


def _options(w, max_iter, tol, sigma2, sigma2_min, prior_weight) -> _Options:
    w = _check_float(w, "w", 0.0, 1.0, open_low=False)
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 0:
        raise ParameterError(f"max_iter: expected a non-negative int, got {max_iter!r}")
    tol = _check_float(tol, "tol", 0.0, open_low=False)
    if sigma2 is not None:
        sigma2 = _check_float(sigma2, "sigma2", 0.0)
    if sigma2_min is not None:
        sigma2_min = _check_float(sigma2_min, "sigma2_min", 0.0, open_low=False)
    prior_weight = _check_float(prior_weight, "prior_weight", 0.0)
    return _Options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)


# --------------------------------------------------------------------------------------------
# The EM loop (one pair, normalised frame)


def _em(
    x: torch.Tensor,
    ty: torch.Tensor,
    opts: _Options,
    sigma2: float,
    floor: float,
    step: Callable[[Posterior, float], torch.Tensor],
    prior: tuple[torch.Tensor, torch.Tensor] | None,
    objective: bool,
) -> tuple[torch.Tensor, float, int, bool]:
    """EM iterations; ``step(posterior, σ²)`` runs the M-step and returns the new ``ty``."""
    d = x.shape[1]
    q = math.inf
    it = 0
    converged = False
    while it < opts.max_iter:
        post = e_step(x, ty, sigma2, opts.w)
        post_m = post if prior is None else add_prior(post, x, *prior, opts.prior_weight * sigma2)
        ty = step(post_m, sigma2)
        ssq = float(residual_sum(x, ty, post))
        np_ = max(float(post.np), torch.finfo(x.dtype).tiny)
        new_sigma2 = max(ssq / (np_ * d), floor)
        if objective:
            q_new = ssq / (2.0 * sigma2) + 0.5 * d * np_ * math.log(sigma2)
            diff = abs(q_new - q)
            q = q_new
        else:
            diff = abs(new_sigma2 - sigma2)
        sigma2 = new_sigma2
        it += 1
        if diff <= opts.tol:
            converged = True
            break
    return ty, sigma2, it, converged


def _frames(pair: _Pair, common_scale: bool):
    xn, mu_x, sx = normalise(pair.x, "target")
    yn, mu_y, sy = normalise(pair.y, "source")
    if common_scale:
        # A rigid motion without scale needs one length unit for both sets.
        yn = yn * (sy / sx)
        sy = sx
    return xn, mu_x, sx, yn, mu_y, sy


def _start_sigma2(opts: _Options, xn, tyn, sx) -> tuple[float, float]:
    dtype = xn.dtype
    s2 = opts.sigma2 / float(sx) ** 2 if opts.sigma2 is not None else float(initial_sigma2(xn, tyn))
    floor = (
        opts.sigma2_min / float(sx) ** 2 if opts.sigma2_min is not None else _SIGMA2_FLOOR[dtype]
    )
    return max(s2, floor), floor


def _stack(values: list[torch.Tensor], batched: bool) -> torch.Tensor:
    return _unbatch(torch.stack(values), batched)


def _run_em(
    opts: _Options,
    xn: torch.Tensor,
    ty0: torch.Tensor,
    sx: torch.Tensor,
    step: Callable[[Posterior, float], torch.Tensor],
    pair: _Pair,
    objective: bool,
    out: dict[str, list[torch.Tensor]],
) -> None:
    """Run EM on one normalised pair and record σ² (caller's units), iterations, convergence."""
    s2, floor = _start_sigma2(opts, xn, ty0, sx)
    _, s2, it, conv = _em(xn, ty0, opts, s2, floor, step, pair.prior, objective=objective)
    out["sigma2"].append(torch.tensor(s2 * float(sx) ** 2, dtype=xn.dtype))
    out["it"].append(torch.tensor(it))
    out["conv"].append(torch.tensor(conv))


def _new_record(*keys: str) -> dict[str, list[torch.Tensor]]:
    return {k: [] for k in (*keys, "sigma2", "it", "conv")}


def _finish(cls, out: dict[str, list[torch.Tensor]], ys: torch.Tensor, batched: bool, *keys: str):
    """Stack the per-element records into ``cls`` and move the source with the fitted map."""
    res = cls(
        points=ys,
        sigma2=_stack(out["sigma2"], batched),
        iterations=_stack(out["it"], batched),
        converged=_stack(out["conv"], batched),
        **{k: _stack(out[k], batched) for k in keys},
    )
    res.points = res.transform(ys if batched else ys[0])
    return res


# --------------------------------------------------------------------------------------------
# Public entry points


def rigid(
    source: Any,
    target: Any,
    w: float = 0.0,
    scale: bool = True,
    max_iter: int = 100,
    tol: float = 1e-3,
    sigma2: float | None = None,
    sigma2_min: float | None = None,
    prior: tuple[Any, Any] | None = None,
    prior_weight: float = 1e4,
    source_mask: Any = None,
    target_mask: Any = None,
    init: tuple[Any, Any, Any] | None = None,
) -> RigidResult:
    """Rigid (``scale=False``) or similarity CPD (Myronenko & Song 2010, Fig. 2).

    Args:
        source: (M, D) or (B, M, D) moving points (D = 2 or 3), any units.
        target: (N, D) or (B, N, D) fixed points, same units.
        w: uniform outlier weight in [0, 1).
        scale: estimate a uniform scale as well (similarity).
        max_iter: EM iteration cap. tol: objective change that stops EM (normalised frame).
        sigma2: initial σ², caller's units squared (default: mean squared pair distance).
        sigma2_min: σ² floor, caller's units squared (default 1e-10 (float64) or 1e-6 (float32)
            of the target's squared scale).
        prior: known pairs ``(source_ids (K,), target_ids (K,))`` into the unpadded arrays.
        prior_weight: confidence of the pairs (pycpd's 1 / e_alpha, normalised frame).
        source_mask, target_mask: (M,) / (B, M) and (N,) / (B, N) bool, True = real point.
        init: starting ``(R (D, D), s, t (D,))``, caller's units (e.g. from a previous run).

    Returns:
        :class:`RigidResult` with ``points ≈ s · source @ Rᵀ + t`` on the target.

    Example:
        >>> res = rigid(v[::8], scan_points[::8])      # a subsample is enough for a rigid motion
        >>> moved = res.transform(v)                  # any points, by the same motion
    """
    opts = _options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)
    pairs, batched, ys = _prepare(source, target, source_mask, target_mask, prior, 0)
    dtype = ys.dtype
    out = _new_record("R", "s", "t")
    for pair in pairs:
        xn, mu_x, sx, yn, mu_y, sy = _frames(pair, common_scale=not scale)
        d = xn.shape[1]
        params = [
            torch.eye(d, dtype=dtype),
            torch.ones((), dtype=dtype),
            torch.zeros(d, dtype=dtype),
        ]
        if init is not None:
            r0 = as_tensor(init[0], "init[0] (R)", dtype=dtype).reshape(d, d)
            s0 = float(init[1])
            t0 = as_tensor(init[2], "init[2] (t)", dtype=dtype).reshape(d)
            params = [r0, torch.tensor(s0 * float(sy / sx), dtype=dtype),
                      (t0 + s0 * (r0 @ mu_y) - mu_x) / sx]  # fmt: skip
        ty0 = params[1] * yn @ params[0].T + params[2]

        def step(post: Posterior, _s2: float, xn=xn, yn=yn, params=params) -> torch.Tensor:
            params[:] = update_rigid(xn, yn, post, scale=scale)
            return params[1] * yn @ params[0].T + params[2]

        _run_em(opts, xn, ty0, sx, step, pair, True, out)
        r, s_n, t_n = params
        s_c = s_n * sx / sy
        out["R"].append(r)
        out["s"].append(s_c)
        out["t"].append(sx * t_n + mu_x - s_c * (r @ mu_y))
    return _finish(RigidResult, out, ys, batched, "R", "s", "t")


def affine(
    source: Any,
    target: Any,
    w: float = 0.0,
    max_iter: int = 100,
    tol: float = 1e-3,
    sigma2: float | None = None,
    sigma2_min: float | None = None,
    prior: tuple[Any, Any] | None = None,
    prior_weight: float = 1e4,
    source_mask: Any = None,
    target_mask: Any = None,
    init: tuple[Any, Any] | None = None,
) -> AffineResult:
    """Affine CPD (Myronenko & Song 2010, Fig. 3).

    Args:
        source, target, w, max_iter, tol, sigma2, sigma2_min, prior, prior_weight, source_mask,
            target_mask: as for :func:`rigid`.
        init: starting ``(B (D, D), t (D,))``, caller's units.

    Returns:
        :class:`AffineResult` with ``points ≈ source @ Bᵀ + t`` on the target.
    """
    opts = _options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)
    pairs, batched, ys = _prepare(source, target, source_mask, target_mask, prior, 1)
    dtype = ys.dtype
    out = _new_record("B", "t")
    for pair in pairs:
        xn, mu_x, sx, yn, mu_y, sy = _frames(pair, common_scale=False)
        d = xn.shape[1]
        sv = torch.linalg.svdvals(yn)
        if float(sv[-1]) <= 1e3 * torch.finfo(dtype).eps * float(sv[0]):
            raise DegenerateInputError(
                f"source: the points span fewer than D = {d} dimensions; an affine map is "
                "undetermined"
            )
        params = [torch.eye(d, dtype=dtype), torch.zeros(d, dtype=dtype)]
        if init is not None:
            b0 = as_tensor(init[0], "init[0] (B)", dtype=dtype).reshape(d, d)
            t0 = as_tensor(init[1], "init[1] (t)", dtype=dtype).reshape(d)
            params = [b0 * (sy / sx), (t0 + b0 @ mu_y - mu_x) / sx]
        ty0 = yn @ params[0].T + params[1]

        def step(post: Posterior, _s2: float, xn=xn, yn=yn, params=params) -> torch.Tensor:
            params[:] = update_affine(xn, yn, post)
            return yn @ params[0].T + params[1]

        _run_em(opts, xn, ty0, sx, step, pair, True, out)
        b_n, t_n = params
        b_c = b_n * (sx / sy)
        out["B"].append(b_c)
        out["t"].append(sx * t_n + mu_x - b_c @ mu_y)
    return _finish(AffineResult, out, ys, batched, "B", "t")


def nonrigid(
    source: Any,
    target: Any,
    beta: float = 2.0,
    lam: float = 2.0,
    low_rank: int | None = None,
    w: float = 0.0,
    max_iter: int = 100,
    tol: float = 1e-3,
    sigma2: float | None = None,
    sigma2_min: float | None = None,
    prior: tuple[Any, Any] | None = None,
    prior_weight: float = 1e4,
    source_mask: Any = None,
    target_mask: Any = None,
    init: Any = None,
    low_rank_method: str = "auto",
    solver: str = "auto",
    cg_tol: float = 1e-6,
) -> NonrigidResult:
    """Non-rigid (coherent) CPD (Myronenko & Song 2010, Fig. 4 and §5.1 for ``low_rank``).

    The displacement of the normalised source is ``G W`` with the Gaussian kernel
    ``G_ij = exp(−‖y_i − y_j‖² / 2β²)``; ``lam`` weighs its smoothness prior.

    Args:
        source, target, w, max_iter, sigma2, sigma2_min, prior, prior_weight, source_mask,
            target_mask: as for :func:`rigid`.
        beta: kernel width, in units of the normalised source (pycpd's beta).
        lam: regularisation weight (pycpd's alpha).
        low_rank: use the ``low_rank`` leading eigenpairs of G (None: the full kernel).
        tol: change of σ² (normalised frame) that stops EM.
        init: (M, D) starting kernel coefficients W (the ``.W`` of an earlier full-rank run on
            the same source, caller's units), e.g. to alternate with other steps.
        low_rank_method: ``"lanczos"`` (ARPACK on exact kernel products), ``"nystrom"``
            (max(4k, k + 50) random landmarks, seed 0) or ``"auto"`` (Lanczos up to 2 000
            points, else Nyström).
        solver: full-kernel M-step, ``"cg"`` (warm-started conjugate gradient preconditioned
            by a rank-100 Nyström approximation of G; same solution as the dense solve),
            ``"direct"`` (dense solve, as the paper) or ``"auto"`` (direct up to 600 points).
        cg_tol: CG relative residual.

    Returns:
        :class:`NonrigidResult`; ``result.transform(z)`` moves any points with the same field.
    """
    opts = _options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)
    beta = _check_float(beta, "beta", 0.0)
    lam = _check_float(lam, "lam", 0.0)
    cg_tol = _check_float(cg_tol, "cg_tol", 0.0)
    if low_rank_method not in ("auto", "lanczos", "nystrom"):
        raise ParameterError(
            f"low_rank_method: expected 'auto', 'lanczos' or 'nystrom', got {low_rank_method!r}"
        )
    if solver not in ("auto", "cg", "direct"):
        raise ParameterError(f"solver: expected 'auto', 'cg' or 'direct', got {solver!r}")
    pairs, batched, ys = _prepare(source, target, source_mask, target_mask, prior, 0)
    dtype = ys.dtype
    out = _new_record("W", "support", "width", "s", "t")
    for b, pair in enumerate(pairs):
        xn, mu_x, sx, yn, mu_y, sy = _frames(pair, common_scale=False)
        m, d = yn.shape
        kernel: torch.Tensor | LowRankKernel | Callable[[torch.Tensor], torch.Tensor]
        if low_rank is not None:
            if (
                isinstance(low_rank, bool)
                or not isinstance(low_rank, int)
                or not (1 <= low_rank < m)
            ):
                raise ParameterError(
                    f"low_rank: expected an int in [1, {m}) (M = {m} source points), got "
                    f"{low_rank!r}"
                )
            kernel = low_rank_kernel(yn, beta, low_rank, method=low_rank_method)
        elif m * m * yn.element_size() <= DENSE_KERNEL_BYTES:
            kernel = gaussian_kernel(yn, yn, beta)
        else:

            def kernel(v: torch.Tensor, yn=yn) -> torch.Tensor:
                return kernel_matmul(yn, yn, v, beta)

        use = solver
        if use == "auto":
            use = "direct" if (isinstance(kernel, torch.Tensor) and m <= _DIRECT_LIMIT) else "cg"
        if use == "direct" and not isinstance(kernel, torch.Tensor):
            raise ParameterError(
                "solver: 'direct' needs the full kernel in memory (no low_rank, M small enough)"
            )
        precond = None
        if use == "cg" and not isinstance(kernel, LowRankKernel):
            precond = low_rank_kernel(yn, beta, min(_PRECOND_RANK, m - 1), method="nystrom")
        w_n = torch.zeros_like(yn)
        gw = torch.zeros_like(yn)
        if init is not None:
            w0 = as_tensor(init, "init (W)", dtype=dtype)
            w0 = w0[b] if w0.dim() == 3 else w0
            if tuple(w0.shape) != (pair.y_all.shape[0], d):
                raise ShapeError(
                    f"init: expected W of shape ({pair.y_all.shape[0]}, {d}), got {tuple(w0.shape)}"
                )
            w_n = w0[pair.y_valid] / sx
            gw = (
                kernel.matmul(w_n)
                if isinstance(kernel, LowRankKernel)
                else (kernel @ w_n if isinstance(kernel, torch.Tensor) else kernel(w_n))
            )
        state = {"w": w_n, "disp": gw}
        ty0 = yn + gw
        # CG cannot resolve residuals much below the working precision (float32: ~1e-5).
        eff_tol = max(cg_tol, 100.0 * torch.finfo(dtype).eps)

        def step(post: Posterior, s2_now: float, yn=yn, kernel=kernel, state=state, use=use,
                 precond=precond, eff_tol=eff_tol):  # fmt: skip
            w_new, disp = update_nonrigid(
                yn,
                post,
                lam * s2_now,
                kernel,
                w0=state["w"],
                solver=use,
                cg_tol=eff_tol,
                precond_kernel=precond,
            )
            state["w"], state["disp"] = w_new, disp
            return yn + disp

        _run_em(opts, xn, ty0, sx, step, pair, False, out)
        if isinstance(kernel, LowRankKernel):
            coef, sup = kernel.field_coefficients(state["disp"]), kernel.support
            out["support"].append(sup * sy + mu_y)
        else:
            # Full kernel: one coefficient row per source row (zero on padding), so that ``.W``
            # can start a later run on the same source.
            coef = torch.zeros_like(pair.y_all).index_put_((pair.y_valid,), state["w"])
            out["support"].append(pair.y_all)
        # Back to caller's units: coefficients in target lengths, centres in the source frame.
        out["W"].append(coef * sx)
        out["width"].append(torch.tensor(beta * float(sy), dtype=dtype))
        s_c = sx / sy
        out["s"].append(s_c)
        out["t"].append(mu_x - s_c * mu_y)
    # Supports may differ in size across the batch: pad with zero-weight centres.
    size = max(w_.shape[0] for w_ in out["W"])
    for key in ("W", "support"):
        out[key] = [torch.cat([v, v.new_zeros(size - v.shape[0], v.shape[1])]) for v in out[key]]
    return _finish(NonrigidResult, out, ys, batched, "W", "support", "width", "s", "t")
