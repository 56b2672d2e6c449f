"""The joint head-and-ears template of thesis §6.2.1, made automatically.

The head template's two ear regions are cut out (widened to the placed ear's footprint), the
canonical right ear mean is placed on the right hole (scale normalised to the hole's boundary
loop, then trimmed point-to-point ICP of the ear's outer boundary onto that loop), its mirror
image on the left one, and each ear's outer boundary is stitched to the hole's loop by a strip
of triangles. The hole's loop is the ring of **seam vertices** shared by the ear part (ear +
strip + ring) and the head part: eq. 6.6, ``S'_pf X'_e = S*_pf X*_h−e``. The joint mesh is
watertight where the head was, consistently wound and exactly symmetric (the left side mirrors
the right).

The strip joins two loops of very different density (at full size 319 ear boundary vertices
against a 66-vertex head ring). It is the band triangulation between them (each triangle has one
edge on a loop and its third vertex on the other) that bends least against the ear's and the
head's faces and across its own diagonals, found by dynamic programming over the two loops
(:func:`stitch_loops`). A greedy zipper, which advances whichever loop gives the shorter next
diagonal, runs out of step between such loops: at full size it folded two thirds of the strip
back over the ear (dihedral angles of 150-176° along the ear's boundary).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from torchcranio.building.ear_alignment import point_to_point_icp
from torchcranio.errors import MeshError, ParameterError

__all__ = ["JointTemplate", "joint_template", "stitch_loops", "FOOTPRINT_MARGIN"]

FOOTPRINT_MARGIN = 1.3
"""The hole is widened to the placed ear's boundary scaled by this about its centroid.

The clearance between the ear's boundary and the seam ring is what a sample's ear and head can
differ by (after the rigid alignment) before the strip folds: with 1.15, 4 of 40 fresh
full-size samples (7 055-vertex ear, 3 950-vertex head) and 19 of 40 at 3 383 / 2 528
vertices folded somewhere on the strip; with 1.3 none did, and the template's own seam band is
smoother (p95 dihedral 29° → 18° at full size); with 1.4 the long strip triangles fold again.
"""


def _mirror(x: np.ndarray) -> np.ndarray:
    return x * np.array([-1.0, 1.0, 1.0])


def _boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """Boundary loops, each following its edges' direction in ``faces``."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    directed = {(int(a), int(b)) for a, b in e}
    nxt: dict[int, int] = {}
    for a, b in directed:
        if (b, a) not in directed:
            if a in nxt:
                raise MeshError("the cut leaves a non-manifold boundary (a vertex on two loops)")
            nxt[a] = b
    loops, seen = [], set()
    for start in nxt:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = nxt[v]
        loops.append(loop)
    return loops


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()))


def _place_ear(
    ear: np.ndarray, region: np.ndarray, scale: float | None
) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) placing the ear's boundary ``ear`` on the hole's loop ``region``.

    Scale normalised (or the given ``scale``), centroids matched, then trimmed ICP.
    """
    s = _rms(region) / _rms(ear) if scale is None else scale
    moved = s * (ear - ear.mean(0)) + region.mean(0)
    R, t = point_to_point_icp(moved, region)
    # s·(x − c_e) + c_r, then R, t: as one similarity s R x + t'.
    t_total = R @ (region.mean(0) - s * ear.mean(0)) + t
    return s, R, t_total


def _turn(o: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Twice the signed area of the 2D triangles (o, p, q) (positive: counter-clockwise)."""
    return (p[..., 0] - o[..., 0]) * (q[..., 1] - o[..., 1]) - (p[..., 1] - o[..., 1]) * (
        q[..., 0] - o[..., 0]
    )


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True).clip(1e-300)


def _bend(n1: np.ndarray, n2: np.ndarray, fold: float) -> np.ndarray:
    """Bending cost of the edge between faces of unit normals n1, n2: 1 − cos θ, + ``fold``.

    ``fold`` is added where the faces fold (θ > 90°).
    """
    cos = (n1 * n2).sum(-1)
    return 1.0 - cos + fold * (cos < 0)


