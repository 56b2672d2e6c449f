"""Coherent Point Drift: rigid, affine and non-rigid point-set registration in batched torch.

Myronenko & Song, "Point Set Registration: Coherent Point Drift", IEEE TPAMI 32(12), 2010; thesis
§2.6.3, §4.3.2. The source (M points, the GMM centroids) moves onto the target (N points, the
data). Each public function:

- validates ``(M, D)`` / ``(N, D)`` or batched ``(B, M, D)`` / ``(B, N, D)`` inputs (D = 2 or 3,
  float32 or float64) with optional boolean masks for padded sets;
- runs all B pairs as one tensor program (batched products, solves and eigendecompositions,
  no loop over the pairs); a pair that has converged is left unchanged while the others
  iterate, so each pair's result equals that of a call with its real points alone;
- moves each set to zero mean and unit scale (the root mean squared distance to the centroid), so
  that ``beta``, ``lam`` and ``tol`` mean the same at any scale (pycpd issue 33);
- runs EM with the chunked E-step of :mod:`.cpd_estep` (never an M×N matrix) and the M-steps of
  :mod:`.cpd_mstep`;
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

from torchcranio._checks import as_tensor, check_shape
from torchcranio.errors import DegenerateInputError, ParameterError
from torchcranio.registration.cpd_estep import Posterior, e_step, e_step_batched, initial_sigma2
from torchcranio.registration.cpd_kernel import (
    DENSE_KERNEL_BYTES,
    LANCZOS_AUTO_LIMIT,
    LowRankKernel,
    exact_eigenpairs_batched,
    gaussian_kernel,
    kernel_matmul,
    kernel_matmul_batched,
    lanczos_batched,
    low_rank_kernel,
    masked_kernel,
    nystrom_batched,
)
from torchcranio.registration.cpd_mstep import (
    add_prior,
    residual_sum,
    update_affine,
    update_nonrigid,
    update_rigid,
)
from torchcranio.registration.cpd_prepare import (
    Batch,
    Options,
    check_float,
    normalise,
    normalise_batched,
    options,
    prepare,
)
from torchcranio.registration.cpd_results import AffineResult, NonrigidResult, RigidResult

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

# Per-pair tensors (leading B axis) that the EM carries or reads.
_State = dict[str, Any]
_Step = Callable[[_State, _State, Posterior], _State]


# --------------------------------------------------------------------------------------------
# The EM loop (B pairs, normalised frame)


def _take(value: Any, idx: torch.Tensor | None) -> Any:
    """The active pairs' rows of a per-pair tensor or batched low-rank kernel."""
    if idx is None:
        return value
    if isinstance(value, LowRankKernel):
        return LowRankKernel(
            q=value.q[idx], lam=value.lam[idx], support=value.support[idx],
            extension=value.extension[idx],
        )  # fmt: skip
    return value[idx]


def _put(full: torch.Tensor, idx: torch.Tensor | None, part: torch.Tensor) -> torch.Tensor:
    """``full`` with the active pairs' rows replaced by ``part``."""
    if idx is None:
        return part
    out = full.clone()
    out[idx] = part
    return out


def _em(data: _State, state: _State, opts: Options, step: _Step, prior, objective: bool):
    """EM iterations on B pairs at once; each pair stops on its own tolerance.

    ``data`` holds the per-pair constants (``x``, ``x_mask``, ``y_mask``, ``floor`` and what
    ``step`` reads), ``state`` the evolving tensors (``ty``, ``sigma2`` in float64, and the
    M-step's parameters). Each iteration runs on the pairs still active only, so a pair that
    has converged keeps its values. ``step(data, state, posterior)`` returns the new state
    (with ``ty``) of the pairs it is given.

    Returns:
        ``(state, iterations (B,), converged (B,))``.
    """
    x = data["x"]
    n_batch, _, d = x.shape
    device = x.device
    tiny = torch.finfo(x.dtype).tiny
    q = torch.full((n_batch,), math.inf, dtype=torch.float64, device=device)
    it = torch.zeros(n_batch, dtype=torch.long, device=device)
    conv = torch.zeros(n_batch, dtype=torch.bool, device=device)
    active = torch.full((n_batch,), opts.max_iter > 0, dtype=torch.bool, device=device)
    while bool(active.any()):
        idx = None if bool(active.all()) else active.nonzero()[:, 0]
        dd = {k: _take(v, idx) for k, v in data.items()}
        ss = {k: _take(v, idx) for k, v in state.items()}
        s2 = ss["sigma2"]
        post = e_step_batched(dd["x"], ss["ty"], s2, opts.w, dd["x_mask"], dd["y_mask"])
        post_m = post if prior is None else add_prior(post, dd["x"], *prior, opts.prior_weight * s2)
        new = step(dd, ss, post_m)
        ssq = residual_sum(dd["x"], new["ty"], post).double()
        np_ = post.np.double().clamp(min=tiny)
        new["sigma2"] = torch.maximum(ssq / (np_ * d), dd["floor"])
        if objective:
            q_new = ssq / (2.0 * s2) + 0.5 * d * np_ * torch.log(s2)
            diff = (q_new - _take(q, idx)).abs()
            q = _put(q, idx, q_new)
        else:
            diff = (new["sigma2"] - s2).abs()
        for k, v in new.items():
            state[k] = _put(state[k], idx, v)
        done = diff <= opts.tol
        it_now = _take(it, idx) + 1
        it = _put(it, idx, it_now)
        conv = _put(conv, idx, done)
        active = _put(active, idx, ~done & (it_now < opts.max_iter))
    return state, it, conv


