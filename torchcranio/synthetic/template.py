"""The procedural template head: a symmetric triangle mesh with named landmarks and regions.

Two styles share the names and the guarantees below: ``"classic"`` (the default; built by
:mod:`torchcranio.synthetic._classic`) and ``"detailed"``, built here. Construction of the
detailed head (deterministic, no data files):

1. A mirror-symmetric geodesic sphere (:mod:`torchcranio.synthetic._sphere`) is zoomed
   conformally towards the face and warped towards the ears, where the surface has detail.
2. Each sphere direction ``u`` is cast as a ray from a fixed centre ``c`` and the outermost zero of
   the implicit head field (:mod:`torchcranio.synthetic._field`) along it gives the vertex
   ``c + r(u) u``. The mesh is therefore a radial graph over the sphere: a triangle's normal always
   has a positive component along its own rays, so no triangle can fold over.
3. The surface is clipped at a horizontal plane below the jaw, leaving one planar boundary loop
   at the neck.
4. The left half is computed and mirrored, so the reflection ``x → -x`` maps vertex ``i`` onto
   ``sym[i]`` exactly and self-symmetric vertices lie exactly on x = 0.

Frame (as everywhere in torchcranio): millimetres, x towards the subject's left, y up, z forward,
origin midway between the ear canals. Proportions follow adult means of the anthropometric
literature (Farkas 1994; ``../shared/data/anthropometry.md``, sexes pooled): head length
192 mm, breadth 148 mm, nasion–gnathion 113 mm, nose 51 × 34 mm, biocular width 90 mm, mouth
width 52 mm, ear length 62 mm, head circumference 561 mm (at resolution 30).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from torchcranio.errors import ParameterError
from torchcranio.structures import Mesh
from torchcranio.synthetic._classic import _pick, _warp, build_classic
from torchcranio.synthetic._field import (
    EAR_FRAME,
    EYE,
    MOUTH,
    NOSE,
    RAY_CENTRE,
    ear_coordinates,
    ear_lift,
    head_field,
)
from torchcranio.synthetic._names import LANDMARK_NAMES, REGION_NAMES
from torchcranio.synthetic._sphere import geodesic_sphere, mirror_pairs, symmetrise_exactly

__all__ = ["HeadTemplate", "head_template", "LANDMARK_NAMES", "REGION_NAMES", "STYLES"]

# Template styles: "classic" (the first template, the default) and "detailed".
STYLES: tuple[str, ...] = ("classic", "detailed")

# Ray-casting centre, chosen so that every ray meets the head surface once (star-shaped).
_CENTRE = RAY_CENTRE
_NECK_CUT = -138.0  # millimetres: the surface is clipped at the plane y = _NECK_CUT
_NECK_AXIS_Z = -18.0  # the neck tube's axis (synthetic/_field.py) runs through z = -18 mm
_R_MAX = 300.0
_FACE_ZOOM = 1.8  # sampling density on the face against the back of the head: k² = 3.2
_FACE_AXIS_Y = -0.1  # the zoom's axis points forwards and slightly down, at the mid-face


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
        style: the template style it was built with (see :func:`head_template`).
    """

    directions: torch.Tensor | None = None
    centre: torch.Tensor | None = None
    resolution: int = 0
    style: str = "classic"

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
            style=self.style,
        )


def _zoom(u: np.ndarray, axis: np.ndarray, k: float) -> np.ndarray:
    """Zoom unit vectors u: (N, 3) conformally towards ``axis``.

    Stereographic projection from the opposite pole, scaling by 1 / k, projecting back.
    Sampling becomes k² denser at ``axis`` and k² sparser opposite it, and triangles keep their
    shape (the map is conformal).
    """
    cos_a = np.clip(u @ axis, -1.0, 1.0)
    a = np.arccos(cos_a)
    a_new = 2.0 * np.arctan(np.tan(0.5 * a) / k)
    tangent = u - cos_a[:, None] * axis
    norm = np.linalg.norm(tangent, axis=1, keepdims=True)
    tangent = np.where(norm > 1e-12, tangent / np.maximum(norm, 1e-12), 0.0)
    return np.cos(a_new)[:, None] * axis + np.sin(a_new)[:, None] * tangent


def _directions(u: np.ndarray) -> np.ndarray:
    # The face carries most of the detail: zoom the sampling towards it first.
    face = np.array([0.0, _FACE_AXIS_Y, 1.0])
    out = _zoom(u, face / np.linalg.norm(face), _FACE_ZOOM)
    ear = EAR_FRAME["centre"] - _CENTRE
    ear = ear / np.linalg.norm(ear)
    left = out[:, 0] >= 0
    out[left] = _warp(out[left], ear, 0.7, 0.4)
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


