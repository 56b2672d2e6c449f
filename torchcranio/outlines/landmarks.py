"""Profile landmarks found on a 2D outline alone, without a 3D template (thesis §3.1.2).

The disc operator of Pears and Duncan (eq. 3.2-3.3): a disc of radius r is centred on each outline
point, a quartic ``b = p(a)`` is fitted by least squares to the outline points inside it (local
frame: ``a`` along the tangent, ``b`` along the outward normal), and the operator value

    α = mean over the disc of sign(b - p(a))

is the difference between the disc's area outside and inside the fitted curve, as a fraction of the
disc (in [-1, 1]): near 0 on flat parts, positive on convexities (the nasal tip, the lips, the
chin), negative on concavities (nasion, subnasale). The thesis samples the disc densely; here the
same mean is integrated exactly across the disc's chords with Gauss-Legendre quadrature, which is
the limit of dense sampling without its sampling noise. The signal along the outline is smoothed
with a 10th-order Butterworth low-pass filter (zero phase, ``scipy.signal.sosfiltfilt``, periodic
padding for the closed outline), and its alternating extrema below the nasal tip give subnasale,
labiale superius, stomion, labiale inferius, sublabiale and pogonion; the first concavity above
the tip gives nasion and the convexity above that glabella.

The operator locates the features; each landmark is then placed either at its anthropometric
definition within the feature (Farkas 1994) in the pose-normalised frame -- the most anterior
point of a convexity, the deepest point of a concavity -- or at the extremum of α, whichever
measured closer to the synthetic population's known landmarks.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.signal import butter, find_peaks, sosfiltfilt

from torchcranio._checks import check_point_set, check_points
from torchcranio.errors import DegenerateInputError, ParameterError
from torchcranio.outlines.extraction import VIEWS, _canonical_order, _even_spacing

__all__ = ["PROFILE_LANDMARKS", "disc_operator", "smooth_signal", "profile_landmarks"]

# Names returned by :func:`profile_landmarks` for each view (the template's landmark names).
PROFILE_LANDMARKS: dict[str, tuple[str, ...]] = {
    "side": (
        "vertex",
        "opisthocranion",
        "glabella",
        "nasion",
        "pronasale",
        "subnasale",
        "labiale_superius",
        "stomion",
        "labiale_inferius",
        "sublabiale",
        "pogonion",
        "gnathion",
    ),
    "top": ("pronasale", "opisthocranion", "eurion_l", "eurion_r"),
    "front": ("vertex", "eurion_l", "eurion_r"),
}

_DEGREE = 4  # the quartic of eq. 3.2
_MIN_ALPHA = 0.02  # weakest |α| that counts as a facial feature
_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(64)


def disc_operator(points: Any, radius: float, closed: bool = True) -> torch.Tensor:
    """The disc operator α of eq. 3.3 at every point of an evenly spaced outline.

    Args:
        points: (P, 2) float tensor, millimetres, evenly spaced along a counter-clockwise outline
            (so the outward normal is the tangent turned clockwise).
        radius: disc radius r, millimetres (the scale of the features sought).
        closed: whether the outline wraps around (P-1 joins 0).

    Returns:
        (P,) tensor of α in [-1, 1]: positive at convexities, negative at concavities.

    Example:
        >>> t = torch.linspace(0, 2 * torch.pi, 401)[:-1]
        >>> circle = 50.0 * torch.stack([t.cos(), t.sin()], 1)
        >>> float(disc_operator(circle, 10.0).mean()) > 0  # a circle is convex everywhere
        True
    """
    pts, _ = check_points(points, "points", dims=(2,), min_points=8)
    if not radius > 0:
        raise ParameterError(f"radius: expected a positive length in mm, got {radius}")
    q = pts[0].detach().cpu().double().numpy()
    return torch.from_numpy(_alpha(q, float(radius), closed)).to(pts.dtype)


def _alpha(q: np.ndarray, radius: float, closed: bool) -> np.ndarray:
    n = len(q)
    step = float(np.median(np.linalg.norm(np.diff(q, axis=0), axis=1)))
    k = int(np.ceil(1.6 * radius / max(step, 1e-9)))
    idx = np.arange(n)[:, None] + np.arange(-k, k + 1)[None, :]
    valid = (idx >= 0) & (idx < n) if not closed else np.ones_like(idx, dtype=bool)
    idx = idx % n
    rel = q[idx] - q[:, None, :]  # (n, 2k+1, 2)
    kt = max(1, int(round(0.5 * radius / max(step, 1e-9))))
    ahead = np.minimum(np.arange(n) + kt, n - 1) if not closed else (np.arange(n) + kt) % n
    behind = np.maximum(np.arange(n) - kt, 0) if not closed else (np.arange(n) - kt) % n
    tangent = q[ahead] - q[behind]
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1)  # outward for counter-clockwise
    # Local disc coordinates, in units of the radius (conditions the quartic's normal equations).
    a = np.einsum("nkd,nd->nk", rel, tangent) / radius
    b = np.einsum("nkd,nd->nk", rel, normal) / radius
    w = ((a * a + b * b) <= 1.0) & valid
    powers = a[..., None] ** np.arange(_DEGREE + 1)
    ata = np.einsum("nki,nkj,nk->nij", powers, powers, w) + 1e-9 * np.eye(_DEGREE + 1)
    atb = np.einsum("nki,nk,nk->ni", powers, b, w)
    coef = np.linalg.solve(ata, atb[..., None])[..., 0]  # eq. 3.2, one quartic per disc
    # eq. 3.3 integrated over the disc's vertical chords [-s, s] at a = Gauss-Legendre nodes: the
    # chord's part above the curve minus its part below is -2 clip(p(a), -s, s).
    s = np.sqrt(1.0 - _NODES**2)
    curve = (_NODES[None, :, None] ** np.arange(_DEGREE + 1) * coef[:, None, :]).sum(-1)
    return -(2.0 / np.pi) * (np.clip(curve, -s, s) * _WEIGHTS).sum(1)


def smooth_signal(signal: np.ndarray, spacing: float, cutoff: float, closed: bool = True):
    """Zero-phase 10th-order Butterworth low-pass of a signal sampled every ``spacing`` mm.

    ``cutoff`` is the shortest wavelength kept, in millimetres. Closed outlines are padded
    periodically so that the filter has no start-up transient.
    """
    wn = min(2.0 * spacing / cutoff, 0.99)
    sos = butter(10, wn, output="sos")
    if not closed:
        return sosfiltfilt(sos, signal)
    n = len(signal)
    reps = int(np.ceil(n / 2))
    padded = np.concatenate([signal[-reps:], signal, signal[:reps]])
    return sosfiltfilt(sos, padded)[reps : reps + n]


def _extrema(signal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and kinds (+1 maximum, -1 minimum) of the local extrema of a 1D signal."""
    hi = find_peaks(signal)[0]
    lo = find_peaks(-signal)[0]
    pos = np.concatenate([hi, lo])
    kind = np.concatenate([np.ones(len(hi), int), -np.ones(len(lo), int)])
    order = np.argsort(pos)
    return pos[order], kind[order]