def _loop_start(a: np.ndarray, h: np.ndarray, pos: np.ndarray) -> int:
    """The outer vertex nearest ``a[0]`` in polar angle about the inner loop's centroid.

    Angles are measured in the inner loop's best-fit plane.
    """
    c = pos[a].mean(0)
    _, _, vt = np.linalg.svd(pos[a] - c)
    a2, h2 = (np.c_[(pos[x] - c) @ vt[0], (pos[x] - c) @ vt[1]] for x in (a, h))
    turn = np.sign(_turn(np.zeros(2), a2, np.roll(a2, -1, 0)).sum())
    angle = np.arctan2(turn * h2[:, 1], h2[:, 0]) - np.arctan2(turn * a2[0, 1], a2[0, 0])
    return int(np.argmin(np.abs(np.angle(np.exp(1j * angle)))))


def _edge_normals(loop: np.ndarray, faces: np.ndarray, fn: np.ndarray, reverse: bool) -> Any:
    """(N, 3) normal of the existing face on each edge ``loop[k] → loop[k+1]`` (or reversed)."""
    owner = {}
    for k, (x, y, z) in enumerate(faces.tolist()):
        owner[(x, y)] = owner[(y, z)] = owner[(z, x)] = k
    nxt = np.roll(loop, -1)
    pairs = zip(nxt.tolist(), loop.tolist()) if reverse else zip(loop.tolist(), nxt.tolist())
    try:
        return fn[[owner[e] for e in pairs]]
    except KeyError as err:
        raise MeshError(f"loops: the edge {err.args[0]} is on no face of `faces`") from None


def _best_band(costs: dict[str, np.ndarray], na: int, nh: int) -> tuple[float, list[int]]:
    """Cheapest monotone path of a-steps (0) and h-steps (1) from (0, 0) to (na, nh).

    ``costs["own_a"]`` (na, nh + 1) and ``costs["own_h"]`` (na + 1, nh): each triangle's own
    cost; ``costs[f"{p}{q}"]``: the bending across the diagonal between a triangle of kind p
    and the next of kind q; ``costs["close"]`` (2, 2): between the last and the first. Returns
    the cost and the steps.
    """
    inf = float("inf")
    own = (costs["own_a"], costs["own_h"])
    best: tuple[float, list[int]] = (inf, [])
    for first in (0, 1):
        total = np.full((2, na + 1, nh + 1), inf)
        came = np.zeros((2, na + 1, nh + 1), np.int8)
        total[first, 1 - first, first] = own[first][0, 0]
        # Arriving at (i, j) by an a-step (last triangle A[i-1, j]) or an h-step (H[i, j-1]).
        for i in range(na + 1):
            for j in range(nh + 1):
                if i and (i, j, first) != (1, 0, 0):
                    x0 = total[0, i - 1, j] + own[0][i - 1, j] + costs["aa"][i - 1, j]
                    x1 = total[1, i - 1, j] + own[0][i - 1, j] + costs["ha"][i - 1, j]
                    total[0, i, j], came[0, i, j] = (x0, 0) if x0 <= x1 else (x1, 1)
                if j and (i, j, first) != (0, 1, 1):
                    x0 = total[0, i, j - 1] + own[1][i, j - 1] + costs["ah"][i, j - 1]
                    x1 = total[1, i, j - 1] + own[1][i, j - 1] + costs["hh"][i, j - 1]
                    total[1, i, j], came[1, i, j] = (x0, 0) if x0 <= x1 else (x1, 1)
        for last in (0, 1):
            cost = float(total[last, na, nh] + costs["close"][last, first])
            if cost < best[0]:
                steps, i, j, d = [], na, nh, last
                while (i, j) != (0, 0):
                    steps.append(d)
                    d, i, j = int(came[d, i, j]), i - (d == 0), j - (d == 1)
                best = (cost, steps[::-1])
    return best