@dataclass
class _Frames:
    xn: torch.Tensor  # (B, N, D) normalised targets, padded rows zero
    mu_x: torch.Tensor  # (B, D)
    sx: torch.Tensor  # (B,)
    yn: torch.Tensor  # (B, M, D) normalised sources, padded rows zero
    mu_y: torch.Tensor
    sy: torch.Tensor


def _frames(bt: Batch, common_scale: bool) -> _Frames:
    xn, mu_x, sx = normalise_batched(bt.x, bt.x_mask, "target")
    yn, mu_y, sy = normalise_batched(bt.y, bt.y_mask, "source")
    if common_scale:
        # A rigid motion without scale needs one length unit for both sets.
        yn = yn * (sy / sx)[:, None, None]
        sy = sx
    return _Frames(xn, mu_x, sx, yn, mu_y, sy)


def _data(opts: Options, bt: Batch, fr: _Frames, ty0: torch.Tensor, **extra: Any):
    """The EM's constants and starting state: σ² and its floor per pair, normalised frame."""
    sx2 = fr.sx.double() ** 2
    if opts.sigma2 is not None:
        s2 = opts.sigma2 / sx2
    else:
        s2 = initial_sigma2(fr.xn, ty0, bt.x_mask, bt.y_mask).double()
    if opts.sigma2_min is not None:
        floor = opts.sigma2_min / sx2
    else:
        floor = torch.full_like(s2, _SIGMA2_FLOOR[fr.xn.dtype])
    data = {"x": fr.xn, "x_mask": bt.x_mask, "y_mask": bt.y_mask, "floor": floor, **extra}
    return data, torch.maximum(s2, floor)


def _result(cls, bt: Batch, fr: _Frames, state: _State, it, conv, **fields: torch.Tensor):
    """The result in the caller's units, unbatched for unbatched input."""

    def ub(v: torch.Tensor) -> torch.Tensor:
        return v if bt.batched else v[0]

    sigma2 = (state["sigma2"] * fr.sx.double() ** 2).to(fr.xn.dtype)
    res = cls(
        points=bt.source,
        sigma2=ub(sigma2),
        iterations=ub(it),
        converged=ub(conv),
        **{k: ub(v) for k, v in fields.items()},
    )
    res.points = res.transform(ub(bt.source))
    return res


def _init_tensor(value: Any, name: str, ref: torch.Tensor, shape: tuple[int, ...]):
    """An ``init`` part, one for all pairs or one per pair, as (B, *shape)."""
    t = as_tensor(value, name, dtype=ref.dtype).to(ref.device)
    return t.reshape(-1, *shape).expand(ref.shape[0], *shape)