def _best_sequence(
    strength: np.ndarray,
    kind: np.ndarray,
    pos: np.ndarray,
    pattern: tuple[int, ...],
    gap: float,
    first_limit: float,
) -> list[int] | None:
    """Indices i_1 < ... < i_m into the extrema that match ``pattern``, by dynamic programming.

    ``kind[i_k] == pattern[k]``, positions at least ``gap`` apart and the first within
    ``first_limit``, maximising the summed ``strength``.
    """
    n, m = len(pos), len(pattern)
    best = np.full((m, n), -np.inf)
    back = np.full((m, n), -1)
    for k, want in enumerate(pattern):
        for i in range(n):
            if kind[i] != want:
                continue
            if k == 0:
                if pos[i] <= first_limit:
                    best[k, i] = strength[i]
                continue
            prev = np.flatnonzero(pos[i] - pos >= gap)
            prev = prev[np.isfinite(best[k - 1, prev])]
            if len(prev):
                j = prev[np.argmax(best[k - 1, prev])]
                best[k, i] = best[k - 1, j] + strength[i]
                back[k, i] = j
    if not np.isfinite(best[-1]).any():
        return None
    seq = [int(np.argmax(best[-1]))]
    for k in range(m - 1, 0, -1):
        seq.append(int(back[k, seq[-1]]))
    return seq[::-1]


