"""The parametric pinna of the synthetic ears: its named parameters, height field and grid.

The pinna is a height field over a fixed triangulated ellipse in normalised ear coordinates
(a: up, b: backwards, both in [-1, 1] at the outline): a helix rim, the helix root (crus), a
forked antihelix, a deep concha, a tragus, an antitragus and a lobe, rising from a skirt of
scalp. Every ear uses the same normalised grid, so vertices (and the 55 landmarks) correspond
exactly across ears. Everything here is in the local ear frame (x backwards, y up, z out of the
head, millimetres); :mod:`torchcranio.synthetic.ears` places the ears on the head.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from scipy.spatial import Delaunay

__all__ = ["EAR_LANDMARK_NAMES", "EAR_PARAMETERS", "N_DETAIL"]


def _group(name: str, n: int) -> list[str]:
    return [f"{name}_{i:02d}" for i in range(n)]


EAR_LANDMARK_NAMES: tuple[str, ...] = tuple(
    _group("helix", 20)
    + _group("lobule", 7)
    + _group("antitragus", 3)
    + _group("tragus", 4)
    + _group("crus_helicis", 4)
    + _group("antihelix", 10)
    + _group("concha", 7)
)

# Generating parameters: (name, mean, relative or absolute SD, kind).
EAR_PARAMETERS: tuple[tuple[str, float, float], ...] = (
    ("half_length_mm", 31.0, 0.07),
    ("half_breadth_mm", 17.0, 0.07),
    ("helix_mm", 4.5, 0.2),
    ("antihelix_mm", 2.8, 0.25),
    ("concha_depth_mm", 9.0, 0.15),
    ("lobe_mm", 2.0, 0.4),
    ("tragus_mm", 4.0, 0.2),
    ("tilt_deg", 15.0, 5.0),
    ("protrusion_deg", 20.0, 7.0),
)
_ABSOLUTE_SD = {"tilt_deg", "protrusion_deg"}


def _sig(t: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-t))


def _ridge(s: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-(((s - centre) / width) ** 2))


def _crus_t(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # Parameter of the nearest point on the crus segment (0.55, -0.75) → (0.10, -0.15).
    da, db = -0.45, 0.6
    return np.clip(((a - 0.55) * da + (b + 0.75) * db) / (da * da + db * db), 0.0, 1.0)


def _height(a: np.ndarray, b: np.ndarray, p: dict[str, float]) -> np.ndarray:
    """Height (mm) of the pinna above the scalp at normalised ear coordinates (a, b)."""
    s = np.sqrt(a * a + b * b)
    helix_on = _sig((a + 0.55 * np.minimum(b, 0.0) + 0.15) / 0.08) * _sig((a + 0.75) / 0.05)
    h = 1.5 + p["helix_mm"] * _ridge(s, 0.86, 0.09) * helix_on
    t = _crus_t(a, b)
    crus = np.sqrt((a - 0.55 + 0.45 * t) ** 2 + (b + 0.75 - 0.6 * t) ** 2)
    h = h + 0.55 * p["helix_mm"] * np.exp(-((crus / 0.08) ** 2))
    anti = _ridge(s, 0.56, 0.08) * _sig((b + 0.25) / 0.05) * _sig((a + 0.55) / 0.05)
    fork = np.exp(-(((a - 0.45) / 0.09) ** 2)) * _sig((b + 0.45) / 0.05) * _sig((0.4 - b) / 0.05)
    h = h + p["antihelix_mm"] * np.maximum(anti, 0.8 * fork)
    concha = ((a + 0.12) / 0.33) ** 2 + ((b + 0.2) / 0.42) ** 2
    h = h - p["concha_depth_mm"] * np.exp(-(concha**2))
    tragus = ((a + 0.18) / 0.18) ** 2 + ((b + 1.0) / 0.22) ** 2
    h = h + p["tragus_mm"] * np.exp(-tragus)
    antitragus = ((a + 0.45) / 0.12) ** 2 + ((b - 0.05) / 0.14) ** 2
    h = h + 0.5 * p["tragus_mm"] * np.exp(-antitragus)
    h = h + p["lobe_mm"] * np.clip(-(a + 0.55) / 0.35, 0.0, 1.0)
    # The pinna rises from the scalp at the outline.
    return h * _sig((1.0 - s) / 0.03)


def _landmark_ab() -> np.ndarray:
    """(55, 2) normalised (a, b) positions of the landmarks on the template."""
    pts: list[tuple[float, float]] = []
    for phi in np.linspace(-0.9, 2.3, 20):  # helix crest, front-top over the top to the back
        pts.append((0.86 * math.cos(phi), 0.86 * math.sin(phi)))
    for phi in np.linspace(2.45, 3.6, 7):  # around the lobe
        pts.append((0.93 * math.cos(phi), 0.93 * math.sin(phi)))
    for ang in np.linspace(-0.8, 0.8, 3):  # antitragus
        pts.append((-0.45 + 0.1 * math.cos(ang + math.pi), 0.05 + 0.12 * math.sin(ang + math.pi)))
    pts += [(-0.05, -0.95), (-0.15, -1.0), (-0.26, -0.98), (-0.34, -0.9)]  # tragus
    for t in (0.1, 0.35, 0.6, 0.85):  # crus helicis
        pts.append((0.55 - 0.45 * t, -0.75 + 0.6 * t))
    for phi in np.linspace(2.2, 0.3, 7):  # antihelix body
        pts.append((0.56 * math.cos(phi), 0.56 * math.sin(phi)))
    for b in (-0.4, -0.1, 0.2):  # antihelix fork (superior crus)
        pts.append((0.45, b))
    for ang in np.linspace(0.0, 2 * math.pi, 7, endpoint=False):  # concha rim
        pts.append((-0.12 + 0.3 * math.cos(ang), -0.2 + 0.38 * math.sin(ang)))
    return np.array(pts)


@functools.lru_cache(maxsize=4)
def _grid(spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Normalised (a, b) grid points inside the skirt ellipse and their Delaunay triangles."""
    half_len, half_br = 31.0, 17.0
    reach = 1.12
    # Spacing in millimetres on the template, converted to normalised units per axis.
    da, db = spacing / half_len, spacing / half_br
    aa, bb = np.meshgrid(np.arange(-reach, reach + da, da), np.arange(-reach, reach + db, db))
    ab = np.c_[aa.ravel(), bb.ravel()]
    s = np.linalg.norm(ab, axis=1)
    inner = ab[s < reach - 0.6 * min(da, db)]
    perimeter = 2 * math.pi * reach * math.sqrt((half_len**2 + half_br**2) / 2)
    ang = np.linspace(0.0, 2 * math.pi, int(perimeter / spacing), endpoint=False)
    ring = reach * np.c_[np.cos(ang), np.sin(ang)]
    ab = np.concatenate([inner, ring])
    # Triangulate in millimetres so that the triangles are well shaped.
    mm = ab * [half_len, half_br]
    tri = Delaunay(mm).simplices
    e1, e2 = mm[tri[:, 1]] - mm[tri[:, 0]], mm[tri[:, 2]] - mm[tri[:, 0]]
    # Orientation: counter-clockwise in (b, a) = (x back, y up), i.e. normals towards +z.
    cross = e1[:, 1] * e2[:, 0] - e1[:, 0] * e2[:, 1]
    tri[cross < 0] = tri[cross < 0][:, [0, 2, 1]]
    area = 0.5 * np.abs(cross)
    return ab, tri[area > 1e-6 * spacing**2].astype(np.int64)


