"""Landmark-free placement of a template on a scan in any pose, and the scan's length unit.

A scan without landmarks may come in any orientation. Rigid CPD started from the identity finds
the right pose only when the scan is already roughly upright and facing the template's way, so
:func:`place` tries several starts and keeps the one that explains the scan best:

1. Both point sets get a frame from their own geometry: the mirror-symmetry plane (a head and a
   face are bilaterally symmetric, and a symmetric shape's plane normal is one of its principal
   axes; each axis is refined by mirror ICP and the one that reflects the set onto itself best is
   kept) and, inside that plane, the principal axis of largest spread.
2. A start maps the template's frame onto the scan's with the normals matched (either sign) and a
   rotation about the normal (``turns`` steps): the normal fixes two rotational degrees of
   freedom, the steps sample the third, so the starts cover every orientation.
3. Each start gets its best translation on a grid, with the two symmetry planes kept together
   (a face-only scan sits at the template's face, not at its centre), scored by a tabulated
   distance field of the template; the best starts are refined by a short one-sided similarity
   ICP (scan → template, trimmed), the best of those by a similarity CPD
   (:func:`torchcranio.registration.cpd.rigid`, the template as the mixture and the scan as the
   data, with an outlier weight) and a longer ICP.
4. Every refined start is scored by the robust mean distance from the scan's points to the placed
   template — one-sided, so that template parts that the scan does not cover (the cranium of a
   face-only scan) cost nothing — and the lowest score wins.

:func:`unit_factor` reads a scan's length unit from its size against the template's (both are
heads: a scan in metres is a thousand times smaller) and returns the factor to millimetres.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from torchcranio._checks import as_tensor, check_finite
from torchcranio.errors import ParameterError, ShapeError, UnitsError

__all__ = ["Placement", "place", "symmetry_frame", "unit_factor", "UNITS"]

# Length units a scan may come in → factor to millimetres.
UNITS: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
# RMS radius of a scan over the template's, in millimetres, that reads as a head scan: a face-only
# scan of an adult is about 0.6 of a full head, a child's full head about 0.8, an adult's 1.
_SIZE_RANGE = (0.3, 2.0)
# Scan points farther from the placed template than this many template RMS radii are outliers
# for the score (holes, stray points, the parts of the scan the template does not cover).
_SCORE_CAP = 0.1


class Placement(NamedTuple):
    """A similarity from the template to the scan: ``placed = s * template @ R.T + t``.

    Attributes:
        R: (3, 3) rotation (det +1). s: () scale. t: (3,) translation, scan units.
        score: robust mean distance from the scan's points to the placed template, scan units
            (each distance capped at a tenth of the template's RMS radius); lower is better.
    """

    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    score: float


def _points(x: Any, name: str) -> torch.Tensor:
    p = as_tensor(x, name)
    p = p.double() if not p.is_floating_point() else p.double()
    if p.dim() != 2 or p.shape[1] != 3:
        raise ShapeError(f"{name}: expected (N, 3) points, got shape {tuple(p.shape)}")
    if p.shape[0] < 10:
        raise ShapeError(f"{name}: expected at least 10 points, got {p.shape[0]}")
    check_finite(p, name)
    return p


def _rms_radius(p: torch.Tensor) -> float:
    return float((p - p.mean(0)).square().sum(-1).mean().sqrt())


def unit_factor(template: Any, scan: Any, units: str | None = None, name: str = "scan") -> float:
    """The factor that brings a scan to millimetres, from ``units`` or from its size.

    With ``units=None`` the scan's RMS radius is compared with the template's (a head in
    millimetres): a ratio near 1 (0.3 to 2: a full head, a half or a face-only scan) reads as
    millimetres, near 0.1 as centimetres, near 0.001 as metres.

    Args:
        template: (V, 3) template vertices, millimetres.
        scan: (N, 3) scan points, unknown unit.
        units: "mm", "cm", "m" or None (read from the size).
        name: the scan's name in error messages.

    Returns:
        1, 10 or 1000.

    Raises:
        ParameterError: ``units`` is not one of :data:`UNITS` or None.
        UnitsError: ``units=None`` and the size fits no unit (too large, or between two).
    """
    if units is not None:
        if units not in UNITS:
            raise ParameterError(f"units: expected one of {tuple(UNITS)} or None, got {units!r}")
        return UNITS[units]
    ratio = _rms_radius(_points(scan, name)) / _rms_radius(_points(template, "template"))
    for factor in UNITS.values():
        if _SIZE_RANGE[0] <= ratio * factor <= _SIZE_RANGE[1]:
            return factor
    guesses = ", ".join(f"{ratio * f:.3g} in {u}" for u, f in UNITS.items())
    raise UnitsError(
        f"{name}: its size is {ratio:.3g} times the template's ({guesses}), which fits no unit "
        f"(a head scan in millimetres is {_SIZE_RANGE[0]}-{_SIZE_RANGE[1]} times the "
        "template); pass units='mm', 'cm' or 'm'"
    )


def _mirror_plane(
    p: torch.Tensor, tree: cKDTree, normal: torch.Tensor, iters: int
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Refine a mirror plane by ICP.

    Reflect, pair each point with the nearest point to its mirror image, fit the plane of those
    pairs in closed form (as in :mod:`torchcranio.symmetry.plane`, eq. 5.25). Returns (normal,
    centre, median residual).
    """
    n = normal / normal.norm()
    c = p.mean(0)
    for _ in range(iters + 1):
        mirrored = p - 2.0 * ((p - c) @ n)[:, None] * n
        dist, idx = tree.query(mirrored.numpy())
        dist = torch.from_numpy(dist)
        if _ == iters:
            break
        keep = dist <= 2.5 * dist.median() + 1e-12
        a, b = p[keep], p[torch.from_numpy(idx)[keep]]
        mid, diff = (a + b) / 2, a - b
        mid_c = mid - mid.mean(0)
        diff_c = diff
        m = 4 * mid_c.T @ mid_c - diff_c.T @ diff_c
        new = torch.linalg.eigh(m).eigenvectors[:, 0]
        n = new if float(new @ n) >= 0 else -new
        c = mid.mean(0)
    return n, c, float(dist.median())


def _candidate_frames(
    p: torch.Tensor, iters: int
) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
    """One frame per principal axis taken as the mirror normal (refined by mirror ICP).

    Sorted by mirror residual: ``(F, centre, residual)``.
    """
    centred = p - p.mean(0)
    axes = torch.linalg.eigh(centred.T @ centred).eigenvectors  # ascending spread
    tree = cKDTree(p.numpy())
    out = []
    for k in range(3):
        n, c, res = _mirror_plane(p, tree, axes[:, k], iters)
        inplane = centred - (centred @ n)[:, None] * n
        a2 = torch.linalg.eigh(inplane.T @ inplane).eigenvectors[:, -1]
        a2 = a2 - (a2 @ n) * n
        a2 = a2 / a2.norm()
        out.append((torch.stack([n, a2, torch.linalg.cross(n, a2)], dim=1), c, res))
    return sorted(out, key=lambda f: f[2])


def symmetry_frame(points: Any, iters: int = 8) -> tuple[torch.Tensor, torch.Tensor, float]:
    """A frame from a point set's own geometry: its mirror-symmetry plane and principal axes.

    Each principal axis is tried as the plane's normal, refined by mirror ICP; the plane that
    reflects the set onto itself best is kept.

    Args:
        points: (N, 3) points (a few hundred to a few thousand suffice).
        iters: mirror-ICP steps per candidate plane.

    Returns:
        ``(F, centre, residual)``: F (3, 3) a rotation whose first column is the symmetry plane's
        normal and whose second is the in-plane principal axis of largest spread; centre (3,) a
        point of the plane; residual the median distance of the reflected points to the set.
        The signs of the axes are arbitrary.
    """
    return _candidate_frames(_points(points, "points"), iters)[0]


def _about_x(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)


def _starts(f_tpl: torch.Tensor, f_scan: torch.Tensor, turns: int) -> list[torch.Tensor]:
    """Rotations taking the template's symmetry normal to ± the scan's.

    At ``turns`` angles about it: ``F_scan · flip · Rx(θ) · F_tplᵀ``.
    """
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))  # x → −x, det +1
    out = []
    for f in (torch.eye(3, dtype=torch.float64), flip):
        for k in range(turns):
            out.append(f_scan @ f @ _about_x(2 * math.pi * k / turns) @ f_tpl.T)
    return out


