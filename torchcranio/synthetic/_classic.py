"""The classic procedural template head (``head_template(style="classic")``).

The library's first template, still the default: a radial graph over a warped geodesic sphere
(rays from a fixed centre meet the implicit field of :mod:`torchcranio.synthetic._field_classic`),
with simple lips, ears as plates and the neck cut along triangle edges. The ``style="detailed"``
template is built by :mod:`torchcranio.synthetic.template`.
"""

from __future__ import annotations

import numpy as np

from torchcranio.synthetic._field_classic import EAR_FRAME, head_field
from torchcranio.synthetic._names import LANDMARK_NAMES, REGION_NAMES
from torchcranio.synthetic._sphere import geodesic_sphere, mirror_pairs, symmetrise_exactly

__all__ = ["build_classic"]

# Ray-casting centre, chosen so that every ray meets the head surface once (star-shaped).
_CENTRE = np.array([0.0, -15.0, -5.0])
_NECK_CUT = -138.0  # millimetres: faces with a vertex below this height are removed
_R_MAX = 300.0


def _warp(u: np.ndarray, axis: np.ndarray, strength: float, width: float) -> np.ndarray:
    """Pull unit vectors towards ``axis`` (denser sampling there).

    The angle α to the axis becomes α (1 - s exp(-(α/w)²)), monotone for s < 1.
    """
    cos_a = np.clip(u @ axis, -1.0, 1.0)
    a = np.arccos(cos_a)
    a_new = a * (1.0 - strength * np.exp(-((a / width) ** 2)))
    tangent = u - cos_a[:, None] * axis
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.where(norm > 1e-12, tangent / np.maximum(norm, 1e-12), 0.0)
    return np.cos(a_new)[:, None] * axis + np.sin(a_new)[:, None] * tangent


def _directions(u: np.ndarray) -> np.ndarray:
    ear = EAR_FRAME["centre"] - _CENTRE
    ear = ear / np.linalg.norm(ear)
    face = np.array([0.0, -5.0, 100.0]) - _CENTRE
    face = face / np.linalg.norm(face)
    out = u.copy()
    left = u[:, 0] >= 0
    out[left] = _warp(u[left], ear, 0.6, 0.45)
    out = _warp(out, face, 0.35, 0.6)
    # Push samples away from the bottom pole, which the neck cut discards anyway.
    out = _warp(out, np.array([0.0, -1.0, 0.0]), -0.9, 0.6)
    return out


def _cast(directions: np.ndarray, step: float = 2.0, iterations: int = 30) -> np.ndarray:
    """Distance from the centre to the outermost zero of the head field along each direction."""
    radii = np.arange(_R_MAX, 0.0, -step)
    out = np.empty(len(directions))
    for start in range(0, len(directions), 2048):
        d = directions[start : start + 2048]
        f = head_field(_CENTRE + radii[None, :, None] * d[:, None, :])
        inside = f < 0
        first = np.argmax(inside, axis=1)  # first sample inside, marching inwards
        hi = radii[first] + step  # outside
        lo = radii[first]  # inside
        hi = np.where(first == 0, _R_MAX, hi)
        lo = np.where(inside.any(1), lo, 0.0)
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            fm = head_field(_CENTRE + mid[:, None] * d)
            lo = np.where(fm < 0, mid, lo)
            hi = np.where(fm < 0, hi, mid)
        out[start : start + 2048] = 0.5 * (lo + hi)
    return out


