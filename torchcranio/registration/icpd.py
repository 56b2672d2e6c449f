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
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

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
    """

    points: torch.Tensor
    loops: int
    converged: bool
    changed: list[int] = field(default_factory=list)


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
        if keep is not None:  # the source keeps only vertices whose pair survived the trim
            ids = ids[keep[ids]]
        res = cpd.nonrigid(
            y[ids],
            x[nn.index[ids]],
            beta=beta,
            lam=lam,
            w=w,
            max_iter=cpd_max_iter,
            tol=cpd_tol,
            low_rank=None if low_rank is None else min(low_rank, ids.numel() - 1),
        )
        y = (res.points if ids.numel() == m else res.transform(y)).to(y.dtype)
        # Steps 12-15: stop once the selection has stabilised.
        nn = select(y, nn.index)
        n_changed = int((nn.index != s_old).sum())
        changed.append(n_changed)
        if n_changed < tol * m:
            converged = True
            break
    return ICPDResult(y, loops, converged, changed)