def _neck_radius(p: np.ndarray) -> np.ndarray:
    """Move points p: (N, 3) onto the head surface in the neck plane.

    Each moves along the horizontal ray from the neck axis through it (the neck is a vertical
    tube there, so this is where the surface meets the plane).
    """
    axis = np.array([0.0, _NECK_CUT, _NECK_AXIS_Z])
    h = p - axis
    h[:, 1] = 0.0
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    lo, hi = np.zeros(len(p)), np.full(len(p), 120.0)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        inside = head_field(axis + mid[:, None] * h) < 0
        lo, hi = np.where(inside, mid, lo), np.where(inside, hi, mid)
    return axis + (0.5 * (lo + hi))[:, None] * h


def _cut_neck(v: np.ndarray, f: np.ndarray, sym: np.ndarray):
    """Clip the surface at the plane y = ``_NECK_CUT``: one planar boundary loop.

    Vertices within a fraction of an edge of the plane are moved onto it (so that clipping makes
    no slivers), faces that cross it are cut along it (new vertices on the crossing edges), faces
    below it are dropped. The mirror pairing is carried to the new vertices, and a face that is
    its own mirror image is cut with a midline vertex so that the triangle set stays symmetric.

    Returns:
        (vertices, triangles, sym) of the clipped mesh.
    """
    e = np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    dy = np.abs(v[e[:, 0], 1] - v[e[:, 1], 1])
    crossing = (v[e, 1] - _NECK_CUT).prod(1) < 0
    snap = 0.3 * float(np.median(dy[crossing]))
    v = v.copy()
    near = np.abs(v[:, 1] - _NECK_CUT) < snap
    v[near] = _neck_radius(v[near])
    s = np.sign(np.where(near, 0.0, v[:, 1] - _NECK_CUT))
    new_pts: list[np.ndarray] = []
    key: dict[tuple[int, int], int] = {}
    n0 = len(v)

    def cross(i: int, j: int) -> int:
        k = (min(i, j), max(i, j))
        if k not in key:
            t = (_NECK_CUT - v[i, 1]) / (v[j, 1] - v[i, 1])
            key[k] = n0 + len(new_pts)
            new_pts.append(v[i] + t * (v[j] - v[i]))
        return key[k]

    out: list[tuple[int, int, int]] = []
    for tri in f:
        st = s[tri]
        if (st >= 0).all():
            if (st > 0).any():
                out.append(tuple(tri))
            continue
        if (st <= 0).all():
            continue
        up = int((st > 0).sum())
        # Rotate so that the lone vertex (above when one is above, below when two are) is first.
        r = int(np.flatnonzero(st > 0)[0]) if up == 1 else int(np.flatnonzero(st < 0)[0])
        a, b, c = np.roll(tri, -r)
        if up == 1:
            out.append((a, b if s[b] == 0 else cross(a, b), c if s[c] == 0 else cross(a, c)))
            continue
        # Two above (b, c), one below (a): the quad b, c, p, q.
        p, q = cross(c, a), cross(b, a)
        if sym[b] == c:  # the face is its own mirror image: cut it with a midline vertex
            m = n0 + len(new_pts)
            new_pts.append(0.5 * (new_pts[p - n0] + new_pts[q - n0]))
            out += [(b, c, m), (c, p, m), (b, m, q)]
        elif np.linalg.norm(v[b] - new_pts[p - n0]) < np.linalg.norm(v[c] - new_pts[q - n0]):
            out += [(b, c, p), (b, p, q)]
        else:
            out += [(b, c, q), (c, p, q)]
    pts = np.array(new_pts)
    pts = _neck_radius(pts)
    v = np.concatenate([v, pts])
    # Mirror partners of the new vertices: the crossing of the mirrored edge.
    sym_new = np.concatenate([sym, np.arange(n0, len(v))])
    for (i, j), k in key.items():
        sym_new[k] = key[(min(sym[i], sym[j]), max(sym[i], sym[j]))]
    f = np.array(out, dtype=np.int64)
    used = np.zeros(len(v), bool)
    used[f.ravel()] = True
    new = -np.ones(len(v), np.int64)
    new[used] = np.arange(int(used.sum()))
    v, sym_new = v[used], new[sym_new[used]]
    v[:, 1] = np.where(np.abs(v[:, 1] - _NECK_CUT) < 1e-9, _NECK_CUT, v[:, 1])
    return symmetrise_exactly(v, sym_new), new[f], sym_new


