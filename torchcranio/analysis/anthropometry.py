"""Craniofacial anthropometry on meshes in correspondence (thesis §4.8.3, Fig. 4.33, eq. 4.14).

Once a scan is registered, the template's landmark vertices sit on the scan, so the classical
calliper measurements are distances between known vertices (Farkas 1994 definitions):

- cranial length: glabella – opisthocranion (g–op, the maximum cranial length of Fig. 4.33);
- cranial breadth: eurion – eurion (eu–eu); cephalic index: 100 · breadth / length;
- head circumference: the section of the mesh by the plane through g and op that contains the
  transverse (eu–eu) direction, measured as a tape measure reads it: the perimeter of the
  section's convex hull, which bridges concavities;
- upper, middle and lower facial depth: the midpoint of the two tragions to nasion, subnasale
  and gnathion (Fig. 4.33, right);
- face height: nasion – gnathion.

:func:`growth_ratio` is eq. 4.14, ``Gr = (M_e − M_s) / M_s``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_indices, check_points
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError

__all__ = [
    "MEASUREMENTS",
    "REQUIRED_LANDMARKS",
    "measurements",
    "head_circumference",
    "growth_ratio",
]

MEASUREMENTS: tuple[str, ...] = (
    "cranial_length",
    "cranial_breadth",
    "cephalic_index",
    "head_circumference",
    "upper_facial_depth",
    "middle_facial_depth",
    "lower_facial_depth",
    "face_height",
)
REQUIRED_LANDMARKS: tuple[str, ...] = (
    "glabella",
    "opisthocranion",
    "eurion_l",
    "eurion_r",
    "tragion_l",
    "tragion_r",
    "nasion",
    "subnasale",
    "gnathion",
)


def _landmark_points(landmarks: Mapping[str, Any], v: torch.Tensor) -> dict[str, torch.Tensor]:
    """Map name → (B, 3) positions; vertex indices look up ``v`` (B, N, 3)."""
    missing = [k for k in REQUIRED_LANDMARKS if k not in landmarks]
    if missing:
        raise ParameterError(
            f"landmarks: the measurements need {missing} (have {sorted(landmarks)[:12]})"
        )
    out: dict[str, torch.Tensor] = {}
    b = v.shape[0]
    for name in REQUIRED_LANDMARKS:
        value = landmarks[name]
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            idx = check_indices(int(value), v.shape[1], f"landmarks[{name!r}]")
            out[name] = v[:, int(idx)]
            continue
        p = as_tensor(value, f"landmarks[{name!r}]").to(v)
        if p.dim() == 0 and not p.is_floating_point():
            out[name] = v[:, int(p)]
            continue
        if p.shape == (3,):
            p = p.expand(b, 3)
        if p.shape != (b, 3):
            raise ShapeError(
                f"landmarks[{name!r}]: expected a vertex index, a (3,) or ({b}, 3) position, "
                f"got shape {tuple(p.shape)}"
            )
        out[name] = p
    return out


def _section_points(v: np.ndarray, f: np.ndarray, origin: np.ndarray, normal: np.ndarray):
    """Points where mesh edges cross the plane, and the connected pieces of the section."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    s = (v - origin) @ normal
    side = s >= 0.0
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.sort(e, axis=1)
    crossing = side[e[:, 0]] != side[e[:, 1]]
    edges, inverse = np.unique(e[crossing], axis=0, return_inverse=True)
    if len(edges) < 3:
        return None, None
    a, b = edges[:, 0], edges[:, 1]
    t = s[a] / (s[a] - s[b])
    pts = v[a] + t[:, None] * (v[b] - v[a])
    # A triangle crossed by the plane has exactly two crossing edges: they join in the section.
    tri_of = np.tile(np.arange(len(f)), 3)[crossing]
    inverse = inverse.reshape(-1)
    order = np.argsort(tri_of, kind="stable")
    tri_sorted, nodes = tri_of[order], inverse[order]
    pair = np.flatnonzero(tri_sorted[1:] == tri_sorted[:-1])
    graph = coo_matrix(
        (np.ones(len(pair)), (nodes[pair], nodes[pair + 1])), shape=(len(pts), len(pts))
    )
    _, labels = connected_components(graph, directed=False)
    return pts, labels