def stitch_loops(
    inner: Any, outer: Any, vertices: Any, faces: Any, *, length_weight: float = 0.05
) -> np.ndarray:
    """Triangulate the band between two closed vertex loops, bending it as little as possible.

    Each strip triangle has one edge on a loop and its third vertex on the other (a band
    triangulation). Among those, dynamic programming over the two loops (Fuchs, Kedem and
    Uselton 1977) finds the one of least total bending ``Σ (1 − cos θ)`` over the strip's
    edges (θ the dihedral angle: against the existing faces on the loops, and between
    neighbouring strip triangles), plus ``length_weight`` times each diagonal's length over
    the mean loop-to-loop distance; a fold (θ > 90°) costs more than any band without one.
    The band starts at the diagonal from ``inner[0]`` to the outer vertex nearest it in polar
    angle. A greedy zipper (advance whichever loop gives the shorter next diagonal) cannot
    promise this: between loops of different density and shape it runs out of step and folds
    the strip back over the inner loop.

    Args:
        inner: (Na,) vertex ids of the inner loop, following the directed edges of its faces.
        outer: (Nh,) vertex ids of the outer loop, running the same way round as ``inner``
            (its faces hold the reversed edges ``outer[k+1] → outer[k]``).
        vertices: (V, 3) vertex positions.
        faces: (F, 3) the existing faces along both loops, consistently wound.
        length_weight: weight of the diagonals' length against the bending.

    Returns:
        (Na + Nh, 3) int64 triangles ``(a_i, h_j, a_i+1)`` and ``(a_i, h_j, h_j+1)``, wound
        like ``faces``.

    Raises:
        MeshError: a loop has fewer than 3 vertices, or a loop edge is on no face.
    """
    a = np.asarray(inner, np.int64)
    h = np.asarray(outer, np.int64)
    pos = np.asarray(torch.as_tensor(vertices).double())
    f = np.asarray(torch.as_tensor(faces).long())
    if len(a) < 3 or len(h) < 3:
        raise MeshError(f"loops: expected at least 3 vertices each, got {len(a)} and {len(h)}")
    h = np.roll(h, -_loop_start(a, h, pos))
    na, nh = len(a), len(h)
    fn = _unit(np.cross(pos[f[:, 1]] - pos[f[:, 0]], pos[f[:, 2]] - pos[f[:, 0]]))
    ea, eh = _edge_normals(a, f, fn, False), _edge_normals(h, f, fn, True)
    pa, ph = pos[a[np.arange(na + 1) % na]], pos[h[np.arange(nh + 1) % nh]]
    # A[i, j] = (a_i, h_j, a_i+1), (Na, Nh + 1); H[i, j] = (a_i, h_j, h_j+1), (Na + 1, Nh).
    nA = _unit(np.cross(ph[None] - pa[:-1, None], pa[1:, None] - pa[:-1, None]))
    nH = _unit(np.cross(ph[None, :-1] - pa[:, None], ph[None, 1:] - pa[:, None]))
    dA = np.linalg.norm(pa[1:, None] - ph[None], axis=-1)
    dH = np.linalg.norm(pa[:, None] - ph[None, 1:], axis=-1)
    w = float(length_weight) / np.mean(np.r_[dA.min(1), dH.min(0)])
    # A fold costs more than the whole band's bending and length could without one: each of
    # its 2 (Na + Nh) edges bends by at most 1, and there are Na + Nh diagonals.
    fold = 1.0 + (na + nh) * (2.0 + w * max(dA.max(), dH.max()))
    never = np.full((na + 1, nh + 1), np.inf)  # transitions from states no path reaches
    costs = {"aa": never.copy(), "ha": never.copy(), "ah": never.copy(), "hh": never.copy()}
    # Bending across the diagonal (a_i, h_j) between the previous triangle and the next.
    costs["aa"][1:na] = _bend(nA[:-1], nA[1:], fold)
    costs["ha"][:na, 1:] = _bend(nH[:na], nA[:, 1:], fold)
    costs["ah"][1:, :nh] = _bend(nA[:, :nh], nH[1:], fold)
    costs["hh"][:, 1:nh] = _bend(nH[:, :-1], nH[:, 1:], fold)
    costs["own_a"] = _bend(ea[:, None], nA, fold) + w * dA
    costs["own_h"] = _bend(eh[None], nH, fold) + w * dH
    firsts, lasts = (nA[0, 0], nH[0, 0]), (nA[na - 1, nh], nH[na, nh - 1])
    costs["close"] = np.array([[_bend(x, y, fold) for y in firsts] for x in lasts])
    _, steps = _best_band(costs, na, nh)
    tris, i, j = [], 0, 0
    for step in steps:
        if step == 0:
            tris.append((a[i % na], h[j % nh], a[(i + 1) % na]))
            i += 1
        else:
            tris.append((a[i % na], h[j % nh], h[(j + 1) % nh]))
            j += 1
    return np.array(tris, np.int64)