def profile_landmarks(
    outline: Any,
    view: str = "side",
    *,
    radius: float = 10.0,
    cutoff: float = 6.0,
    spacing: float = 0.5,
    return_alpha: bool = False,
) -> dict[str, torch.Tensor] | tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
    """Landmarks of a pose-normalised craniofacial outline, found on the outline alone (§3.1.2).

    Side view: the disc operator (eq. 3.2-3.3, radius ``radius``), low-pass filtered (10th-order
    Butterworth, shortest kept wavelength ``cutoff`` mm), gives the alternating convexities and
    concavities of the facial profile. Pronasale is the most anterior point of the part that juts
    furthest forward of its neighbours 20 mm along the outline; below it the
    operator's extrema are subnasale (concave), labiale superius (convex), stomion (concave),
    labiale inferius (convex), sublabiale (concave) and pogonion (convex); above it nasion
    (concave) and glabella (convex); a dynamic programme picks the strongest such alternating run.
    Labiale superius and pogonion are then the most anterior points of their features, labiale
    inferius and glabella the extrema of α, nasion the deepest point between pronasale and
    glabella, stomion and sublabiale the deepest points between their neighbours, subnasale the
    deepest point below the pronasale-labiale superius chord, gnathion the chin point furthest
    forward-downward, vertex the highest point and opisthocranion the most posterior point
    above nasion. Top view: pronasale and opisthocranion (most anterior
    and posterior), eurion_l / eurion_r (widest points). Front view: vertex and the eurions.

    Args:
        outline: (P, 2) float tensor, a closed outline in the view's coordinates (side (z, y), top
            (x, z), front (x, y)), millimetres, as from :func:`extract_profiles`.
        view: ``"side"``, ``"top"`` or ``"front"``.
        radius: disc radius, millimetres.
        cutoff: shortest wavelength kept by the low-pass filter, millimetres.
        spacing: arc-length step at which the outline is resampled first, millimetres.
        return_alpha: also return the evenly spaced outline (M, 2) and smoothed α (M,).

    Returns:
        name → (2,) point on the outline (names of :data:`PROFILE_LANDMARKS`); with
        ``return_alpha``, ``(landmarks, points, alpha)``.

    Example:
        >>> marks = profile_landmarks(extract_profiles(v, f, lm)["side"])  # doctest: +SKIP
        >>> sorted(marks)[:3]  # doctest: +SKIP
        ['gnathion', 'glabella', 'labiale_inferius']
    """
    if view not in VIEWS:
        raise ParameterError(f"view: expected one of {tuple(VIEWS)}, got {view!r}")
    pts = check_point_set(outline, "outline", dims=(2,), min_points=16)[None]
    for name, value in (("radius", radius), ("cutoff", cutoff), ("spacing", spacing)):
        if not value > 0:
            raise ParameterError(f"{name}: expected a positive length in mm, got {value}")
    q = _even_spacing(_canonical_order(pts[0].detach().cpu().double().numpy()), spacing)
    if view == "side":
        marks, alpha = _side_landmarks(q, radius, cutoff, spacing)
    else:
        marks, alpha = _extreme_landmarks(q, view), np.zeros(len(q))
    out = {n: torch.from_numpy(q[i].copy()).to(pts.dtype) for n, i in marks.items()}
    if return_alpha:
        return (
            out,
            torch.from_numpy(np.ascontiguousarray(q)).to(pts.dtype),
            torch.from_numpy(np.ascontiguousarray(alpha)).to(pts.dtype),
        )
    return out


def _extreme_landmarks(q: np.ndarray, view: str) -> dict[str, int]:
    x, y = q[:, 0], q[:, 1]
    if view == "top":  # (x, z)
        return {
            "pronasale": int(np.argmax(y)),
            "opisthocranion": int(np.argmin(y)),
            "eurion_l": int(np.argmax(x)),
            "eurion_r": int(np.argmin(x)),
        }
    return {
        "vertex": int(np.argmax(y)),
        "eurion_l": int(np.argmax(x)),
        "eurion_r": int(np.argmin(x)),
    }


def _arc(n: int, start: int, stop: int) -> np.ndarray:
    """Indices from ``start`` to ``stop`` going forwards (counter-clockwise) round a loop."""
    return (start + np.arange((stop - start) % n + 1)) % n


