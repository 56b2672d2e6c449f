"""Iterative Coherent Point Drift (ICPD), thesis §4.3.2, Algorithm 1 (steps 4-16).

CPD-nonrigid is most stable when it is given coarse correspondences and point sets of equal size
(thesis §4.3.2). ICPD supplies both in the manner of ICP: every loop

1. takes the nearest scan point of each deformed-template vertex (selection S_old),
2. fits the least-squares affine map from the template to those points and applies it,
3. takes the nearest scan points again (S_new),
4. runs CPD-nonrigid from the template to the point set ``S_new X_scan`` (one target per template
   vertex) and applies the recovered displacement field,

and stops once fewer than 0.1 % of the nearest-neighbour selections change between the start and
the end of a loop. The smooth result is then projected onto the scan by LB-regularised projection
(:mod:`torchcranio.registration.lb_projection`).

Two additions for raw scans, both off by default: nearest-neighbour pairs further than
``trim × median`` are left out of the affine fit and the CPD target (holes and outliers), and CPD
can run on a random subset of the template, its displacement field being evaluated at every
vertex afterwards (speed on full-resolution templates). A third, also off by default, is
hysteresis in the selection: a vertex halfway between two scan points keeps the one it had unless
the other is clearly nearer, so that such ties stop flipping and the 0.1 % rule can be met.

A fourth, also off by default, is speed: the warm start. Each loop of Algorithm 1 runs a whole
CPD-nonrigid, annealing σ² down from the spread of the point sets; after the first loop the
template is already on the scan, and that annealing redoes the coarse fit every loop (about 22
EM iterations each on the 10 101-vertex benchmark). With ``warm_start`` the loops after the
first only refine: CPD starts from the previous loop's final σ² (its EM then stops after one or
two iterations), and with ``low_rank`` it runs on the kernel's leading eigenfunctions computed
once, at the start of the second loop, on the CPD vertices (a Nyström extension evaluated once
at every template vertex), instead of a new eigendecomposition and a new (M × subset) kernel
evaluation every loop. The kernel is wide (``beta`` in units of the template's size) and the
later loops move the template by millimetres, so the fixed kernel is the loop's own to within
that motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch

from torchcranio._checks import check_points
from torchcranio._deprecation import renamed_arguments
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.registration._fit import fit_affine, random_subset

__all__ = ["ICPDResult", "icpd"]


@dataclass
class ICPDResult:
    """Result of :func:`icpd`.

    Attributes:
        points: (M, 3) deformed template, millimetres, in the scan's frame.
        loops: number of ICPD loops run.
        converged: whether fewer than ``tol × M`` selections changed in the last loop.
        changed: per loop, the number of nearest-neighbour selections that changed.
        iterations: per loop, the EM iterations of its CPD-nonrigid.
    """

    points: torch.Tensor
    loops: int
    converged: bool
    changed: list[int] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)


class _Basis(NamedTuple):
    """The kernel of the refinement loops, fixed at the start of the second loop.

    ``kernel`` holds the leading eigenpairs of the Gaussian kernel on the CPD vertices (the
    subset, normalised frame) and ``field`` (M, k) their Nyström extensions at every template
    vertex, so that a displacement ``Q c`` of the subset is ``field @ c`` everywhere.
    """

    sub: torch.Tensor
    kernel: Any
    field: torch.Tensor


def _basis(y: torch.Tensor, sub: torch.Tensor, beta: float, rank: int) -> _Basis:
    from torchcranio.registration import cpd
    from torchcranio.registration.cpd_kernel import kernel_matmul

    yn, mu, scale = cpd.normalise(y[sub])
    kernel = cpd.low_rank_kernel(yn, beta, min(rank, sub.numel() - 1))
    c = yn.mean(0)  # centred before the kernel, as NonrigidResult.transform
    field = kernel_matmul((y - mu) / scale - c, kernel.support - c, kernel.extension, beta)
    return _Basis(sub, kernel, field)


def _refine(
    y: torch.Tensor,
    target: torch.Tensor,
    keep: torch.Tensor,
    basis: _Basis,
    lam: float,
    w: float,
    sigma2: float,
    max_iter: int,
    tol: float,
) -> tuple[torch.Tensor, float, int]:
    """One refinement loop's CPD-nonrigid on the fixed basis, from the previous loop's σ².

    Args:
        y: (M, D) template vertices; the CPD sources are ``y[basis.sub]``.
        target: (S, D) one target per subset vertex (the rows of dropped pairs unused).
        keep: (S,) bool, the subset vertices whose pair survived the trim.
        basis: the fixed kernel basis (:func:`_basis`).
        lam: CPD-nonrigid regularisation weight.
        w: CPD's uniform outlier weight in [0, 1).
        sigma2: starting σ², caller's units squared.
        max_iter: EM iteration cap.
        tol: change of σ² (normalised frame) that stops EM, as in ``cpd.nonrigid``.

    Returns:
        ``(moved (M, D), final σ² in the caller's units squared, EM iterations)``.
    """
    from torchcranio.registration import cpd
    from torchcranio.registration.cpd_estep import e_step_batched

    src = y[basis.sub]
    _, mu_y, sy = cpd.normalise(src[keep])
    xn, mu_x, sx = cpd.normalise(target[keep])
    yn = (src - mu_y) / sy
    s2 = torch.tensor([sigma2 / float(sx) ** 2], dtype=torch.float64)
    floor = 1e-10 if y.dtype == torch.float64 else 1e-6  # cpd.nonrigid's default σ² floor
    disp = torch.zeros_like(yn)
    it = 0
    while it < max_iter:
        it += 1
        post = e_step_batched(xn[None], (yn + disp)[None], s2, w, y_mask=keep[None])
        post = cpd.Posterior(p1=post.p1[0], pt1=post.pt1[0], px=post.px[0], np=post.np[0])
        _, disp = cpd.update_nonrigid(yn, post, lam * float(s2), basis.kernel)
        ssq = float(cpd.residual_sum(xn, yn + disp, post))
        new = max(ssq / (max(float(post.np), 1e-300) * y.shape[1]), floor)
        done = abs(new - float(s2)) <= tol
        s2 = torch.tensor([new], dtype=torch.float64)
        if done:
            break
    coef = basis.kernel.q.transpose(-1, -2) @ disp
    moved = ((y - mu_y) / sy + basis.field @ coef) * sx + mu_x
    return moved.to(y.dtype), float(s2) * float(sx) ** 2, it


def _inliers(dist: torch.Tensor, trim: float | None) -> torch.Tensor | None:
    if trim is None:
        return None
    keep = dist <= trim * dist.median()
    return keep if int(keep.sum()) >= 4 else None


@renamed_arguments(scan="target", max_loops="max_iter")
def icpd(
    template: Any,
    target: Any,
    *,
    max_iter: int = 20,
    tol: float = 1e-3,
    beta: float = 2.0,
    lam: float = 2.0,
    w: float = 0.0,
    cpd_max_iter: int = 50,
    cpd_tol: float = 1e-5,
    low_rank: int | None = None,
    trim: float | None = None,
    max_points: int | None = None,
    seed: int = 0,
    hysteresis: float = 0.0,
    warm_start: bool = False,
) -> ICPDResult:
    """ICPD registration of an aligned (and adapted) template to a scan (Algorithm 1, steps 4-16).

    Args:
        template: (M, 3) float tensor, millimetres: the template already in the scan's frame
            (after the landmark similarity and, usually, the adaptive template).
        target: (N, 3) float tensor, millimetres, the scan's points (``scan`` before; deprecated
            alias).
        max_iter: cap on ICPD loops (``max_loops`` before; deprecated alias).
        tol: stop when fewer than ``tol × M`` nearest-neighbour selections change in a loop
            (the thesis' 0.1 %).
        beta: CPD-nonrigid kernel width (CPD's normalised units, see
            :func:`torchcranio.registration.cpd.nonrigid`).
        lam: CPD-nonrigid regularisation weight.
        w: CPD's uniform outlier weight in [0, 1).
        cpd_max_iter: EM iterations of each CPD-nonrigid call.
        cpd_tol: EM tolerance of each CPD-nonrigid call.
        low_rank: optional rank of CPD-nonrigid's kernel approximation.
        trim: when given, nearest-neighbour pairs longer than ``trim`` times the median pair are
            left out (robustness to holes and outliers); None keeps all pairs, as the thesis.
        max_points: run CPD-nonrigid on at most this many template vertices; None uses all.
        seed: seed of that subsampling.
        hysteresis: a vertex keeps its previous scan point unless the nearest one is closer by
            more than this fraction (0.2: 20 %). Template vertices lying between two scan
            points otherwise swap them at every small move, and the count of changed
            selections then levels off at 0.5-2 % instead of reaching ``tol``; 0 re-selects the
            plain nearest neighbour every time, as the thesis.
        warm_start: loops after the first start CPD-nonrigid from the previous loop's σ²
            and, with ``low_rank``, keep the kernel basis of the second loop (see the module
            notes); False runs a full CPD-nonrigid every loop, as the thesis.

    Returns:
        :class:`ICPDResult`.

    Example:
        >>> res = icpd(v, scan.vertices, beta=0.5, lam=1.0)  # minutes on a CPU  # doctest: +SKIP
    """
    from torchcranio.geometry import NearestNeighbourIndex
    from torchcranio.registration import cpd

    y, batched = check_points(template, "template", dims=(3,), min_points=4)
    x, xb = check_points(target, "target", dims=(3,), dtype=y.dtype, min_points=4)
    if batched or xb:
        raise ShapeError(
            f"template and target: expected unbatched (M, 3) and (N, 3) point sets, got "
            f"{tuple(y.shape)} and {tuple(x.shape)} (use register() for several scans)"
        )
    if max_iter < 1:
        raise ParameterError(f"max_iter: expected at least 1, got {max_iter}")
    if not 0 <= tol < 1:
        raise ParameterError(f"tol: expected a fraction in [0, 1), got {tol}")
    if not hysteresis >= 0:
        raise ParameterError(f"hysteresis: expected a non-negative fraction, got {hysteresis}")
    if trim is not None and not trim > 1:
        raise ParameterError(f"trim: expected None or a number above 1, got {trim}")
    y, x = y[0], x[0]
    m = y.shape[0]
    index = NearestNeighbourIndex(x)
    sub = random_subset(m, max_points, torch.Generator().manual_seed(seed))
    changed: list[int] = []
    iterations: list[int] = []
    converged = False
    loops = 0

    def select(points: torch.Tensor, previous: torch.Tensor | None) -> Any:
        # Nearest scan points, keeping the previous selection where it is nearly as close.
        found = index.query(points)
        if previous is None or hysteresis == 0:
            return found
        d_prev = (points - x[previous]).norm(dim=1)
        stay = d_prev <= (1 + hysteresis) * found.distance
        return found._replace(
            index=torch.where(stay, previous, found.index),
            distance=torch.where(stay, d_prev, found.distance),
        )

    nn = select(y, None)
    s2_prev: float | None = None
    basis: _Basis | None = None
    while loops < max_iter:
        loops += 1
        s_old = nn.index
        # Steps 6-8: affine update against the current nearest neighbours.
        keep = _inliers(nn.distance, trim)
        B, t = fit_affine(y, x[s_old], None if keep is None else keep.to(y.dtype))
        y = y @ B.T + t
        # Steps 9-11: CPD-nonrigid from the template to its nearest-neighbour point set.
        nn = select(y, s_old)
        keep = _inliers(nn.distance, trim)
        ids = torch.arange(m) if sub is None else sub
        k_sub = None if keep is None else keep[ids]
        if k_sub is not None and int(k_sub.sum()) < 4:
            k_sub = None
        if warm_start and s2_prev is not None and low_rank is not None:
            # A refinement loop: from the last σ², on the kernel basis of the second loop.
            if basis is None:
                basis = _basis(y, ids, beta, low_rank)
            if k_sub is None:
                k_sub = torch.ones(ids.numel(), dtype=torch.bool)
            y, s2_prev, n_it = _refine(
                y, x[nn.index[ids]], k_sub, basis, lam, w, s2_prev, cpd_max_iter, cpd_tol
            )
        else:
            if k_sub is not None:  # the source keeps only vertices whose pair survived the trim
                ids = ids[k_sub]
            res = cpd.nonrigid(
                y[ids],
                x[nn.index[ids]],
                beta=beta,
                lam=lam,
                w=w,
                max_iter=cpd_max_iter,
                tol=cpd_tol,
                sigma2=s2_prev if warm_start else None,
                low_rank=None if low_rank is None else min(low_rank, ids.numel() - 1),
            )
            s2_prev, n_it = float(res.sigma2), int(res.iterations)
            y = (res.points if ids.numel() == m else res.transform(y)).to(y.dtype)
        # Steps 12-15: stop once the selection has stabilised.
        nn = select(y, nn.index)
        n_changed = int((nn.index != s_old).sum())
        changed.append(n_changed)
        iterations.append(n_it)
        if n_changed < tol * m:
            converged = True
            break
    return ICPDResult(y, loops, converged, changed, iterations)