def head_circumference(
    vertices: Any, triangles: Any, glabella: Any, opisthocranion: Any, transverse: Any
) -> torch.Tensor:
    """Head circumference (mm) of one mesh: the tape-measure length of a plane section.

    The plane passes through glabella and opisthocranion and contains the transverse direction
    (made orthogonal to g–op). Of the pieces the plane cuts from the mesh, the one passing closest
    to both landmarks is the head's outline; its length as a tape reads it is the perimeter of its
    convex hull in the plane.

    Args:
        vertices: (N, 3) float tensor, millimetres.
        triangles: (F, 3) int64.
        glabella: (3,) position of the glabella, millimetres.
        opisthocranion: (3,) position of the opisthocranion, millimetres.
        transverse: (3,) the left–right direction (e.g. eurion_l − eurion_r).

    Returns:
        A scalar tensor in the vertices' dtype.
    """
    from scipy.spatial import ConvexHull

    v = as_tensor(vertices, "vertices").detach().double().cpu().numpy()
    f = as_tensor(triangles, "triangles").long().cpu().numpy()
    g = as_tensor(glabella, "glabella").detach().double().cpu().numpy().reshape(3)
    op = as_tensor(opisthocranion, "opisthocranion").detach().double().cpu().numpy().reshape(3)
    tr = as_tensor(transverse, "transverse").detach().double().cpu().numpy().reshape(3)
    axis = op - g
    length = float(np.linalg.norm(axis))
    if length <= 0:
        raise DegenerateInputError("glabella and opisthocranion coincide: no section plane")
    u = axis / length
    w = tr - (tr @ u) * u
    if float(np.linalg.norm(w)) <= 1e-9 * length:
        raise DegenerateInputError("transverse: parallel to glabella–opisthocranion")
    w /= np.linalg.norm(w)
    normal = np.cross(u, w)
    pts, labels = _section_points(v, f, g, normal)
    if pts is None:
        raise DegenerateInputError("head_circumference: the plane does not cut the mesh")
    # The outline is the piece whose points come closest to both landmarks.
    score = np.full(labels.max() + 1, np.inf)
    for lab in np.unique(labels):
        piece = pts[labels == lab]
        dg = np.linalg.norm(piece - g, axis=1).min()
        do = np.linalg.norm(piece - op, axis=1).min()
        score[lab] = max(dg, do)
    piece = pts[labels == int(np.argmin(score))]
    plane = np.stack([(piece - g) @ u, (piece - g) @ w], axis=1)
    if len(plane) < 3:
        raise DegenerateInputError("head_circumference: the section has fewer than 3 points")
    hull = ConvexHull(plane)
    ring = plane[hull.vertices]
    perimeter = float(np.linalg.norm(ring - np.roll(ring, -1, axis=0), axis=1).sum())
    out_dtype = vertices.dtype if isinstance(vertices, torch.Tensor) else torch.float64
    return torch.tensor(perimeter, dtype=out_dtype)


def measurements(
    vertices: Any,
    landmarks: Mapping[str, Any] | None = None,
    *,
    triangles: Any = None,
) -> dict[str, torch.Tensor]:
    """Classical craniofacial measurements of meshes, millimetres (thesis §4.8.3).

    Args:
        vertices: (N, 3) or (B, N, 3) float tensor, millimetres, or a Mesh (its triangles and
            landmarks are used when not given).
        landmarks: name → vertex index, or → (3,) / (B, 3) position. Needs glabella,
            opisthocranion, eurion_l/r, tragion_l/r, nasion, subnasale and gnathion.
        triangles: (F, 3) int64 triangles, for the head circumference.

    Returns:
        ``{cranial_length, cranial_breadth, cephalic_index, head_circumference,
        upper_facial_depth, middle_facial_depth, lower_facial_depth, face_height}``: scalar
        tensors, or (B,) for batched input. All in mm except the cephalic index (a percentage).

    Example:
        >>> t = torchcranio.synthetic.head_template(16)
        >>> m = measurements(t.vertices, t.landmarks, triangles=t.triangles)
        >>> float(m["cephalic_index"])  # doctest: +SKIP
        78.9
    """
    if hasattr(vertices, "vertices") and not isinstance(vertices, torch.Tensor):
        if landmarks is None:
            landmarks = getattr(vertices, "landmarks", None)
        if triangles is None:
            triangles = getattr(vertices, "triangles", None)
        vertices = vertices.vertices
    if landmarks is None:
        raise ParameterError("landmarks: required (name → vertex index or position)")
    if triangles is None:
        raise ParameterError("triangles: required for head_circumference (or pass a Mesh)")
    v, batched = check_points(vertices, "vertices", dims=(3,))
    tri = check_indices(as_tensor(triangles, "triangles").reshape(-1), v.shape[1], "triangles")
    tri = tri.reshape(-1, 3)
    p = _landmark_points(landmarks, v)

    def dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return (a - b).norm(dim=-1)

    tragion = 0.5 * (p["tragion_l"] + p["tragion_r"])
    length = dist(p["glabella"], p["opisthocranion"])
    breadth = dist(p["eurion_l"], p["eurion_r"])
    transverse = p["eurion_l"] - p["eurion_r"]
    circ = torch.stack(
        [
            head_circumference(v[i], tri, p["glabella"][i], p["opisthocranion"][i], transverse[i])
            for i in range(v.shape[0])
        ]
    ).to(v)
    out = {
        "cranial_length": length,
        "cranial_breadth": breadth,
        "cephalic_index": 100.0 * breadth / length,
        "head_circumference": circ,
        "upper_facial_depth": dist(tragion, p["nasion"]),
        "middle_facial_depth": dist(tragion, p["subnasale"]),
        "lower_facial_depth": dist(tragion, p["gnathion"]),
        "face_height": dist(p["nasion"], p["gnathion"]),
    }
    return out if batched else {k: t[0] for k, t in out.items()}


def growth_ratio(start: Any, end: Any) -> Any:
    """Growth rate of eq. 4.14, ``(M_e − M_s) / M_s``, as a fraction (0.1875 for 18.75 %).

    ``start`` and ``end`` are numbers or tensors of one shape (say (B,) measurements, mm), or
    two mappings of measurements (such as :func:`measurements` returns), giving a mapping of
    ratios for their shared keys.
    """
    if isinstance(start, Mapping) and isinstance(end, Mapping):
        return {k: growth_ratio(start[k], end[k]) for k in start if k in end}
    numbers = all(isinstance(x, (int, float)) for x in (start, end))
    s = as_tensor(start, "start").double()
    e = as_tensor(end, "end").double()
    if bool((s == 0).any()):
        raise ParameterError("start: a measurement of 0 has no growth ratio")
    ratio = (e - s) / s
    return float(ratio) if numbers else ratio