def _side_features(
    q: np.ndarray, alpha: np.ndarray, spacing: float
) -> tuple[dict[str, int], float]:
    """Outline indices of the facial features at the extrema of α, and samples per adult mm."""
    n = len(q)
    z = q[:, 0]
    # Feature scale: head length over the adult template's (about 210 mm), so that children's
    # smaller faces are searched over proportionally shorter arcs.
    scale = float(np.clip((z.max() - z.min()) / 210.0, 0.4, 2.0))
    mm = scale / spacing  # path positions per (adult) millimetre
    # The nasal tip is where the outline juts furthest forward of both its neighbours 20 mm
    # along: not merely the most anterior point, which in young children is often the forehead.
    k = int(round(20.0 * mm))
    idx = np.arange(n)
    jut = z - np.maximum(z[(idx - k) % n], z[(idx + k) % n])
    front = np.flatnonzero(z > z.min() + 0.75 * (z.max() - z.min()))
    peak = int(front[np.argmax(jut[front])])
    near = _arc(n, (peak - int(round(15.0 * mm))) % n, (peak + int(round(15.0 * mm))) % n)
    tip = int(near[np.argmax(z[near])])
    # Counter-clockwise in (z, y) the face runs upwards: forwards from the tip is towards the
    # forehead, backwards towards the chin.
    below = (tip - np.arange(int(round(120.0 * mm)))) % n
    above = (tip + np.arange(int(round(90.0 * mm)))) % n
    # Below the tip: the strongest alternating run concave, convex, ... (subnasale to pogonion).
    down = ("subnasale", "labiale_superius", "stomion", "labiale_inferius", "sublabiale")
    down += ("pogonion",)
    pos, kind = _extrema(alpha[below])
    # Features are true convexities (α > 0) and concavities (α < 0), past the tip's shoulder.
    keep = (pos >= 3.0 * mm) & (kind * alpha[below][pos] > _MIN_ALPHA)
    pos, kind = pos[keep], kind[keep]
    strength = np.abs(alpha[below][pos])
    # Subnasale lies within 40 mm of the tip; consecutive features at least 2 mm apart.
    seq = _best_sequence(strength, kind, pos, (-1, 1, -1, 1, -1, 1), 2.0 * mm, 40.0 * mm)
    # Above the tip: nasion, the strongest concavity 10-60 mm up, then glabella above it.
    up_pos, up_kind = _extrema(alpha[above])
    conc = np.flatnonzero(
        (up_kind < 0)
        & (up_pos > 10.0 * mm)
        & (up_pos < 60.0 * mm)
        & (alpha[above][up_pos] < -_MIN_ALPHA)
    )
    if seq is None or len(conc) == 0:
        raise DegenerateInputError(
            "profile_landmarks: the disc operator shows no lip-and-chin pattern below the nasal "
            "tip or no nasion above it; is the outline a pose-normalised side profile (face "
            "towards +z), and is radius suited to its scale?"
        )
    feat = {name: int(below[pos[i]]) for name, i in zip(down, seq)}
    nas = conc[np.argmin(alpha[above][up_pos[conc]])]
    conv = np.flatnonzero((up_kind > 0) & (up_pos > up_pos[nas]) & (up_pos < up_pos[nas] + 40 * mm))
    feat["nasion"] = int(above[up_pos[nas]])
    glab = conv[np.argmax(alpha[above][up_pos[conv]])] if len(conv) else None
    feat["glabella"] = (
        int(above[up_pos[glab]])
        if glab is not None
        else int(above[min(up_pos[nas] + int(round(15 * mm)), len(above) - 1)])
    )

    feat["pronasale"] = tip
    return feat, mm


def _side_landmarks(
    q: np.ndarray, radius: float, cutoff: float, spacing: float
) -> tuple[dict[str, int], np.ndarray]:
    n = len(q)
    z, y = q[:, 0], q[:, 1]
    alpha = smooth_signal(_alpha(q, radius, closed=True), spacing, cutoff)
    feat, mm = _side_features(q, alpha, spacing)
    tip = feat["pronasale"]

    def most_anterior(lo: int, hi: int) -> int:
        arc = _arc(n, lo, hi)
        return int(arc[np.argmax(z[arc])])

    marks: dict[str, int] = {"pronasale": tip}
    # Each landmark is placed by the rule that measured closest to the synthetic population's
    # ground truth (tests/profiles/test_landmarks.py): the anthropometric "most anterior" or
    # "deepest" point within the feature, or the extremum of α itself.
    marks["labiale_superius"] = most_anterior(feat["stomion"], feat["subnasale"])
    marks["labiale_inferius"] = feat["labiale_inferius"]
    marks["glabella"] = feat["glabella"]
    chin_end = (feat["sublabiale"] - int(round(40.0 * mm))) % n
    marks["pogonion"] = most_anterior(chin_end, feat["sublabiale"])
    arc = _arc(n, tip, marks["glabella"])
    marks["nasion"] = int(arc[np.argmin(z[arc])])
    # Subnasale, where the columella meets the lip: deepest below the pronasale-labiale chord.
    arc = _arc(n, marks["labiale_superius"], tip)
    chord = q[tip] - q[marks["labiale_superius"]]
    outward = np.array([chord[1], -chord[0]])
    marks["subnasale"] = int(arc[np.argmin((q[arc] - q[tip]) @ outward)])
    arc = _arc(n, marks["labiale_inferius"], marks["labiale_superius"])
    marks["stomion"] = int(arc[np.argmin(z[arc])])
    arc = _arc(n, marks["pogonion"], marks["labiale_inferius"])
    marks["sublabiale"] = int(arc[np.argmin(z[arc])])
    # Gnathion: the chin point furthest forward-downward (along (0, -1, 1)) below pogonion.
    arc = _arc(n, chin_end, marks["pogonion"])
    marks["gnathion"] = int(arc[np.argmax(z[arc] - y[arc])])
    marks["vertex"] = int(np.argmax(y))
    # Opisthocranion: the most posterior point of the vault (above nasion's height).
    back = np.flatnonzero(y > y[marks["nasion"]])
    marks["opisthocranion"] = int(back[np.argmin(z[back])])
    return marks, alpha