def _cut(
    hf: np.ndarray, reg_r: np.ndarray, sym: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[int]]:
    """Cut the right region and its mirror image out of the head.

    The kept faces, the kept vertices, the old → new vertex index and the right hole's boundary
    loop.
    """
    n = len(sym)
    reg_l = np.unique(sym[reg_r])
    if np.intersect1d(reg_r, reg_l).size:
        raise ParameterError("ear_region: the right ear region overlaps its mirror image")
    cut = np.zeros(n, bool)
    cut[reg_r] = cut[reg_l] = True
    keep_faces = hf[~cut[hf].any(1)]
    kept = np.flatnonzero(~cut)
    new_index = -np.ones(n, np.int64)
    new_index[kept] = np.arange(len(kept))
    loops = _boundary_loops(keep_faces)
    near_r = np.zeros(n, bool)
    near_r[hf[np.isin(hf, reg_r).any(1)].reshape(-1)] = True
    ring_r = [lp for lp in loops if near_r[lp].mean() > 0.5]
    if len(ring_r) != 1:
        raise MeshError(f"ear_region: expected one hole loop around the cut, found {len(ring_r)}")
    return keep_faces, kept, new_index, ring_r[0]


def _footprint(hv: np.ndarray, loop: np.ndarray, margin: float) -> np.ndarray:
    """Head vertices that project inside the ear's boundary ``loop`` and lie near its plane.

    The projection is on the ear's plane; the loop is scaled by ``margin`` about its centroid.
    """
    from matplotlib.path import Path as _Path

    c = loop.mean(0)
    _, _, vt = np.linalg.svd(loop - c)
    u, w, normal = vt[0], vt[1], vt[2]
    poly = np.c_[(loop - c) @ u, (loop - c) @ w] * margin
    rel = hv - c
    depth = np.abs(rel @ normal)
    radius = np.linalg.norm(poly, axis=1).max()
    near = (depth < 0.5 * radius) & (np.linalg.norm(rel, axis=1) < 1.5 * radius)
    pts = np.c_[rel @ u, rel @ w]
    inside = _Path(poly).contains_points(pts) & near
    return np.flatnonzero(inside)


