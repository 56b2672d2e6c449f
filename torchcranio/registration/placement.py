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
3. Each start gets its best translation on a grid, coarse then finer, with the two symmetry
   planes kept together (a face-only scan sits at the template's face, not at its centre),
   scored by a tabulated distance field of the template at the template's own size. The best
   starts whose rotations differ by at least 30° are refined by a short one-sided similarity
   ICP (scan → template, trimmed): the runners-up of one pose are its neighbours on the grid of
   turns, and keeping only those once dropped the right pose of a face that a flipped pose
   outranked before refinement. When the scan's size over the template's (RMS radii) is more
   than 5 % from 1, the scan's best mirror plane is searched at that scale too, and its best
   distinct starts join the refined ones: a child's whole head searched at the adult template's
   size alone ranked its right rotations below flipped ones after the short ICP (which
   converges slowly in scale), and they were dropped. They join rather than replace: a part of
   a head reads larger or smaller than its scale. The best distinct poses of those get a
   similarity CPD
   (:func:`torchcranio.registration.cpd.rigid`, the template as the mixture and the scan as the
   data, with an outlier weight) and a longer ICP, and a longer ICP alone.
4. Every refined start is scored by the mean distance from the scan's points to the placed
   template, each distance capped at a tenth of the template's RMS radius — one-sided, so that
   template parts that the scan does not cover (the cranium of a face-only scan) cost nothing —
   and the lowest score wins. The cap is in the scan's unit for every candidate, and the scale
   is held in 0.6–1.6: a cap that shrank with the template, or a free scale, let a shrunken
   template in a corner of the scan win.
5. The winner gets a final trimmed ICP on more points, run to convergence (four times
   ``final_steps``): point-to-point ICP creeps along a shallow valley of rotation, and stopping
   it early left 2-5 % of the full heads several millimetres short of the optimum that the same
   ICP reaches from the true pose.

A surface fit is not a landmark fit: the subject's shape differs from the template's, and the
similarity that fits the surfaces best puts the landmarks a few millimetres (median about 4 mm
over the 26 landmarks) from the similarity that fits them best, whatever the ICP variant
(point-to-plane ICP, measured, lands no closer). ``benchmarks/placement.py`` reports both.

:func:`unit_factor` reads a scan's length unit from its size against the template's (both are
heads: a scan in metres is a thousand times smaller) and returns the factor to millimetres.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_finite, check_vertex_mask
from torchcranio.errors import ParameterError, ShapeError, UnitsError
from torchcranio.registration._placement_search import (
    _Cover,
    _DistanceField,
    _diverse,
    _score,
    _search,
)

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

__all__ = ["Placement", "place", "symmetry_frame", "turned_placements", "unit_factor", "UNITS"]

# Length units a scan may come in → factor to millimetres.
UNITS: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
# RMS radius of a scan over the template's, in millimetres, that reads as a head scan: a face-only
# scan of an adult is about 0.6 of a full head, a child's full head about 0.8, an adult's 1.
_SIZE_RANGE = (0.3, 2.0)
# Scan points farther from the placed template than this many template RMS radii are outliers
# for the score (holes, stray points, the parts of the scan the template does not cover).
_SCORE_CAP = 0.1
# Scales a placement may take, template to scan (both in the same unit): a one-year-old's head is
# about 0.75 of an adult template, a large adult's 1.15. Outside, ICP can shrink the template into
# a corner of the scan or blow it up around it.
_SCALE_RANGE = (0.6, 1.6)
# The coarse search also tries the scan's size ratio as the scale when it is this far from 1.
_SCALE_APART = 1.05
# Starts refined further must differ by at least this rotation (degrees).
_MIN_ANGLE = 30.0


class Placement(NamedTuple):
    """A similarity from the template to the scan: ``placed = s * template @ R.T + t``.

    Attributes:
        R: (3, 3) rotation (det +1). s: () scale. t: (3,) translation, scan units.
        score: robust mean distance from the scan's points to the placed template, scan units
            (each distance capped at a tenth of the template's RMS radius, in scan units);
            lower is better.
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


def _rim(rim: Any, n: int) -> np.ndarray | None:
    """The optional (n,) bool rim mask as numpy; None when not given or empty."""
    if rim is None:
        return None
    out = check_vertex_mask(rim, n, "rim").numpy()
    return out if out.any() else None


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
    p: np.ndarray, tree: cKDTree, normal: np.ndarray, iters: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """Refine a mirror plane by ICP.

    Reflect, pair each point with the nearest point to its mirror image, fit the plane of those
    pairs in closed form (as in :mod:`torchcranio.symmetry.plane`, eq. 5.25). Returns (normal,
    centre, median residual). In numpy: many tiny steps, which torch's thread pool slows down.
    """
    n = normal / np.linalg.norm(normal)
    c = p.mean(0)
    for step in range(iters + 1):
        mirrored = p - 2.0 * ((p - c) @ n)[:, None] * n
        dist, idx = tree.query(mirrored)
        if step == iters:
            break
        keep = dist <= 2.5 * np.median(dist) + 1e-12
        a, b = p[keep], p[idx[keep]]
        mid, diff = (a + b) / 2, a - b
        mid_c = mid - mid.mean(0)
        new = np.linalg.eigh(4 * mid_c.T @ mid_c - diff.T @ diff)[1][:, 0]
        n = new if float(new @ n) >= 0 else -new
        c = mid.mean(0)
    return n, c, float(np.median(dist))


def _candidate_frames(
    points: torch.Tensor, iters: int
) -> list[tuple[torch.Tensor, torch.Tensor, float]]:
    """Give the three best distinct mirror planes as frames, best mirror first.

    A symmetric shape's mirror normal is one of its principal axes, but when two axes have
    nearly equal spread (a face-only scan can be as tall as it is wide) the computed axes mix
    and the normal lies between them. So the candidate normals are the three principal axes and
    the six diagonals between pairs of them, each refined by mirror ICP; the three refined
    normals with the lowest residuals that differ by more than 15° are kept. Returns
    ``(F, centre, residual)`` per plane, sorted by residual.
    """
    p = points.numpy()
    centred = p - p.mean(0)
    axes = np.linalg.eigh(centred.T @ centred)[1]  # ascending spread
    from scipy.spatial import cKDTree  # on first use: scipy.spatial is slow to import

    tree = cKDTree(p)
    starts = [axes[:, k] for k in range(3)]
    for i, j in ((0, 1), (0, 2), (1, 2)):
        starts += [(axes[:, i] + sign * axes[:, j]) / math.sqrt(2) for sign in (1.0, -1.0)]
    planes = sorted((_mirror_plane(p, tree, n0, iters) for n0 in starts), key=lambda f: f[2])
    out: list[tuple[torch.Tensor, torch.Tensor, float]] = []
    for n, c, res in planes:
        if any(abs(float(n @ f[:, 0].numpy())) > math.cos(math.radians(15)) for f, _, _ in out):
            continue
        inplane = centred - (centred @ n)[:, None] * n
        a2 = np.linalg.eigh(inplane.T @ inplane)[1][:, -1]
        a2 = a2 - (a2 @ n) * n
        a2 = a2 / np.linalg.norm(a2)
        frame = np.stack([n, a2, np.cross(n, a2)], axis=1)
        out.append((torch.from_numpy(frame), torch.from_numpy(c), res))
        if len(out) == 3:
            break
    return out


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
    """Give the rotations taking the template's symmetry normal to ± the scan's.

    ``turns`` angles about the normal each: ``F_scan · flip · Rx(θ) · F_tplᵀ``.
    """
    flip = torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=torch.float64))  # x → −x, det +1
    out = []
    for f in (torch.eye(3, dtype=torch.float64), flip):
        for k in range(turns):
            out.append(f_scan @ f @ _about_x(2 * math.pi * k / turns) @ f_tpl.T)
    return out


def _size_ratio(scan: torch.Tensor, radius: float) -> float | None:
    """The scan's size over the template's, the coarse search's second scale; None near 1.

    The ratio of RMS radii (held in :data:`_SCALE_RANGE`) is about the scale of a whole head; a
    part of a head reads larger or smaller than its scale, so the search at scale 1 always runs
    too. None when the ratio is within :data:`_SCALE_APART` of 1.
    """
    r = min(max(_rms_radius(scan) / radius, _SCALE_RANGE[0]), _SCALE_RANGE[1])
    return None if abs(math.log(r)) < math.log(_SCALE_APART) else r


def _umeyama(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Fit the least-squares similarity ``b ≈ s a Rᵀ + t`` of paired (K, 3) points.

    Closed form (Umeyama 1991), with the scale held in :data:`_SCALE_RANGE` and the translation
    refitted for the held scale.
    """
    ma, mb = a.mean(0), b.mean(0)
    ac, bc = a - ma, b - mb
    u, sv, vt = np.linalg.svd(bc.T @ ac)
    d = np.ones(3)
    d[2] = np.sign(np.linalg.det(u @ vt)) or 1.0
    R = (u * d) @ vt
    s = float((sv * d).sum() / max((ac * ac).sum(), 1e-300))
    s = min(max(s, _SCALE_RANGE[0]), _SCALE_RANGE[1])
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
    rim: np.ndarray | None = None,
) -> tuple[torch.Tensor, float, torch.Tensor]:
    """Refine a similarity by trimmed one-sided ICP.

    Each scan point is paired with its nearest template vertex, the worst ``1 - keep`` of the
    pairs are dropped (parts of the scan the template does not cover), and the similarity is
    refitted in closed form (Umeyama). With ``rim`` ((V,) bool, the template's boundary
    vertices), a scan point nearest to a rim vertex lies beyond the template's edge and is
    dropped first: paired, the scan beyond a face patch's edge stretched the patch over it.
    """
    p, x = tpl.numpy(), scan.numpy()
    Rn, tn = R.numpy(), t.numpy()
    n_keep = max(3, int(keep * x.shape[0]))
    for _ in range(steps):
        d, idx = tpl_tree.query((x - tn) @ Rn / s)
        if rim is not None:
            d = np.where(rim[idx], np.inf, d)
        k = np.argpartition(d, n_keep - 1)[:n_keep]
        k = k[np.isfinite(d[k])]
        if k.size < 3:  # every pair on the rim: nothing to fit
            break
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
    rim: Any = None,
    cover: bool = False,
) -> Placement:
    """Place a template on a scan in any pose, without landmarks (module docstring).

    Args:
        template: (V, 3) template vertices (e.g. a head in millimetres, any pose).
        scan: (N, 3) scan points in the same unit (see :func:`unit_factor`), any pose; a full
            head or a part of one (a face-only scan, a half head).
        turns: starts per normal sign, evenly spaced about the symmetry normal (2 × turns starts).
        keep: the starts refined further: the best ``3 * keep`` distinct ones of the coarse
            search (and ``keep`` more at the scan's size ratio, see above) get a short ICP, the
            best ``keep`` of those a CPD and a longer ICP.
        max_points: scan points (and template points for CPD) that the starts use.
        final_points: scan points the final refinement uses.
        iterations: EM iteration cap of each refined start's CPD.
        icp_steps: ICP steps per start.
        final_steps: ICP steps per refined start (the winner's last ICP runs four times as many).
        w: CPD's uniform outlier weight in [0, 1): the share of scan points the template need not
            explain.
        seed: seed of the subsampling.
        rim: optional (V,) bool, the template's boundary vertices (the edge of a face patch,
            a head's neck cut). The ICP leaves out the scan points nearest to them: they lie
            beyond the template's edge, and paired they scale the template up over a scan that
            reaches further than it (a face patch placed on a face with ears and neck grew by
            3-18 % with the scan's extent; with the rim, by under 1 %).
        cover: the scan shows all of the template (a face patch on a face scan): the refined
            poses are also scored by the distance from the template to the scan, and poses slid
            apart at one rotation are refined side by side (see ``_Cover``). Off for a template
            that the scan may show only part of (a whole head on a face-only scan).

    Returns:
        :class:`Placement` ``(R, s, t, score)`` with ``s * template @ R.T + t`` on the scan
        (``score``: the scan side's mean capped distance, plus the template side's with
        ``cover``).

    Example:
        >>> R, s, t, score = place(template.vertices, scan.vertices)
        >>> placed = s * template.vertices @ R.T + t
    """
    from torchcranio.registration import cpd
    from torchcranio.registration._fit import random_subset

    tpl = _points(template, "template")
    x = _points(scan, "scan")
    rim_np = _rim(rim, tpl.shape[0])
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
    from scipy.spatial import cKDTree

    tree = cKDTree(tpl.numpy())
    radius = _rms_radius(tpl)
    cap = _SCORE_CAP * radius
    field = _DistanceField(tpl, radius / 20, cap)

    # Every start: its best translation on a coarse grid (distance field), then a short ICP, at
    # the template's own size (a size ratio misleads for part of a head). Only distinct
    # rotations go on: the best starts of one pose are its neighbours on the grid of turns, and
    # the right pose may rank below a flipped one here.
    found, slid = [], []
    for f_scan, c_scan, _ in scan_frames:
        rotations = _starts(f_tpl, f_scan, turns)
        best, next_best = _search(field, x_g, c_scan, f_tpl, c_tpl, rotations, radius / 8,
                                  1.2 * radius)  # fmt: skip
        found += best
        slid += next_best
    found.sort(key=lambda c: c[0])
    starts = _diverse(found, 3 * keep, _MIN_ANGLE)
    # Each rotation's second valley of translation joins too (its best distinct few): the
    # rotation-distinct picks above keep one translation per rotation.
    starts += _diverse(sorted(slid, key=lambda c: c[0]), keep, _MIN_ANGLE)
    # The size-ratio starts come in addition (their own best distinct ones), never in place of
    # the template-size ones: on a face scan the ratio overstates the scale, and a ratio start
    # that outranked the same rotation at size 1 once led the ICP to a worse optimum.
    ratio = _size_ratio(x, radius)
    if ratio is not None:  # the scan's best mirror plane only
        f_scan, c_scan, _ = scan_frames[0]
        more, _ = _search(field, x_g, c_scan, f_tpl, c_tpl, _starts(f_tpl, f_scan, turns),
                          radius / 8, 1.2 * radius, ratio)  # fmt: skip
        starts += _diverse(sorted(more, key=lambda c: c[0]), keep, _MIN_ANGLE)
    other = _Cover(tpl, x_f, cap, g) if cover else None

    def score(points: torch.Tensor, R: torch.Tensor, s: float, t: torch.Tensor) -> float:
        side = _score(tree, points, R, s, t, cap)
        return side if other is None else side + other(R, s, t)

    tried = []
    for _, R0, s0, t0 in starts:
        R, s, t = _icp(tree, tpl, x_s, R0, s0, t0, icp_steps, rim=rim_np)
        tried.append((score(x_s, R, s, t), R, s, t))
    tried.sort(key=lambda c: c[0])
    shift = radius / 3 if cover else None  # a slid pose keeps its chance (``_Cover``)
    # The best few distinct poses: ICP alone, and CPD then ICP (CPD's wider basin suits whole
    # heads; on part of a head it drifts, and the ICP after it takes that back), each scored on
    # the final points. The lowest score wins.
    best = None
    for _, R, s, t in _diverse(tried, keep, _MIN_ANGLE / 2, shift):
        sigma2 = max(_score(tree, x_s, R, s, t, float("inf")) ** 2, (0.02 * radius) ** 2)
        res = cpd.rigid(tpl_s, x_s, w=w, scale=True, max_iter=iterations, sigma2=sigma2,
                        init=(R, s, t))  # fmt: skip
        s_cpd = min(max(float(res.s), _SCALE_RANGE[0]), _SCALE_RANGE[1])
        for R1, s1, t1 in ((R, s, t), (res.R.double(), s_cpd, res.t.double())):
            R1, s1, t1 = _icp(tree, tpl, x_s, R1, s1, t1, final_steps, rim=rim_np)
            value = score(x_f, R1, s1, t1)
            if best is None or value < best[0]:
                best = (value, R1, s1, t1)
    _, R, s, t = best
    R, s, t = _icp(tree, tpl, x_f, R, s, t, 4 * final_steps, keep=0.9, rim=rim_np)
    return Placement(R, torch.tensor(s, dtype=torch.float64), t, score(x_f, R, s, t))