def _matvec(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return (a @ v[..., None])[..., 0]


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
        max_iter: EM iteration cap.
        tol: objective change that stops EM (normalised frame).
        sigma2: initial σ², caller's units squared (default: mean squared pair distance).
        sigma2_min: σ² floor, caller's units squared (default 1e-10 (float64) or 1e-6 (float32)
            of the target's squared scale).
        prior: known pairs ``(source_ids (K,), target_ids (K,))`` into the unpadded arrays.
        prior_weight: confidence of the pairs (pycpd's 1 / e_alpha, normalised frame).
        source_mask: (M,) / (B, M) bool, True = real source point.
        target_mask: (N,) / (B, N) bool, True = real target point.
        init: starting ``(R (D, D), s, t (D,))``, caller's units (e.g. from a previous run);
            each part may also carry a leading B axis (one start per pair).

    Returns:
        :class:`RigidResult` with ``points ≈ s · source @ Rᵀ + t`` on the target.

    Example:
        >>> res = rigid(v[::8], scan_points[::8])      # a subsample is enough for a rigid motion
        >>> moved = res.transform(v)                  # any points, by the same motion
    """
    opts = options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)
    bt = prepare(source, target, source_mask, target_mask, prior, 0)
    fr = _frames(bt, common_scale=not scale)
    n_batch, _, d = fr.yn.shape
    r0 = torch.eye(d, dtype=fr.yn.dtype, device=fr.yn.device).expand(n_batch, d, d)
    s0, t0 = torch.ones_like(fr.sx), torch.zeros_like(fr.mu_x)
    if init is not None:
        r_in = _init_tensor(init[0], "init[0] (R)", fr.sx, (d, d))
        s_in = _init_tensor(init[1], "init[1] (s)", fr.sx, ())
        t_in = _init_tensor(init[2], "init[2] (t)", fr.sx, (d,))
        r0, s0 = r_in, s_in * (fr.sy / fr.sx)
        t0 = (t_in + s_in[:, None] * _matvec(r_in, fr.mu_y) - fr.mu_x) / fr.sx[:, None]
    ty0 = s0[:, None, None] * fr.yn @ r0.transpose(1, 2) + t0[:, None]
    data, s2 = _data(opts, bt, fr, ty0, y=fr.yn)

    def step(dd: _State, _ss: _State, post: Posterior) -> _State:
        r, s, t = update_rigid(dd["x"], dd["y"], post, scale=scale)
        ty = s[:, None, None] * dd["y"] @ r.transpose(1, 2) + t[:, None]
        return {"R": r, "s": s, "t": t, "ty": ty}

    state = {"R": r0, "s": s0, "t": t0, "ty": ty0, "sigma2": s2}
    state, it, conv = _em(data, state, opts, step, bt.prior, objective=True)
    r, s_n, t_n = state["R"], state["s"], state["t"]
    s_c = s_n * fr.sx / fr.sy
    t_c = fr.sx[:, None] * t_n + fr.mu_x - s_c[:, None] * _matvec(r, fr.mu_y)
    return _result(RigidResult, bt, fr, state, it, conv, R=r, s=s_c, t=t_c)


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
        source: as for :func:`rigid`.
        target: as for :func:`rigid`.
        w: as for :func:`rigid`.
        max_iter: as for :func:`rigid`.
        tol: as for :func:`rigid`.
        sigma2: as for :func:`rigid`.
        sigma2_min: as for :func:`rigid`.
        prior: as for :func:`rigid`.
        prior_weight: as for :func:`rigid`.
        source_mask: as for :func:`rigid`.
        target_mask: as for :func:`rigid`.
        init: starting ``(B (D, D), t (D,))``, caller's units (optionally one per pair).

    Returns:
        :class:`AffineResult` with ``points ≈ source @ Bᵀ + t`` on the target.
    """
    opts = options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)
    bt = prepare(source, target, source_mask, target_mask, prior, 1)
    fr = _frames(bt, common_scale=False)
    n_batch, _, d = fr.yn.shape
    sv = torch.linalg.svdvals(fr.yn)
    if bool((sv[:, -1] <= 1e3 * torch.finfo(fr.yn.dtype).eps * sv[:, 0]).any()):
        raise DegenerateInputError(
            f"source: the points span fewer than D = {d} dimensions; an affine map is undetermined"
        )
    b0 = torch.eye(d, dtype=fr.yn.dtype, device=fr.yn.device).expand(n_batch, d, d)
    t0 = torch.zeros_like(fr.mu_x)
    if init is not None:
        b_in = _init_tensor(init[0], "init[0] (B)", fr.sx, (d, d))
        t_in = _init_tensor(init[1], "init[1] (t)", fr.sx, (d,))
        b0 = b_in * (fr.sy / fr.sx)[:, None, None]
        t0 = (t_in + _matvec(b_in, fr.mu_y) - fr.mu_x) / fr.sx[:, None]
    ty0 = fr.yn @ b0.transpose(1, 2) + t0[:, None]
    data, s2 = _data(opts, bt, fr, ty0, y=fr.yn)

    def step(dd: _State, _ss: _State, post: Posterior) -> _State:
        b, t = update_affine(dd["x"], dd["y"], post)
        return {"B": b, "t": t, "ty": dd["y"] @ b.transpose(1, 2) + t[:, None]}

    state = {"B": b0, "t": t0, "ty": ty0, "sigma2": s2}
    state, it, conv = _em(data, state, opts, step, bt.prior, objective=True)
    b_c = state["B"] * (fr.sx / fr.sy)[:, None, None]
    t_c = fr.sx[:, None] * state["t"] + fr.mu_x - _matvec(b_c, fr.mu_y)
    return _result(AffineResult, bt, fr, state, it, conv, B=b_c, t=t_c)


def _chunked(beta: float) -> Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]:
    """``(y, mask, V) ↦ G V`` for the masked kernel, one block of rows at a time."""

    def apply(y: torch.Tensor, mask: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        mf = mask.to(y.dtype)[:, :, None]
        return kernel_matmul_batched(y, y, v * mf, beta) * mf

    return apply


def _nonrigid_kernel(fr: _Frames, bt: Batch, beta: float, low_rank, low_rank_method, solver):
    """Choose the kernel, the solver and the CG preconditioner, once for the whole batch.

    The kernel is dense, low-rank or None for chunked products; the choice is made by the batch's
    largest pair.
    """
    yn, ym = fr.yn, bt.y_mask
    n_batch, m_pad, _ = yn.shape
    counts = ym.sum(1).tolist()
    m_lo, m_hi = min(counts), max(counts)
    kernel: torch.Tensor | LowRankKernel | None
    if low_rank is not None:
        if isinstance(low_rank, bool) or not isinstance(low_rank, int) or not 1 <= low_rank < m_lo:
            raise ParameterError(
                f"low_rank: expected an int in [1, {m_lo}) (M = {m_lo} source points), got "
                f"{low_rank!r}"
            )
        method = low_rank_method
        if method == "auto":
            method = "lanczos" if m_hi <= LANCZOS_AUTO_LIMIT else "nystrom"
        if method == "lanczos":
            kernel = lanczos_batched(yn, ym, beta, low_rank)
        elif method == "eigh":
            kernel = exact_eigenpairs_batched(yn, ym, beta, low_rank)
        else:
            kernel = nystrom_batched(yn, ym, beta, [low_rank] * n_batch)
    elif n_batch * m_pad * m_pad * yn.element_size() <= DENSE_KERNEL_BYTES:
        kernel = masked_kernel(yn, ym, beta)
    else:
        kernel = None
    use = solver
    if use == "auto":
        use = "direct" if (isinstance(kernel, torch.Tensor) and m_hi <= _DIRECT_LIMIT) else "cg"
    if use == "direct" and not isinstance(kernel, torch.Tensor):
        raise ParameterError(
            "solver: 'direct' needs the full kernel in memory (no low_rank, M small enough)"
        )
    precond = None
    if use == "cg" and not isinstance(kernel, LowRankKernel):
        ranks = [min(_PRECOND_RANK, m_b - 1) for m_b in counts]
        precond = nystrom_batched(yn, ym, beta, ranks)
    return kernel, use, precond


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
    ``G_ij = exp(−‖y_i − y_j‖² / 2β²)``; ``lam`` weighs its smoothness prior. In a batch the
    ``"auto"`` choices below are made once, by the largest pair.

    Args:
        source: as for :func:`rigid`.
        target: as for :func:`rigid`.
        w: as for :func:`rigid`.
        max_iter: as for :func:`rigid`.
        sigma2: as for :func:`rigid`.
        sigma2_min: as for :func:`rigid`.
        prior: as for :func:`rigid`.
        prior_weight: as for :func:`rigid`.
        source_mask: as for :func:`rigid`.
        target_mask: as for :func:`rigid`.
        beta: kernel width, in units of the normalised source (pycpd's beta).
        lam: regularisation weight (pycpd's alpha).
        low_rank: use the ``low_rank`` leading eigenpairs of G (None: the full kernel).
        tol: change of σ² (normalised frame) that stops EM.
        init: (M, D) or (B, M, D) starting kernel coefficients W (the ``.W`` of an earlier
            full-rank run on the same source, caller's units), e.g. to alternate with other steps.
        low_rank_method: ``"lanczos"`` (ARPACK on exact kernel products, pair by pair before
            the EM), ``"eigh"`` (the same eigenpairs from one batched dense eigendecomposition:
            the GPU choice), ``"nystrom"`` (max(4k, k + 50) random landmarks, seed 0) or
            ``"auto"`` (Lanczos up to 2 000 points, else Nyström).
        solver: full-kernel M-step, ``"cg"`` (warm-started conjugate gradient preconditioned
            by a rank-100 Nyström approximation of G; same solution as the dense solve),
            ``"direct"`` (dense solve, as the paper) or ``"auto"`` (direct up to 600 points).
        cg_tol: CG relative residual.

    Returns:
        :class:`NonrigidResult`; ``result.transform(z)`` moves any points with the same field.
    """
    opts = options(w, max_iter, tol, sigma2, sigma2_min, prior_weight)
    beta = check_float(beta, "beta", 0.0)
    lam = check_float(lam, "lam", 0.0)
    cg_tol = check_float(cg_tol, "cg_tol", 0.0)
    if low_rank_method not in ("auto", "lanczos", "eigh", "nystrom"):
        raise ParameterError(
            "low_rank_method: expected 'auto', 'lanczos', 'eigh' or 'nystrom', got "
            f"{low_rank_method!r}"
        )
    if solver not in ("auto", "cg", "direct"):
        raise ParameterError(f"solver: expected 'auto', 'cg' or 'direct', got {solver!r}")
    bt = prepare(source, target, source_mask, target_mask, prior, 0)
    fr = _frames(bt, common_scale=False)
    yn, ym = fr.yn, bt.y_mask
    kernel, use, precond = _nonrigid_kernel(fr, bt, beta, low_rank, low_rank_method, solver)
    chunked = _chunked(beta)

    def apply(dd: _State, v: torch.Tensor) -> torch.Tensor:
        k = dd.get("kernel")
        if isinstance(k, LowRankKernel):
            return k.matmul(v)
        return k @ v if k is not None else chunked(dd["y"], dd["y_mask"], v)

    w_n = torch.zeros_like(yn)
    extra = {"y": yn, **({} if kernel is None else {"kernel": kernel})}
    if precond is not None:
        extra["precond"] = precond
    if init is not None:
        w0 = as_tensor(init, "init (W)", dtype=yn.dtype).to(yn.device)
        check_shape(w0, "init", ["B?", "M", "D"], dims={"M": yn.shape[1], "D": yn.shape[2]})
        w_n = w0.expand_as(yn) * ym[:, :, None] / fr.sx[:, None, None]
    gw = apply({**extra, "y_mask": ym}, w_n)
    # CG cannot resolve residuals much below the working precision (float32: ~1e-5).
    eff_tol = max(cg_tol, 100.0 * torch.finfo(yn.dtype).eps)

    def step(dd: _State, ss: _State, post: Posterior) -> _State:
        k = dd.get("kernel")
        if k is None:

            def k(v: torch.Tensor) -> torch.Tensor:
                return chunked(dd["y"], dd["y_mask"], v)

        w_new, disp = update_nonrigid(
            dd["y"], post, lam * ss["sigma2"], k, w0=ss["w"], solver=use, cg_tol=eff_tol,
            precond_kernel=dd.get("precond"),
        )  # fmt: skip
        return {"w": w_new, "disp": disp, "ty": dd["y"] + disp}

    data, s2 = _data(opts, bt, fr, yn + gw, **extra)
    state = {"w": w_n, "disp": gw, "ty": yn + gw, "sigma2": s2}
    state, it, conv = _em(data, state, opts, step, bt.prior, objective=False)
    if isinstance(kernel, LowRankKernel):
        coef = kernel.field_coefficients(state["disp"])
        support = kernel.support * fr.sy[:, None, None] + fr.mu_y[:, None]
    else:
        # Full kernel: one coefficient row per source row (zero on padding), so that ``.W``
        # can start a later run on the same source.
        coef, support = state["w"] * ym[:, :, None], bt.source
    # Back to caller's units: coefficients in target lengths, centres in the source frame.
    s_c = fr.sx / fr.sy
    return _result(
        NonrigidResult, bt, fr, state, it, conv,
        W=coef * fr.sx[:, None, None], support=support, width=beta * fr.sy, s=s_c,
        t=fr.mu_x - s_c[:, None] * fr.mu_y,
    )  # fmt: skip