def _params(values: dict[str, float] | None = None) -> dict[str, float]:
    p = {name: mean for name, mean, _ in EAR_PARAMETERS}
    if values:
        p.update(values)
    return p


# Smooth detail beyond the named parameters: 27 modes (x, y, z in the local frame) of products
# of cosines over the ear ellipse, SD in millimetres falling with the frequency. With them the
# population has more shape dimensions than 20 meshes can span, as real ears do.
N_DETAIL = 27
_DETAIL_SD = (1.2, 1.2, 0.8)


def _detail(ab: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(V, 3) local-frame displacement of the detail coefficients c (27,) in SD units."""
    a, b = ab[:, 0], ab[:, 1]
    basis = []
    for p in range(3):
        for q in range(3):
            f = np.cos(0.5 * math.pi * p * (a + 1.0)) * np.cos(0.5 * math.pi * q * (b + 1.0))
            basis.append(f / (1.0 + p + q))
    phi = np.stack(basis, 1)  # (V, 9)
    k = len(basis)
    return np.stack([_DETAIL_SD[d] * phi @ c[d * k : (d + 1) * k] for d in range(3)], 1)


def _ear_vertices(ab: np.ndarray, p: dict[str, float]) -> np.ndarray:
    a, b = ab[:, 0], ab[:, 1]
    h = _height(a, b, p)
    x = b * p["half_breadth_mm"]  # backwards
    y = a * p["half_length_mm"]  # up
    # Protrusion: the pinna swings out about its front attachment, behind the tragus line.
    front = -0.9 * p["half_breadth_mm"]
    lever = np.clip(x - front, 0.0, None) * _sig((1.05 - np.sqrt(a * a + b * b)) / 0.03)
    z = h + np.tan(np.deg2rad(p["protrusion_deg"] - 20.0)) * lever
    # Tilt: the long axis leans backwards by tilt_deg (rotation in the ear plane).
    t = np.deg2rad(p["tilt_deg"] - 15.0)
    xr = math.cos(t) * x + math.sin(t) * y
    yr = -math.sin(t) * x + math.cos(t) * y
    return np.c_[xr, yr, z]