def turned_placements(
    template: Any,
    scan: Any,
    placement: tuple[torch.Tensor, Any, torch.Tensor],
    *,
    points: int = 1000,
    steps: int = 160,
    seed: int = 0,
    rim: Any = None,
) -> list[Placement]:
    """The placement turned half a turn about each axis of the template's symmetry frame.

    The poses :func:`place` can confuse with the right one keep the symmetry planes together: the
    template back to front (half a turn about its vertical axis), upside down, or both. Each is
    refined by the trimmed ICP of :func:`place`'s last step and scored as there.

    Args:
        template: (V, 3) template vertices (the part placed).
        scan: (N, 3) scan points, the template's unit.
        placement: ``(R, s, t)`` with ``s * template @ R.T + t`` on the scan.
        points: scan points the ICP and the score use.
        steps: ICP steps per turned placement.
        seed: seed of the subsampling.
        rim: optional (V,) bool, the template's boundary vertices (see :func:`place`).

    Returns:
        three :class:`Placement`, lowest score first.
    """
    from scipy.spatial import cKDTree

    from torchcranio.registration._fit import random_subset

    tpl, x = _points(template, "template"), _points(scan, "scan")
    rim_np = _rim(rim, tpl.shape[0])
    g = torch.Generator().manual_seed(seed)
    idx = random_subset(x.shape[0], points, g)
    x_f = x if idx is None else x[idx]
    idx = random_subset(tpl.shape[0], 2000, g)
    frame, _, _ = symmetry_frame(tpl if idx is None else tpl[idx])
    tree = cKDTree(tpl.numpy())
    cap = _SCORE_CAP * _rms_radius(tpl)
    R, s, t = (torch.as_tensor(a, dtype=torch.float64) for a in placement)
    c = tpl.mean(0)
    out = []
    for k in range(3):
        a = frame[:, k]
        Q = 2.0 * torch.outer(a, a) - torch.eye(3, dtype=torch.float64)  # half a turn about a
        # s * (c + (v - c) Q) Rᵀ + t: the same scale, turned about the template's centre.
        R1, s1, t1 = R @ Q, float(s), t + float(s) * (c - c @ Q) @ R.T
        R1, s1, t1 = _icp(tree, tpl, x_f, R1, s1, t1, steps, keep=0.9, rim=rim_np)
        out.append(Placement(R1, torch.tensor(s1, dtype=torch.float64), t1,
                             _score(tree, x_f, R1, s1, t1, cap)))  # fmt: skip
    return sorted(out, key=lambda p: p.score)
