"""The procedural template head: a symmetric triangle mesh with named landmarks and regions.

Construction (deterministic, no data files):

1. A mirror-symmetric geodesic sphere (:mod:`torchcranio.synthetic._sphere`) is warped so that
   vertices gather on the ears and the face, where the surface has detail.
2. Each sphere direction ``u`` is cast as a ray from a fixed centre ``c`` and the outermost zero of
   the implicit head field (:mod:`torchcranio.synthetic._field`) along it gives the vertex
   ``c + r(u) u``. The mesh is therefore a radial graph over the sphere: a triangle's normal always
   has a positive component along its own rays, so no triangle can fold over.
3. Faces below the neck cut are removed, leaving one boundary loop at the neck.
4. The left half is computed and mirrored, so the reflection ``x → -x`` maps vertex ``i`` onto
   ``sym[i]`` exactly and self-symmetric vertices lie exactly on x = 0.

Frame (as everywhere in torchcranio): millimetres, x towards the subject's left, y up, z forward,
origin midway between the ear canals. Proportions follow adult means of the anthropometric
literature (Farkas 1994): head length ≈ 190 mm, breadth ≈ 150 mm, nasion–gnathion ≈ 120 mm.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from torchcranio.errors import ParameterError
from torchcranio.structures import Mesh
from torchcranio.synthetic._field import EAR_FRAME, head_field
from torchcranio.synthetic._sphere import geodesic_sphere, mirror_pairs, symmetrise_exactly

__all__ = ["HeadTemplate", "head_template", "LANDMARK_NAMES", "REGION_NAMES"]

# Ray-casting centre, chosen so that every ray meets the head surface once (star-shaped).
_CENTRE = np.array([0.0, -15.0, -5.0])
_NECK_CUT = -138.0  # millimetres: faces with a vertex below this height are removed
_R_MAX = 300.0

LANDMARK_NAMES: tuple[str, ...] = (
    "exocanthion_l",
    "exocanthion_r",
    "endocanthion_l",
    "endocanthion_r",
    "nasion",
    "pronasale",
    "subnasale",
    "alare_l",
    "alare_r",
    "cheilion_l",
    "cheilion_r",
    "labiale_superius",
    "labiale_inferius",
    "pogonion",
    "gnathion",
    "glabella",
    "opisthocranion",
    "vertex",
    "eurion_l",
    "eurion_r",
    "superaurale_l",
    "superaurale_r",
    "subaurale_l",
    "subaurale_r",
    "tragion_l",
    "tragion_r",
)
REGION_NAMES: tuple[str, ...] = (
    "cranium",
    "face",
    "eyes",
    "nose",
    "mouth",
    "ear_l",
    "ear_r",
    "neck",
)


@dataclass
class HeadTemplate(Mesh):
    """The synthetic template head (a :class:`torchcranio.Mesh`).

    Attributes:
        vertices: (V, 3) float64 tensor, millimetres.
        triangles: (F, 3) int64 tensor, counter-clockwise seen from outside.
        landmarks: name → vertex index (see :data:`LANDMARK_NAMES`).
        regions: name → (R,) int64 vertex indices; the regions partition the vertices.
        sym: (V,) int64 mirror permutation: reflecting vertex i in x = 0 gives vertex sym[i].
        directions: (V, 3) float64 unit vectors, the sphere parameter of each vertex (the ray
            from :attr:`centre` on which it lies).
        centre: (3,) float64, the ray-casting centre, millimetres.
        resolution: the geodesic frequency the template was built with.
    """

    directions: torch.Tensor | None = None
    centre: torch.Tensor | None = None
    resolution: int = 0

    def symmetry_index_sets(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(left, self, right) vertex index tensors with ``sym[left] == right``."""
        try:
            from torchcranio.symmetry.topology import symmetry_index_sets
        except ImportError:  # the symmetry package may be absent in a trimmed install
            symmetry_index_sets = None
        if symmetry_index_sets is not None:
            return symmetry_index_sets(self.sym, self.vertices)
        idx = torch.arange(self.sym.numel())
        self_ = idx[self.sym == idx]
        left = idx[(self.sym != idx) & (self.vertices[:, 0] > 0)]
        return left, self_, self.sym[left]

    def region_of(self) -> torch.Tensor:
        """(V,) int64 region label of each vertex, an index into :data:`REGION_NAMES`."""
        lab = torch.full((self.n_vertices,), -1, dtype=torch.int64)
        for k, name in enumerate(REGION_NAMES):
            lab[self.regions[name]] = k
        return lab

    def copy(self) -> HeadTemplate:
        """A deep copy (the cached template must never be modified in place)."""
        return HeadTemplate(
            vertices=self.vertices.clone(),
            triangles=self.triangles.clone(),
            landmarks=dict(self.landmarks),
            regions={k: v.clone() for k, v in self.regions.items()},
            sym=self.sym.clone(),
            directions=self.directions.clone(),
            centre=self.centre.clone(),
            resolution=self.resolution,
        )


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


@functools.lru_cache(maxsize=8)
def _build(resolution: int) -> HeadTemplate:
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
    return HeadTemplate(
        vertices=torch.from_numpy(v),
        triangles=torch.from_numpy(f),
        landmarks=lm,
        regions={k: torch.from_numpy(r_) for k, r_ in regions.items()},
        sym=torch.from_numpy(sym),
        directions=torch.from_numpy(d),
        centre=torch.from_numpy(_CENTRE.copy()),
        resolution=resolution,
    )


def head_template(resolution: int = 30) -> HeadTemplate:
    """The procedural template head.

    Args:
        resolution: geodesic frequency n of the underlying sphere (10 n² + 2 sphere vertices,
            about 90 % of which survive the neck cut). The default, 30, gives about 8 300
            vertices; 12 gives about 1 300 (handy in tests), 48 about 21 000.

    Returns:
        A :class:`HeadTemplate` (a fresh copy: modifying it does not affect later calls).

    Example:
        >>> t = head_template()
        >>> t.vertices.shape[1], bool((t.vertices[t.sym, 0] == -t.vertices[:, 0]).all())
        (3, True)
    """
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise ParameterError(f"resolution: expected an integer, got {resolution!r}")
    if not 6 <= int(resolution) <= 80:
        raise ParameterError(f"resolution: expected an integer in [6, 80], got {resolution}")
    return _build(int(resolution)).copy()