class _DistanceField:
    """Distance from any point to the nearest template vertex, capped at ``cap``.

    Tabulated on a voxel grid (a coarse search evaluates it at millions of points); the grid reaches
    two caps beyond the template, so a point outside it reads the cap.
    """

    def __init__(self, tpl: torch.Tensor, voxel: float, cap: float) -> None:
        from scipy.ndimage import distance_transform_edt

        p = tpl.numpy()
        self.lo = p.min(0) - 2 * cap
        self.shape = np.ceil((p.max(0) + 2 * cap - self.lo) / voxel).astype(np.int64) + 1
        free = np.ones(tuple(self.shape), dtype=bool)
        ijk = np.rint((p - self.lo) / voxel).astype(np.int64)
        free[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = False
        self.table = np.minimum(distance_transform_edt(free) * voxel, cap).ravel()
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])
        self.voxel = voxel

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """(..., 3) points → (...) capped distances."""
        ijk = np.rint((q - self.lo) / self.voxel).astype(np.int64)
        np.clip(ijk, 0, self.shape - 1, out=ijk)
        return self.table[ijk @ self.strides]


def _search(
    field: _DistanceField,
    scan: torch.Tensor,
    c_scan: torch.Tensor,
    f_tpl: torch.Tensor,
    c_tpl: torch.Tensor,
    rotations: list[torch.Tensor],
    step: float,
    reach: float,
) -> list[tuple[float, torch.Tensor, torch.Tensor]]:
    """Each rotation's best translation (s = 1) with the scan's symmetry plane on the template's.

    The scan's plane centre slides over a grid in the template's plane (a part of a head need not
    sit at the head's centre). Returns (score, R, t) per rotation.
    """
    r = torch.arange(-reach, reach + step / 2, step, dtype=torch.float64)
    grid = torch.cartesian_prod(r, r)
    offsets = grid[:, :1] * f_tpl[:, 1] + grid[:, 1:] * f_tpl[:, 2]  # (G, 3) in the plane
    out = []
    off = offsets.numpy()[:, None]
    for R in rotations:
        q = ((scan - c_scan) @ R + c_tpl).numpy()  # (P, 3): the scan in the template's frame
        cost = field(q[None] + off).mean(1)  # (G,)
        k = int(cost.argmin())
        out.append((float(cost[k]), R, c_scan - (c_tpl + offsets[k]) @ R.T))
    return out


