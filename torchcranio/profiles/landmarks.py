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

The operator locates the features; each landmark is then placed at its anthropometric definition
within the feature (Farkas 1994) in the pose-normalised frame: the most anterior point for the
convex ones, the deepest point for the concave ones.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.signal import butter, find_peaks, sosfiltfilt

from torchcranio._checks import check_points
from torchcranio.errors import DegenerateInputError, ParameterError
from torchcranio.profiles.extraction import VIEWS, _canonical_order, _even_spacing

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


def _strongest(alpha: np.ndarray, path: np.ndarray, kind: int, lo: int, hi: int) -> int | None:
    """Position along ``path`` of the strongest local extremum of ``kind`` (+1 max, -1 min) of
    ``alpha`` within path positions [lo, hi); None when there is none."""
    sig = kind * alpha[path[lo:hi]]
    peaks = find_peaks(sig)[0]
    if len(peaks) == 0:
        return None
    return lo + int(peaks[np.argmax(sig[peaks])])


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
    concavities of the facial profile. Pronasale is the most anterior point; below it the
    operator's extrema are subnasale (concave), labiale superius (convex), stomion (concave),
    labiale inferius (convex), sublabiale (concave) and pogonion (convex); above it nasion
    (concave) and glabella (convex). Each convex landmark is then the most anterior point of its
    feature and nasion the deepest point between glabella and pronasale; gnathion is the chin
    point furthest forward-downward below pogonion, vertex the highest point and opisthocranion
    the point of the vault furthest from glabella; subnasale the deepest point below the
    pronasale-labiale superius chord. Top view: pronasale and opisthocranion (most anterior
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
    pts, batched = check_points(outline, "outline", dims=(2,), min_points=16)
    if batched:
        raise ParameterError("outline: expected one (P, 2) outline, got a batch")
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


def _side_landmarks(
    q: np.ndarray, radius: float, cutoff: float, spacing: float
) -> tuple[dict[str, int], np.ndarray]:
    n = len(q)
    z, y = q[:, 0], q[:, 1]
    alpha = smooth_signal(_alpha(q, radius, closed=True), spacing, cutoff)
    tip = int(np.argmax(z))
    mm = 1.0 / spacing  # path positions per millimetre
    # Counter-clockwise in (z, y) the face runs upwards: forwards from the tip is towards the
    # forehead, backwards towards the chin.
    reach = int(round(160.0 * mm))
    paths = {-1: (tip - np.arange(reach)) % n, 1: (tip + np.arange(reach)) % n}
    # Each feature is the strongest extremum of its kind in a window (mm) past the previous one.
    plan = (
        ("subnasale", -1, -1, 5.0, 35.0),
        ("labiale_superius", -1, 1, 2.0, 25.0),
        ("stomion", -1, -1, 2.0, 20.0),
        ("labiale_inferius", -1, 1, 2.0, 20.0),
        ("sublabiale", -1, -1, 2.0, 25.0),
        ("pogonion", -1, 1, 2.0, 35.0),
        ("nasion", 1, -1, 15.0, 60.0),
        ("glabella", 1, 1, 3.0, 35.0),
    )
    feat: dict[str, int] = {}
    last = {-1: 0, 1: 0}
    for name, way, kind, gap, length in plan:
        lo = last[way] + int(round(gap * mm))
        pos = _strongest(alpha, paths[way], kind, lo, lo + int(round(length * mm)))
        if pos is None:
            raise DegenerateInputError(
                f"profile_landmarks: no {'convexity' if kind > 0 else 'concavity'} for {name} "
                "on the outline; is it a pose-normalised side profile (face towards +z), with "
                "radius suited to its scale?"
            )
        feat[name] = int(paths[way][pos])
        last[way] = pos

    def most_anterior(lo: int, hi: int) -> int:
        arc = _arc(n, lo, hi)
        return int(arc[np.argmax(z[arc])])

    marks: dict[str, int] = {"pronasale": tip}
    # Convex features: the most anterior point between the neighbouring concavities.
    marks["labiale_superius"] = most_anterior(feat["stomion"], feat["subnasale"])
    marks["labiale_inferius"] = most_anterior(feat["sublabiale"], feat["stomion"])
    chin_end = (feat["sublabiale"] - int(round(40.0 / spacing))) % n
    marks["pogonion"] = most_anterior(chin_end, feat["sublabiale"])
    brow = (feat["glabella"] + (feat["glabella"] - feat["nasion"]) % n) % n  # as far again
    marks["glabella"] = most_anterior(feat["nasion"], brow)
    # Concave features: the deepest point between the neighbouring convexities.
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
    arc = _arc(n, chin_end, marks["pogonion"])
    marks["gnathion"] = int(arc[np.argmax(z[arc] - y[arc])])
    marks["vertex"] = int(np.argmax(y))
    # Opisthocranion: the point of the cranial vault furthest from glabella.
    back = np.flatnonzero(y > y[marks["nasion"]])
    reach = np.linalg.norm(q[back] - q[marks["glabella"]], axis=1)
    marks["opisthocranion"] = int(back[np.argmax(reach)])
    return marks, alpha