def _cut_neck(v: np.ndarray, f: np.ndarray, sym: np.ndarray):
    """Drop faces below the neck cut and the vertices they leave unused; reindex everything."""
    keep_v = v[:, 1] >= _NECK_CUT
    keep_f = keep_v[f].all(1)
    # Faces hanging on by one vertex only would make bow-tie vertices: drop them iteratively.
    for _ in range(10):
        ff = f[keep_f]
        used = np.zeros(len(v), bool)
        used[ff.ravel()] = True
        edges = np.sort(ff[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        _, inv, count = np.unique(edges, axis=0, return_inverse=True, return_counts=True)
        boundary_edges_per_face = (count[inv.reshape(-1, 3)] == 1).sum(1)
        bad = np.zeros(len(f), bool)
        bad[np.flatnonzero(keep_f)[boundary_edges_per_face >= 2]] = True
        if not bad.any():
            break
        keep_f &= ~bad
    f = f[keep_f]
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    used &= used[sym]  # keep the vertex set symmetric
    new = -np.ones(len(v), np.int64)
    new[used] = np.arange(int(used.sum()))
    return v[used], new[f], new[sym[used]], used


def _pick(v: np.ndarray, candidates: np.ndarray, score: np.ndarray) -> int:
    return int(candidates[np.argmax(score[candidates])])


def _nearest(v: np.ndarray, candidates: np.ndarray, target) -> int:
    d = np.linalg.norm(v[candidates] - np.asarray(target, float), axis=1)
    return int(candidates[np.argmin(d)])


def _landmarks(v: np.ndarray, sym: np.ndarray) -> dict[str, int]:
    idx = np.arange(len(v))
    mid = idx[sym == idx]
    left = idx[(sym != idx) & (v[:, 0] > 0)]
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    lm: dict[str, int] = {}
    lm["vertex"] = _pick(v, mid, y)
    lm["opisthocranion"] = _pick(v, mid[y[mid] > 0], -z)
    lm["pronasale"] = _pick(v, mid[(y[mid] > -40) & (y[mid] < 10)], z)
    lm["glabella"] = _pick(v, mid[(y[mid] > 28) & (y[mid] < 50)], z)
    # Nasion: the deepest midline point between glabella and the nasal tip.
    yg, yp = y[lm["glabella"]], y[lm["pronasale"]]
    lm["nasion"] = _pick(v, mid[(y[mid] < yg) & (y[mid] > yp + 15) & (z[mid] > 60)], -z)
    # Subnasale: the deepest point between the nasal tip and the upper lip.
    band = mid[(y[mid] < yp - 4) & (y[mid] > yp - 26) & (z[mid] > 60)]
    lm["subnasale"] = _pick(v, band, -z - 0.2 * (y - yp) ** 2 / 26)
    lm["labiale_superius"] = _pick(v, mid[(y[mid] < -35) & (y[mid] > -49) & (z[mid] > 60)], z)
    lm["labiale_inferius"] = _pick(v, mid[(y[mid] < -51) & (y[mid] > -66) & (z[mid] > 60)], z)
    lm["pogonion"] = _pick(v, mid[(y[mid] < -68) & (y[mid] > -95) & (z[mid] > 40)], z)
    # Gnathion: the chin point furthest along the forward-downward bisector.
    lm["gnathion"] = _pick(v, mid[(y[mid] < -70) & (z[mid] > 40)], z - y)
    ear = left[_ear_mask(v[left])]
    vault = np.setdiff1d(left[(y[left] > 20) & (y[left] < 90) & (z[left] < 60)], ear)
    lm["eurion_l"] = _pick(v, vault, x)
    lm["exocanthion_l"] = _nearest(v, left, (44.5, 16.0, 72.0))
    lm["endocanthion_l"] = _nearest(v, left, (16.5, 15.0, 80.0))
    lm["alare_l"] = _nearest(v, left, (17.0, -22.0, 92.0))
    lm["cheilion_l"] = _nearest(v, left, (27.0, -49.5, 87.0))
    f = EAR_FRAME
    up = (v - f["centre"]) @ f["up"]
    lm["superaurale_l"] = _pick(v, ear, up)
    lm["subaurale_l"] = _pick(v, ear, -up)
    lm["tragion_l"] = _nearest(v, left, f["centre"] + (-4.0) * f["up"] + (-7.0) * f["back"])
    for name in list(lm):
        if name.endswith("_l"):
            lm[name[:-2] + "_r"] = int(sym[lm[name]])
    return {name: lm[name] for name in LANDMARK_NAMES}


def _ear_mask(p: np.ndarray) -> np.ndarray:
    """Points (of the left side) in the pinna's footprint and standing off the scalp."""
    f = EAR_FRAME
    d = p - f["centre"]
    u, v = d @ f["up"], d @ f["back"]
    inside = (u / 36.0) ** 2 + ((v - 8.0) / 24.0) ** 2 < 1.0
    return inside & (p[:, 0] > 64.0)


def _regions(v: np.ndarray, sym: np.ndarray) -> dict[str, np.ndarray]:
    x, y, z = np.abs(v[:, 0]), v[:, 1], v[:, 2]
    pa = np.abs(v) * np.array([1.0, 0.0, 0.0]) + v * np.array([0.0, 1.0, 1.0])
    label = np.zeros(len(v), np.int64)  # cranium
    face = (z > 40) & (y < 42) & (y > -105) & (x < 70)
    label[face] = 1
    neck = (y < -70) & ~face
    neck |= y < -105
    label[neck] = 7
    eyes = ((x - 31.0) / 22.0) ** 2 + ((y - 15.0) / 13.0) ** 2 < 1.0
    label[eyes & (z > 50)] = 2
    nose = (x < 22) & (y < 24) & (y > -31) & (z > 78)
    label[nose] = 3
    mouth = (((x / 30.0) ** 2 + ((y + 49.0) / 14.0) ** 2) < 1.0) & (z > 70)
    label[mouth] = 4
    ear = _ear_mask(pa)
    label[ear & (v[:, 0] > 0)] = 5
    label[ear & (v[:, 0] < 0)] = 6
    # Keep the labelling mirror-consistent (left/right ears swap, the rest maps to itself).
    swap = np.array([0, 1, 2, 3, 4, 6, 5, 7])
    label[sym] = np.where(v[:, 0] >= 0, swap[label], label[sym])
    return {name: np.flatnonzero(label == k) for k, name in enumerate(REGION_NAMES)}


def build_classic(resolution: int) -> dict:
    """Vertices, triangles, mirror pairing, directions, landmarks and regions (numpy)."""
    u, f = geodesic_sphere(resolution)
    sym = mirror_pairs(u)
    d = symmetrise_exactly(_directions(u), sym)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    half = np.flatnonzero(d[:, 0] >= 0)
    r = np.empty(len(d))
    r[half] = _cast(d[half])
    r[sym[half]] = r[half]
    v = symmetrise_exactly(_CENTRE + r[:, None] * d, sym)
    v, f, sym, used = _cut_neck(v, f, sym)
    d = d[used]
    lm = _landmarks(v, sym)
    regions = _regions(v, sym)
    return {
        "vertices": v,
        "triangles": f,
        "sym": sym,
        "directions": d,
        "landmarks": lm,
        "regions": regions,
        "centre": _CENTRE.copy(),
    }