def _score(
    tpl_tree: cKDTree, scan: torch.Tensor, R: torch.Tensor, s: float, t: torch.Tensor, cap: float
) -> float:
    q = (scan - t) @ R / s
    d, _ = tpl_tree.query(q.numpy())
    return float(torch.from_numpy(d).clamp(max=cap).mean()) * s


def _umeyama(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Least-squares similarity ``b ≈ s a Rᵀ + t`` of paired (K, 3) points (Umeyama 1991)."""
    ma, mb = a.mean(0), b.mean(0)
    ac, bc = a - ma, b - mb
    u, sv, vt = np.linalg.svd(bc.T @ ac)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    R = (u * d) @ vt
    s = float((sv * d).sum() / max((ac * ac).sum(), 1e-300))
    return R, s, mb - s * ma @ R.T


def _icp(
    tpl_tree: cKDTree,
    tpl: torch.Tensor,
    scan: torch.Tensor,
    R: torch.Tensor,
    s: float,
    t: torch.Tensor,
    steps: int,
    keep: float = 0.8,
) -> tuple[torch.Tensor, float, torch.Tensor]:
    """Trimmed similarity ICP, one-sided.

    Each scan point is paired with its nearest template vertex, the worst ``1 - keep`` of the pairs
    are dropped (parts of the scan the template does not cover), and the similarity is refitted in
    closed form (Umeyama).
    """
    p, x = tpl.numpy(), scan.numpy()
    Rn, tn = R.numpy(), t.numpy()
    n_keep = max(3, int(keep * x.shape[0]))
    for _ in range(steps):
        d, idx = tpl_tree.query((x - tn) @ Rn / s)
        k = np.argpartition(d, n_keep - 1)[:n_keep]
        Rn, s, tn = _umeyama(p[idx[k]], x[k])
    return torch.from_numpy(Rn), s, torch.from_numpy(tn)


def place(
    template: Any,
    scan: Any,
    *,
    turns: int = 36,
    keep: int = 4,
    max_points: int = 200,
    final_points: int = 1000,
    iterations: int = 30,
    icp_steps: int = 10,
    final_steps: int = 40,
    w: float = 0.2,
    seed: int = 0,
) -> Placement:
    """Place a template on a scan in any pose, without landmarks (module docstring).

    Args:
        template: (V, 3) template vertices (e.g. a head in millimetres, any pose).
        scan: (N, 3) scan points in the same unit (see :func:`unit_factor`), any pose; a full
            head or a part of one (a face-only scan, a half head).
        turns: starts per normal sign, evenly spaced about the symmetry normal (2 × turns starts).
        keep: the starts refined further: the best ``2 * keep`` of the coarse search get a
            short ICP, the best ``keep`` of those a CPD and a longer ICP.
        max_points: scan points (and template points for CPD) that the starts use.
        final_points: scan points the final refinement uses.
        iterations: EM iteration cap of each refined start's CPD.
        icp_steps: ICP steps per start.
        final_steps: ICP steps per refined start.
        w: CPD's uniform outlier weight in [0, 1): the share of scan points the template need not
            explain.
        seed: seed of the subsampling.

    Returns:
        :class:`Placement` ``(R, s, t, score)`` with ``s * template @ R.T + t`` on the scan.

    Example:
        >>> R, s, t, score = place(template.vertices, scan.vertices)
        >>> placed = s * template.vertices @ R.T + t
    """
    from torchcranio.registration import cpd
    from torchcranio.registration._fit import random_subset

    tpl = _points(template, "template")
    x = _points(scan, "scan")
    counts = {"turns": (turns, 1), "keep": (keep, 1), "max_points": (max_points, 10),
              "final_points": (final_points, 10), "iterations": (iterations, 1),
              "icp_steps": (icp_steps, 0), "final_steps": (final_steps, 0)}  # fmt: skip
    for name, (value, low) in counts.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ParameterError(f"{name}: expected an integer ≥ {low}, got {value!r}")
    if not 0 <= w < 1:
        raise ParameterError(f"w: expected a weight in [0, 1), got {w}")
    g = torch.Generator().manual_seed(seed)

    def subset(p: torch.Tensor, k: int) -> torch.Tensor:
        idx = random_subset(p.shape[0], k, g)
        return p if idx is None else p[idx]

    tpl_s, x_s, x_g = subset(tpl, max_points), subset(x, max_points), subset(x, 100)
    x_f = subset(x, final_points)
    f_tpl, c_tpl, _ = symmetry_frame(subset(tpl, 2000))
    # An asymmetric or partial scan's best mirror plane may be another one: every candidate
    # plane of the scan gets its starts.
    scan_frames = _candidate_frames(subset(x, 2000), 8)
    tree = cKDTree(tpl.numpy())
    radius = _rms_radius(tpl)
    cap = _SCORE_CAP * radius
    field = _DistanceField(tpl, radius / 20, cap)

    # Every start: its best translation on a coarse grid (distance field), then a short ICP, at
    # the template's own size — the scan is in the template's unit, and a size ratio misleads
    # for part of a head.
    tried = []
    found = []
    for f_scan, c_scan, _ in scan_frames:
        found += _search(field, x_g, c_scan, f_tpl, c_tpl, _starts(f_tpl, f_scan, turns),
                         radius / 8, 1.2 * radius)  # fmt: skip
    found.sort(key=lambda c: c[0])
    for _, R0, t0 in found[: 2 * keep]:
        R, s, t = _icp(tree, tpl, x_s, R0, 1.0, t0, icp_steps)
        tried.append((_score(tree, x_s, R, s, t, cap), R, s, t))
    tried.sort(key=lambda c: c[0])
    # The best few: ICP alone, and CPD then ICP (CPD's wider basin suits whole heads; on part of
    # a head it drifts, and the ICP after it takes that back). The lowest score wins.
    best = None
    for _, R, s, t in tried[:keep]:
        sigma2 = max(_score(tree, x_s, R, s, t, float("inf")) ** 2, (0.02 * radius) ** 2)
        res = cpd.rigid(tpl_s, x_s, w=w, scale=True, max_iter=iterations, sigma2=sigma2,
                        init=(R, s, t))  # fmt: skip
        for R1, s1, t1 in ((R, s, t), (res.R.double(), float(res.s), res.t.double())):
            R1, s1, t1 = _icp(tree, tpl, x_s, R1, s1, t1, final_steps)
            score = _score(tree, x_f, R1, s1, t1, cap)
            if best is None or score < best[0]:
                best = (score, R1, s1, t1)
    _, R, s, t = best
    R, s, t = _icp(tree, tpl, x_f, R, s, t, final_steps, keep=0.9)
    return Placement(R, torch.tensor(s, dtype=torch.float64), t, _score(tree, x_f, R, s, t, cap))