def _nearest_xy(v: np.ndarray, candidates: np.ndarray, target) -> int:
    d = np.linalg.norm(v[candidates, :2] - np.asarray(target, float), axis=1)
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
    front = left[z[left] > 60.0]
    lm["exocanthion_l"] = _nearest_xy(v, front, EYE["outer"])
    lm["endocanthion_l"] = _nearest_xy(v, front, EYE["inner"])
    lm["alare_l"] = _nearest_xy(v, left[z[left] > 80.0], NOSE["alare"])
    half = MOUTH["half_width"]
    lm["cheilion_l"] = _nearest_xy(v, front, (half, MOUTH["stomion_y"] + 1.5))
    a, b = ear_coordinates(v[ear])[:2]
    pinna = ear[a * a + b * b < 1.05]
    a_all = np.zeros(len(v))
    a_all[ear] = a
    lm["superaurale_l"] = _pick(v, pinna, a_all)
    lm["subaurale_l"] = _pick(v, pinna, -a_all)
    # Tragion: the notch just above the tragus, at the front of the pinna.
    ab = np.full((len(v), 2), 9.0)
    ab[ear] = np.stack([a, b], 1)
    lm["tragion_l"] = _pick(v, ear, -np.hypot(ab[:, 0] + 0.02, ab[:, 1] + 0.98))
    for name in list(lm):
        if name.endswith("_l"):
            lm[name[:-2] + "_r"] = int(sym[lm[name]])
    return {name: lm[name] for name in LANDMARK_NAMES}


def _ear_mask(p: np.ndarray) -> np.ndarray:
    """Surface points (of the left side) inside the pinna's outline or raised by the pinna."""
    a, b, _, along = ear_coordinates(p)
    s = np.sqrt(a * a + b * b)
    raised = (ear_lift(p) > 0.5) & (s < 2.2)
    return (along > 0.0) & ((s < 1.0) | raised) & (p[:, 0] > 40.0)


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


def _build_detailed(resolution: int) -> dict:
    u, f = geodesic_sphere(resolution)
    sym = mirror_pairs(u)
    d = symmetrise_exactly(_directions(u), sym)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    half = np.flatnonzero(d[:, 0] >= 0)
    r = np.empty(len(d))
    r[half] = _cast(d[half])
    r[sym[half]] = r[half]
    v = symmetrise_exactly(_CENTRE + r[:, None] * d, sym)
    v, f, sym = _cut_neck(v, f, sym)
    d = v - _CENTRE
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return {
        "vertices": v,
        "triangles": f,
        "sym": sym,
        "directions": d,
        "landmarks": _landmarks(v, sym),
        "regions": _regions(v, sym),
        "centre": _CENTRE.copy(),
    }


@functools.lru_cache(maxsize=8)
def _build(resolution: int, style: str) -> HeadTemplate:
    parts = build_classic(resolution) if style == "classic" else _build_detailed(resolution)
    return HeadTemplate(
        vertices=torch.from_numpy(parts["vertices"]),
        triangles=torch.from_numpy(parts["triangles"]),
        landmarks=parts["landmarks"],
        regions={k: torch.from_numpy(r_) for k, r_ in parts["regions"].items()},
        sym=torch.from_numpy(parts["sym"]),
        directions=torch.from_numpy(parts["directions"]),
        centre=torch.from_numpy(parts["centre"]),
        resolution=resolution,
        style=style,
    )


def head_template(resolution: int = 30, style: str = "classic") -> HeadTemplate:
    """The procedural template head.

    Args:
        resolution: geodesic frequency n of the underlying sphere (10 n² + 2 sphere vertices,
            about 90 % of which survive the neck cut). The default, 30, gives about 8 300
            vertices (``"classic"``) or 8 900 (``"detailed"``); 12 gives about 1 300 (handy
            in tests), 48 about 21 000.
        style: ``"classic"`` (the default, unchanged so that earlier results reproduce) or
            ``"detailed"``: a face with anthropometric proportions (Farkas 1994), lips with a
            vermilion border and a closed mouth line, eyelids, a nose with alae, columella and
            closed nostrils, ears with helix, antihelix and concha, a planar neck boundary, and
            about 3× denser sampling on the face than on the back of the head. Both have the
            same landmark and region names, exact mirror symmetry and one boundary loop.

    Returns:
        A :class:`HeadTemplate` (a fresh copy: modifying it does not affect later calls).

    Raises:
        ParameterError: for a resolution outside [6, 80] or an unknown style.

    Example:
        >>> t = head_template()
        >>> t.vertices.shape[1], bool((t.vertices[t.sym, 0] == -t.vertices[:, 0]).all())
        (3, True)
        >>> head_template(12, style="detailed").style
        'detailed'
    """
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise ParameterError(f"resolution: expected an integer, got {resolution!r}")
    if not 6 <= int(resolution) <= 80:
        raise ParameterError(f"resolution: expected an integer in [6, 80], got {resolution}")
    if style not in STYLES:
        raise ParameterError(f"style: expected one of {STYLES}, got {style!r}")
    return _build(int(resolution), style).copy()
