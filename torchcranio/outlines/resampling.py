"""Outlines resampled to a fixed number of corresponding points (thesis §3.1.1, subdivision).

The cranium is smooth and nearly elliptical: an ellipse is fitted to it (Fitzgibbon's direct
least-squares fit, ``cv2.fitEllipseDirect``) and rays from the ellipse centre at evenly divided
angles, starting at the nasion, are intersected with a periodic cubic spline of the outline
(``scipy.interpolate.CubicSpline``). The face carries the detail, so it is divided by arc length
between the profile landmarks instead (pogonion, labiale inferius, labiale superius, subnasale,
pronasale, nasion by default). Top and front outlines are all cranium: rays all round, starting in
the direction of pronasale (top) or vertex (front).

Every resampled outline of a view shares one :class:`ProfileLayout`: the index of each landmark,
which points came from rays, and which points the ECN alignment fits its ellipse to.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch
from scipy.interpolate import CubicSpline

from torchcranio._checks import as_tensor, check_point_set
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError
from torchcranio.outlines.extraction import VIEWS, _canonical_order

__all__ = [
    "SIDE_CHAIN",
    "ProfileLayout",
    "profile_layout",
    "fit_ellipse",
    "resample_profile",
]

# Side-view landmarks bounding the facial segments, counter-clockwise (chin upwards to nasion).
SIDE_CHAIN: tuple[str, ...] = (
    "pogonion",
    "labiale_inferius",
    "labiale_superius",
    "subnasale",
    "pronasale",
    "nasion",
)
# Mean arc lengths (mm) between consecutive SIDE_CHAIN landmarks on the synthetic template, and the
# facial share of the whole side outline: they divide the points so that spacing is even on average.
_SIDE_SEGMENTS = (26.0, 24.0, 14.5, 33.5, 41.5)
_SIDE_FACE_SHARE = 0.185
# Share of the nasion-to-pogonion ray sweep that covers the half-turn over the vault (about
# 180 of 317 degrees on the template): those rays carry the ellipse of the ECN alignment.
_SIDE_VAULT_SHARE = 0.57
# Where the ray sweep starts in top and front views, and the half-angle of the ECN ellipse's arc.
_START = {"top": ("pronasale", (0.0, 1.0), 145.0), "front": ("vertex", (0.0, 1.0), 100.0)}


@dataclass(frozen=True)
class ProfileLayout:
    """Which point of a resampled outline is what; shared by every outline of one view.

    Attributes:
        view: ``"side"``, ``"top"`` or ``"front"``.
        n_points: number of points P.
        landmarks: landmark name → point index.
        cranial: indices of the points placed by rays from the ellipse centre, in order.
        ellipse: indices of the points the ECN alignment fits its ellipse to.
        reference: index of the point that fixes the ECN rotation (nasion, or the start ray).
        chain: side view: the landmarks bounding the facial segments, counter-clockwise.
        segments: side view: number of points in each facial segment (its start landmark
            included, the next one excluded).
    """

    view: str
    n_points: int
    landmarks: dict[str, int]
    cranial: tuple[int, ...]
    ellipse: tuple[int, ...]
    reference: int = 0
    chain: tuple[str, ...] = ()
    segments: tuple[int, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready description (for model metadata)."""
        return {
            "view": self.view,
            "n_points": self.n_points,
            "landmarks": dict(self.landmarks),
            "cranial": list(self.cranial),
            "ellipse": list(self.ellipse),
            "reference": self.reference,
            "chain": list(self.chain),
            "segments": list(self.segments),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ProfileLayout:
        """Rebuild a layout from :meth:`to_dict`'s output."""
        return cls(
            view=str(d["view"]),
            n_points=int(d["n_points"]),
            landmarks={str(k): int(v) for k, v in d["landmarks"].items()},
            cranial=tuple(int(i) for i in d["cranial"]),
            ellipse=tuple(int(i) for i in d["ellipse"]),
            reference=int(d.get("reference", 0)),
            chain=tuple(str(c) for c in d.get("chain", ())),
            segments=tuple(int(s) for s in d.get("segments", ())),
        )


def profile_layout(
    view: str = "side", n_points: int = 200, chain: Sequence[str] = SIDE_CHAIN
) -> ProfileLayout:
    """The point layout of outlines resampled by :func:`resample_profile`.

    Side view: index 0 is nasion, then the cranial rays counter-clockwise (over the vault, down
    the back, under the chin), then the facial segments from pogonion up to the point before
    nasion. Top and front views: all points are rays, index 0 towards pronasale / vertex.

    Args:
        view: ``"side"``, ``"top"`` or ``"front"``.
        n_points: total number of points (side view: at least 40; others: at least 16).
        chain: side view: landmarks bounding the facial segments, from the chin up to nasion
            (nasion last). Segment sizes follow the template's arc lengths for the default chain
            and are equal otherwise.

    Returns:
        A :class:`ProfileLayout`.
    """
    if view not in VIEWS:
        raise ParameterError(f"view: expected one of {tuple(VIEWS)}, got {view!r}")
    if view != "side":
        if not isinstance(n_points, (int, np.integer)) or n_points < 16:
            raise ParameterError(f"n_points: expected an integer >= 16, got {n_points!r}")
        name, _, half = _START[view]
        angles = np.arange(n_points) * 360.0 / n_points
        offset = np.minimum(angles, 360.0 - angles)
        if view == "top":  # the nose is in the start direction: the ellipse skips it
            keep = offset > 180.0 - half
        else:
            keep = offset <= half
        return ProfileLayout(
            view=view,
            n_points=int(n_points),
            landmarks={name: 0},
            cranial=tuple(range(n_points)),
            ellipse=tuple(int(i) for i in np.flatnonzero(keep)),
        )
    chain = tuple(chain)
    if len(chain) < 2 or chain[-1] != "nasion" or len(set(chain)) != len(chain):
        raise ParameterError(
            f"chain: expected distinct landmark names ending with 'nasion', got {chain!r}"
        )
    if not isinstance(n_points, (int, np.integer)) or n_points < 40:
        raise ParameterError(
            f"n_points: expected an integer >= 40 for the side view, got {n_points!r}"
        )
    weights = np.array(_SIDE_SEGMENTS if chain == SIDE_CHAIN else [1.0] * (len(chain) - 1))
    n_face = max(int(round(n_points * _SIDE_FACE_SHARE)), 2 * len(weights))
    segments = np.maximum(np.round(weights / weights.sum() * n_face).astype(int), 2)
    segments[-1] += n_face - segments.sum()  # exact total
    n_rays = n_points - 1 - n_face
    landmarks = {"nasion": 0}
    start = 1 + n_rays
    for name, m in zip(chain[:-1], segments):
        landmarks[name] = start
        start += int(m)
    cranial = tuple(range(1, 1 + n_rays))
    vault = tuple(i for i in cranial if i <= _SIDE_VAULT_SHARE * (n_rays + 1))
    return ProfileLayout(
        view="side",
        n_points=int(n_points),
        landmarks=landmarks,
        cranial=cranial,
        ellipse=vault,
        chain=chain,
        segments=tuple(int(m) for m in segments),
    )


def fit_ellipse(points: Any) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Direct least-squares ellipse fit (Fitzgibbon et al. 1999, via ``cv2.fitEllipseDirect``).

    Args:
        points: (N, 2) float tensor, N >= 5, millimetres.

    Returns:
        (centre (2,), semi-axes (2,), angle in radians of the first axis from the x axis).

    Example:
        >>> t = torch.linspace(0, 6.28, 50)
        >>> c, ax, _ = fit_ellipse(torch.stack([3 + 40 * t.cos(), -2 + 25 * t.sin()], 1))
        >>> [round(float(v)) for v in c], sorted(round(float(a)) for a in ax)
        ([3, -2], [25, 40])
    """
    pts = check_point_set(points, "points", dims=(2,), min_points=5)
    centre, axes, angle = _fit_ellipse(pts.detach().cpu().double().numpy())
    return (
        torch.from_numpy(centre).to(pts.dtype),
        torch.from_numpy(axes).to(pts.dtype),
        angle,
    )


def _fit_ellipse(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    shift = points.mean(0)  # float32 inside OpenCV: centre the points first
    (cx, cy), (w, h), angle = cv2.fitEllipseDirect((points - shift).astype(np.float32))
    if not (np.isfinite([cx, cy, w, h]).all() and w > 0 and h > 0):
        raise DegenerateInputError("fit_ellipse: the points admit no ellipse (collinear?)")
    return np.array([cx, cy]) + shift, np.array([w, h]) / 2.0, float(np.deg2rad(angle))


class _ClosedCurve:
    """A periodic cubic spline through a closed outline, densely sampled for searching.

    Arcs are walked counter-clockwise by "unwrapped" sample numbers k >= 0 (sample k mod M, one
    more curve length added per lap), so that an arc may run past the spline's start.
    """

    def __init__(self, outline: np.ndarray, density: int):
        closed = np.concatenate([outline, outline[:1]])
        chord = np.linalg.norm(np.diff(closed, axis=0), axis=1)
        closed = closed[np.concatenate([[True], chord > 1e-9])]  # repeats break the spline
        closed[-1] = closed[0]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        self.length = float(s[-1])
        self.spline = CubicSpline(s, closed, bc_type="periodic")
        self.t = np.linspace(0.0, self.length, density, endpoint=False)
        self.points = self.spline(self.t)
        ring = np.concatenate([self.points, self.points[:1]])
        self.arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ring, axis=0), axis=1))])

    def nearest(self, p: np.ndarray) -> int:
        return int(np.argmin(np.linalg.norm(self.points - p, axis=1)))

    def walk(self, i: int, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Samples from i to j counter-clockwise (both included).

        (indices, spline parameter, arc length from sample i), the last two unwrapped past the
        curve's start.
        """
        m = len(self.t)
        k = i + np.arange((j - i) % m + 1)
        lap = k // m
        idx = k % m
        return (
            idx,
            self.t[idx] + lap * self.length,
            self.arc[idx] + lap * self.arc[-1] - self.arc[i],
        )

    def rays(self, centre: np.ndarray, i: int, j: int, angles: np.ndarray) -> np.ndarray:
        """Points where rays from ``centre`` at ``angles`` first cross the curve on its arc i → j.

        Angles are in radians counter-clockwise from the direction of sample i, increasing.
        """
        idx, t, _ = self.walk(i, j)
        d = self.points[idx] - centre
        phi = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        phi = np.maximum.accumulate(phi - phi[0])  # first crossing of each angle along the arc
        hit = np.searchsorted(phi, angles, side="left").clip(1, len(idx) - 1)
        lo, hi = phi[hit - 1], phi[hit]
        frac = ((angles - lo) / np.maximum(hi - lo, 1e-15)).clip(0.0, 1.0)
        return self.spline(np.mod(t[hit - 1] + frac * (t[hit] - t[hit - 1]), self.length))

    def by_arc_length(self, i: int, j: int, m: int) -> np.ndarray:
        """``m`` points from sample i (included) towards sample j (excluded), equal arc steps."""
        _, t, a = self.walk(i, j)
        target = np.arange(m) * a[-1] / m
        return self.spline(np.mod(np.interp(target, a, t), self.length))


def _as_point2(value: Any, name: str) -> np.ndarray:
    t = as_tensor(value, f"landmarks[{name!r}]")
    if t.numel() != 2:
        raise ShapeError(f"landmarks[{name!r}]: expected a (2,) point, got shape {tuple(t.shape)}")
    return t.reshape(2).double().numpy()


def resample_profile(
    outline: Any,
    landmarks: Mapping[str, Any] | None = None,
    n_points: int = 200,
    view: str = "side",
    *,
    layout: ProfileLayout | None = None,
    density: int = 8192,
) -> torch.Tensor:
    """Resample a closed outline to ``n_points`` corresponding points (§3.1.1 subdivision).

    Side view: an ellipse is fitted to the vault (the outline above nasion); rays from its centre
    at evenly divided angles from nasion round to pogonion (over the vault, down the back, under
    the chin) are intersected with a periodic cubic spline of the outline; the face is divided
    by arc length between the landmarks of ``layout.chain``. Top and front views: an ellipse
    fitted to the cranium (robustly, so that the nose does not pull it), and rays all round at
    equal angles, starting towards pronasale (top) or vertex (front) when given, else straight
    forward (+z) or up (+y).

    Args:
        outline: (P, 2) float tensor, a closed outline in the view's coordinates, millimetres
            (as from :func:`extract_profiles`); any orientation and starting point.
        landmarks: name → (2,) point on (or near) the outline, millimetres. Side view: needs the
            names of ``layout.chain``; None → found by :func:`profile_landmarks`. Top / front:
            optional start landmark.
        n_points: number of points to return (ignored when ``layout`` is given).
        view: ``"side"``, ``"top"`` or ``"front"``.
        layout: a :class:`ProfileLayout` (from :func:`profile_layout`) to follow.
        density: spline samples used to search for intersections and arc lengths.

    Returns:
        (n_points, 2) tensor, millimetres, counter-clockwise, in the order of the layout.

    Example:
        >>> pts = resample_profile(outlines["side"])  # doctest: +SKIP
        >>> pts.shape  # doctest: +SKIP
        torch.Size([200, 2])
    """
    pts = check_point_set(outline, "outline", dims=(2,), min_points=16)[None]
    if layout is None:
        layout = profile_layout(view, n_points)
    elif layout.view != view and view != "side":
        raise ParameterError(f"layout: made for view {layout.view!r}, asked for {view!r}")
    view = layout.view
    if not isinstance(density, int) or density < 4 * layout.n_points:
        raise ParameterError(f"density: expected an integer >= 4 * n_points, got {density!r}")
    q = _canonical_order(pts[0].detach().cpu().double().numpy())
    curve = _ClosedCurve(q, density)
    if view == "side":
        if landmarks is None:
            from torchcranio.outlines.landmarks import profile_landmarks

            landmarks = profile_landmarks(torch.from_numpy(q), "side")
        missing = [n for n in layout.chain if n not in landmarks]
        if missing:
            raise ParameterError(
                f"landmarks: the side layout needs {list(layout.chain)}; missing {missing}"
            )
        out = _resample_side(curve, {n: _as_point2(landmarks[n], n) for n in layout.chain}, layout)
    else:
        start = None
        name = _START[view][0]
        if landmarks is not None and name in landmarks:
            start = _as_point2(landmarks[name], name)
        out = _resample_round(curve, q, view, start, layout)
    return torch.from_numpy(out).to(pts.dtype)


def _resample_side(
    curve: _ClosedCurve, marks: dict[str, np.ndarray], layout: ProfileLayout
) -> np.ndarray:
    at = {n: curve.nearest(p) for n, p in marks.items()}
    chain = layout.chain
    order = [at[n] for n in chain]
    # The chain must run counter-clockwise from the chin up to nasion without wrapping round.
    steps = [(b - a) % len(curve.t) for a, b in zip(order[:-1], order[1:])]
    if sum(steps) >= len(curve.t) or min(steps) == 0:
        raise DegenerateInputError(
            f"landmarks: {list(chain)} are not in counter-clockwise order along the outline (chin "
            "up to nasion); is the outline a side profile facing +z?"
        )
    nasion, chin = at["nasion"], at[chain[0]]
    # The vault: from nasion over the top until the outline first drops below nasion's height.
    arc = curve.walk(nasion, chin)[0]
    below = np.flatnonzero(curve.points[arc, 1] < curve.points[nasion, 1])
    vault = arc[: below[0]] if len(below) else arc
    if len(vault) < 10:
        raise DegenerateInputError("resample_profile: too little cranium above nasion to fit")
    centre = _fit_ellipse(curve.points[vault])[0]
    d0 = curve.points[nasion] - centre
    d1 = curve.points[chin] - centre
    sweep = (np.arctan2(d1[1], d1[0]) - np.arctan2(d0[1], d0[0])) % (2.0 * np.pi)
    n_rays = len(layout.cranial)
    angles = np.arange(1, n_rays + 1) * sweep / (n_rays + 1)
    out = np.empty((layout.n_points, 2))
    out[0] = curve.points[nasion]
    out[list(layout.cranial)] = curve.rays(centre, nasion, chin, angles)
    start = 1 + n_rays
    for k, m in enumerate(layout.segments):
        out[start : start + m] = curve.by_arc_length(order[k], order[k + 1], m)
        start += m
    return out


def _resample_round(
    curve: _ClosedCurve,
    q: np.ndarray,
    view: str,
    start: np.ndarray | None,
    layout: ProfileLayout,
) -> np.ndarray:
    # Robust ellipse: fit, drop the points far off it (the nose in the top view), fit again.
    pts = curve.points[:: max(1, len(curve.t) // 1024)]
    if view == "front":  # the cranial half: above the middle height
        pts = pts[pts[:, 1] >= 0.5 * (pts[:, 1].min() + pts[:, 1].max())]
    centre, axes, angle = _fit_ellipse(pts)
    for _ in range(2):
        c, s = np.cos(angle), np.sin(angle)
        local = (pts - centre) @ np.array([[c, -s], [s, c]])
        r = np.hypot(local[:, 0] / axes[0], local[:, 1] / axes[1])
        keep = np.abs(r - 1.0) < max(3.0 * np.median(np.abs(r - 1.0)), 0.02)
        centre, axes, angle = _fit_ellipse(pts[keep])
    direction = np.asarray(_START[view][1]) if start is None else start - centre
    phi0 = np.arctan2(direction[1], direction[0])
    d = curve.points - centre
    i0 = int(np.argmin(np.abs(np.angle(np.exp(1j * (np.arctan2(d[:, 1], d[:, 0]) - phi0))))))
    # Rays round the whole outline, from the start direction: angles relative to sample i0.
    n = layout.n_points
    offset = np.arctan2(d[i0, 1], d[i0, 0]) - phi0
    angles = (np.arange(n) * 2.0 * np.pi / n - offset) % (2.0 * np.pi)
    first = curve.rays(centre, i0, (i0 - 1) % len(curve.t), np.sort(angles))
    order = np.argsort(angles)
    out = np.empty((n, 2))
    out[order] = first
    return out