@dataclass
class JointTemplate:
    """The joint head-and-ears topology of §6.2.1.

    Attributes:
        vertices: (V, 3) joint template (head mean with both ear means placed).
        triangles: (F, 3) int64, counter-clockwise from outside.
        sym: (V,) mirror partner of every vertex.
        head_ids: (Vh,) head vertex of each of the first Vh joint vertices (the kept head part).
        ear_ids: {"right", "left"} → (Ne,) joint index of each ear-model vertex.
        seam_ids: {"right", "left"} → (R,) joint index of the seam ring (head vertices).
        part_ids: {"right", "left"} → ear part (ear then ring) joint indices.
        part_triangles: (Fp, 3) triangles of an ear part in part-local indices (right side).
        placement: {"right", "left"} → (s, R, t) the template similarity of each ear.
        ring_rest: (R, 3) the right ring in the ear model's frame (moves rigidly with the ear).
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    sym: torch.Tensor
    head_ids: torch.Tensor
    ear_ids: dict[str, torch.Tensor]
    seam_ids: dict[str, torch.Tensor]
    part_ids: dict[str, torch.Tensor]
    part_triangles: torch.Tensor
    placement: dict[str, tuple[float, np.ndarray, np.ndarray]] = field(repr=False)
    ring_rest: np.ndarray = field(repr=False)
    head_region: np.ndarray = field(repr=False)
    ear_loop: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, np.int64))


def joint_template(
    head_vertices: Any,
    head_triangles: Any,
    head_sym: Any,
    ear_region: Any,
    ear_vertices: Any,
    ear_triangles: Any,
    scale: float | None = None,
) -> JointTemplate:
    """Build the joint template of §6.2.1 automatically.

    Args:
        head_vertices: (Vh, 3) head template (mean), head frame, millimetres.
        head_triangles: (Fh, 3).
        head_sym: (Vh,) mirror partner permutation.
        ear_region: (Q,) head vertices of the **right** ear region (the left one is its mirror).
        ear_vertices: (Ne, 3) canonical right ear (ear model mean), head frame.
        ear_triangles: (Fe, 3), counter-clockwise from outside; the ear is a disc.
        scale: the ear's scale on the head (default: normalised to the region's RMS radius).

    Returns:
        :class:`JointTemplate`.
    """
    hv = np.asarray(torch.as_tensor(head_vertices).double())
    hf = np.asarray(torch.as_tensor(head_triangles).long())
    sym = np.asarray(torch.as_tensor(head_sym).long())
    reg_r = np.unique(np.asarray(torch.as_tensor(ear_region).long()))
    ev = np.asarray(torch.as_tensor(ear_vertices).double())
    ef = np.asarray(torch.as_tensor(ear_triangles).long())
    reg_l = np.unique(sym[reg_r])
    if np.intersect1d(reg_r, reg_l).size:
        raise ParameterError("ear_region: the right ear region overlaps its mirror image")
    ear_loops = _boundary_loops(ef)
    if len(ear_loops) != 1:
        raise MeshError(f"ear_triangles: expected a disc (one boundary loop), got {len(ear_loops)}")
    ear_loop = ear_loops[0]
    keep_faces, kept, new_index, ring_r = _cut(hf, reg_r, sym)
    s, R, t = _place_ear(ev[ear_loop], hv[ring_r], scale)
    placed_r = s * ev @ R.T + t
    # Widen the hole to the placed ear's footprint (plus a margin), so that the stitching
    # strip runs outwards from the ear's boundary everywhere instead of folding back.
    inside = _footprint(hv, placed_r[ear_loop], margin=FOOTPRINT_MARGIN)
    reg_r = np.union1d(reg_r, np.setdiff1d(inside, sym[inside]))
    keep_faces, kept, new_index, ring_r = _cut(hf, reg_r, sym)
    placed_l = _mirror(placed_r)
    nh, ne = len(kept), len(ev)
    pos = np.concatenate([hv[kept], placed_r, placed_l])
    # The ear loop follows its face edges (counter-clockwise around the ear seen from outside);
    # the hole loop follows the head's faces, the other way round: reversed, it runs the same
    # way as the ear's, and the strip's triangles are wound like both (stitch_loops).
    a = [nh + v for v in ear_loop]
    h = [int(new_index[v]) for v in ring_r][::-1]
    kf = new_index[keep_faces]
    ef_r = ef + nh
    strip_r = stitch_loops(a, h, pos, np.concatenate([kf, ef_r]))
    # Left side: the mirror image (reversed winding) through the vertex symmetry.
    jsym = np.empty(len(pos), np.int64)
    jsym[:nh] = new_index[sym[kept]]
    jsym[nh : nh + ne] = np.arange(ne) + nh + ne
    jsym[nh + ne :] = np.arange(ne) + nh
    ef_l = jsym[ef_r][:, [0, 2, 1]]
    strip_l = jsym[strip_r][:, [0, 2, 1]]
    faces = np.concatenate([kf, ef_r, strip_r, ef_l, strip_l])
    seam_r = np.array(h, np.int64)
    seam_l = jsym[seam_r]
    part_r = np.concatenate([np.arange(nh, nh + ne), seam_r])
    part_l = jsym[part_r]
    local = -np.ones(len(pos), np.int64)
    local[part_r] = np.arange(len(part_r))
    part_faces = np.concatenate([ef_r, strip_r])
    part_tri = local[part_faces]
    # The ring in the ear model's frame, so that it follows the ear rigidly per sample.
    ring_rest = ((pos[seam_r] - t) @ R) / s
    return JointTemplate(
        vertices=torch.from_numpy(pos),
        triangles=torch.from_numpy(faces),
        sym=torch.from_numpy(jsym),
        head_ids=torch.from_numpy(kept),
        ear_ids={
            "right": torch.arange(nh, nh + ne),
            "left": torch.arange(nh + ne, nh + 2 * ne),
        },
        seam_ids={"right": torch.from_numpy(seam_r), "left": torch.from_numpy(seam_l)},
        part_ids={"right": torch.from_numpy(part_r), "left": torch.from_numpy(part_l)},
        part_triangles=torch.from_numpy(part_tri),
        placement={"right": (s, R, t), "left": (s, R, t)},
        ring_rest=ring_rest,
        head_region=reg_r,
        ear_loop=np.array(ear_loop, np.int64),
    )
