"""Merging an ear model into a head model (thesis §6.2), as one linear model.

1. **Joint template** (§6.2.1), made automatically: the head's two ear regions are cut out, the
   (canonical right) ear mean is placed on the right hole (scale normalised to the hole's
   boundary loop, then trimmed point-to-point ICP of the ear's outer boundary onto that loop),
   its mirror image on the left one, and each ear's outer boundary is stitched to the hole's
   loop by a strip of triangles. The hole's
   loop is the ring of **seam vertices** shared by the ear part (ear + strip + ring) and the
   head part: eq. 6.6, ``S'_pf X'_e = S*_pf X*_h−e``. The joint mesh is watertight where the
   head was, consistently wound and exactly symmetric (the left side mirrors the right).
2. **Per sample** (§6.2.2-6.2.3): a head sample and an ear sample. The sample's seam ring
   corresponds vertex to vertex with the template's, so the default alignment
   (``alignment="ring"``) is the closed-form similarity (Umeyama) of the template ring onto
   it, applied to the template placement, with the ear's scale normalised to the template ear;
   ``alignment="icp"`` refines that by the thesis' trimmed point-to-plane ICP of the ear onto
   the head's ear region (:func:`point_to_plane_icp`). The ring's rest position moves with
   the ear. Then one of :data:`MERGE_METHODS`; the default (``"seam"``) is seam editing,
   eq. 6.7: ``[L ; λ S_pf] X = [L X_ear ; λ S_pf X_head]`` (λ on the constraint rows)
   pulls the ear part's ring onto the head's, editing the ear within ``edit_rings`` of the seam
   (a region of interest; the ear beyond is held by constraint rows of the same λ); then
   implicit fairing (Desbrun et al. 1999),
   ``(I − λ dt L) X' = X`` on a band of rings around the seam with the rest fixed (``L`` the
   umbrella Laplacian, negative semi-definite).
3. **Linear model**: alignment and fairing are not linear in the coefficients, so the merged
   :class:`LinearModel` is the PCA of merged samples of random (head, ear) coefficient pairs;
   the number of samples doubles until fresh merged samples are reconstructed within
   ``generalisation_tol`` (0.1 mm) of the training samples. Both ears take the same ear
   coefficients (the merged model stays symmetric in its ears).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch
from scipy.spatial import cKDTree

from torchcranio.building.pca import pca
from torchcranio.errors import MeshError, ModelError, ParameterError, ShapeError
from torchcranio.geometry import (
    SparseLeastSquares,
    cotangent_laplacian,
    uniform_laplacian,
)
from torchcranio.geometry.normals import vertex_normals
from torchcranio.models.linear import LinearModel

__all__ = [
    "JointTemplate",
    "Merger",
    "MergeReport",
    "joint_template",
    "dihedral_angles",
    "point_to_plane_icp",
    "MERGE_METHODS",
    "merge_ear_model",
]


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


def _kabsch(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cp, cq = p.mean(0), q.mean(0)
    U, _, Vt = np.linalg.svd((p - cp).T @ (q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cq - R @ cp


def _point_icp(
    src: np.ndarray, dst: np.ndarray, n_iter: int = 30, trim: float = 0.9
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid (R, t) moving points ``src`` onto points ``dst``: trimmed point-to-point ICP."""
    tree = cKDTree(dst)
    R, t = np.eye(3), np.zeros(3)
    for _ in range(n_iter):
        p = src @ R.T + t
        d, j = tree.query(p)
        keep = d <= np.quantile(d, trim)
        dR, dt = _kabsch(p[keep], dst[j[keep]])
        R, t = dR @ R, dR @ t + dt
        if np.linalg.norm(dR - np.eye(3)) < 1e-10 and np.linalg.norm(dt) < 1e-10:
            break
    return R, t


def _axis_angle(w: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations exp([w]×) of (B, 3) axis-angle vectors (Rodrigues)."""
    theta = np.linalg.norm(w, axis=-1)[:, None, None]
    K = _skew(w / np.maximum(theta[..., 0], 1e-300))
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _skew(a: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices ``[a]×`` of (..., 3) vectors."""
    K = np.zeros(a.shape + (3,))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    return K - np.swapaxes(K, -1, -2)


def point_to_plane_icp(
    source: Any,
    target: Any,
    target_normals: Any,
    *,
    n_iter: int = 30,
    trim: float = 0.8,
    point_weight: float = 0.1,
    tol: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP: the rigid motion moving each source onto its target surface.

    Each iteration pairs every source point with its nearest target point, keeps the ``trim``
    fraction of pairs with the smallest distances (trimmed ICP: outliers and parts with no
    counterpart drop out), and takes the Gauss-Newton step of
    ``Σ (n_jᵀ (R p_i + t − q_j))² + μ |R p_i + t − q_j|²`` linearised in a small rotation about
    the kept points' centroid (point-to-plane, Chen & Medioni 1992; the small point-to-point
    weight μ fixes the motions a near-planar target leaves free, such as sliding along it).
    Batched over B independent problems (one k-d tree query per problem and iteration).

    Args:
        source: (B, P, 3) points to move, millimetres (start from a rough alignment).
        target: (B, Q, 3) target surface points (e.g. mesh vertices).
        target_normals: (B, Q, 3) unit normals at the target points.
        n_iter: maximum iterations.
        trim: fraction of pairs kept each iteration, in (0, 1].
        point_weight: μ ≥ 0 of the point-to-point term.
        tol: stop when every step's rotation (radians) and translation (mm) are below it.

    Returns:
        ``R`` (B, 3, 3) and ``t`` (B, 3), float64 arrays, with ``R @ p + t`` on the target.

    Raises:
        ShapeError: the point sets do not have the shapes above.
        ParameterError: ``trim`` is not in (0, 1], ``n_iter`` < 1 or μ < 0.
    """
    p0 = np.asarray(torch.as_tensor(source).double())
    q = np.asarray(torch.as_tensor(target).double())
    nq = np.asarray(torch.as_tensor(target_normals).double())
    if p0.ndim != 3 or p0.shape[-1] != 3 or q.ndim != 3 or q.shape[0] != p0.shape[0]:
        raise ShapeError(
            f"source, target: expected (B, P, 3) and (B, Q, 3), got {p0.shape} and {q.shape}"
        )
    if nq.shape != q.shape:
        raise ShapeError(f"target_normals: expected {q.shape}, got {nq.shape}")
    if not 0 < float(trim) <= 1 or int(n_iter) < 1 or not float(point_weight) >= 0:
        raise ParameterError(
            f"trim, n_iter, point_weight: expected (0, 1], >= 1, >= 0, got {trim}, {n_iter}, "
            f"{point_weight}"
        )
    b, n_pts = p0.shape[:2]
    keep = max(6, int(round(float(trim) * n_pts)))
    trees = [cKDTree(x) for x in q]
    R = np.repeat(np.eye(3)[None], b, 0)
    t = np.zeros((b, 3))
    rows = np.arange(b)[:, None]
    mu = float(point_weight)
    for _ in range(int(n_iter)):
        p = p0 @ R.transpose(0, 2, 1) + t[:, None]
        found = [tree.query(x) for tree, x in zip(trees, p)]
        d = np.stack([f[0] for f in found])
        j = np.stack([f[1] for f in found])
        order = np.argsort(d, axis=-1)[:, :keep]  # (B, keep) the closest pairs
        pk, jk = p[rows, order], j[rows, order]
        qk, nk = q[rows, jk], nq[rows, jk]
        c = pk.mean(1)
        a = pk - c[:, None]
        J = np.concatenate([np.cross(a, nk), nk], -1)  # (B, keep, 6) plane rows
        r = ((pk - qk) * nk).sum(-1)
        A = np.einsum("bki,bkj->bij", J, J)
        g = np.einsum("bki,bk->bi", J, r)
        if mu > 0:
            # Point rows: p + ω × a + τ − q, i.e. [−[a]×, I] (ω, τ).
            S = _skew(a)  # (B, keep, 3, 3)
            StS = np.einsum("bkji,bkjl->bil", S, S)
            Ssum = S.sum(1)
            A[:, :3, :3] += mu * StS
            A[:, :3, 3:] += mu * Ssum  # (−[a]×)ᵀ = [a]×
            A[:, 3:, :3] += mu * np.swapaxes(Ssum, 1, 2)
            A[:, 3:, 3:] += mu * keep * np.eye(3)
            e = pk - qk
            g[:, :3] += mu * np.einsum("bkij,bkj->bi", S, e)
            g[:, 3:] += mu * e.sum(1)
        A += 1e-12 * np.trace(A, axis1=1, axis2=2)[:, None, None] * np.eye(6)
        x = -np.linalg.solve(A, g[..., None])[..., 0]
        dR = _axis_angle(x[:, :3])
        # p ↦ dR (p − c) + c + τ composed with p ↦ R p + t.
        R = dR @ R
        t = (dR @ (t - c)[..., None])[..., 0] + c + x[:, 3:]
        if np.abs(x).max() < tol:
            break
    return R, t


def _umeyama(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Similarity (R, s, t) with ``s R p + t ≈ q`` for corresponding (n, 3) points."""
    cp, cq = p.mean(0), q.mean(0)
    U, S, Vt = np.linalg.svd((q - cq).T @ (p - cp))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float((S * np.diag(D)).sum() / ((p - cp) ** 2).sum())
    return R, s, cq - s * R @ cp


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
    R, t = _point_icp(moved, region)
    # s·(x − c_e) + c_r, then R, t: as one similarity s R x + t'.
    t_total = R @ (region.mean(0) - s * ear.mean(0)) + t
    return s, R, t_total


def _zipper(a: list[int], h: list[int], pos: np.ndarray) -> list[tuple[int, int, int]]:
    """Triangles stitching loop ``a`` to loop ``h`` (same geometric direction), greedily."""
    j0 = int(np.argmin(((pos[h] - pos[a[0]]) ** 2).sum(1)))
    h = h[j0:] + h[:j0]
    na, nh = len(a), len(h)
    i = j = 0
    tris = []
    while i < na or j < nh:
        ai, hj = a[i % na], h[j % nh]
        an, hn = a[(i + 1) % na], h[(j + 1) % nh]
        adv_a = j >= nh or (
            i < na and ((pos[an] - pos[hj]) ** 2).sum() <= ((pos[hn] - pos[ai]) ** 2).sum()
        )
        if adv_a:
            tris.append((ai, an, hj))
            i += 1
        else:
            tris.append((ai, hn, hj))
            j += 1
    return tris


def _orient(tris: list[tuple[int, int, int]], owned: set[tuple[int, int]]) -> np.ndarray:
    """Orient each strip triangle against the existing face along the boundary edge it closes.

    The closed boundary edge runs against the existing face's direction (``owned``: directed
    boundary edges of the existing faces).
    """
    out = []
    for t in tris:
        a, b, c = t
        edges = [(a, b), (b, c), (c, a)]
        if any(e in owned for e in edges):
            out.append((a, c, b))
        else:
            out.append(t)
    return np.array(out, dtype=np.int64)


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
    inside = _footprint(hv, placed_r[ear_loop], margin=1.15)
    reg_r = np.union1d(reg_r, np.setdiff1d(inside, sym[inside]))
    keep_faces, kept, new_index, ring_r = _cut(hf, reg_r, sym)
    placed_l = _mirror(placed_r)
    nh, ne = len(kept), len(ev)
    pos = np.concatenate([hv[kept], placed_r, placed_l])
    # Ear loop follows its face edges (counter-clockwise around the ear seen from outside); the
    # hole loop follows the head's faces, the other way round: reverse it to zip them.
    a = [nh + v for v in ear_loop]
    h = [int(new_index[v]) for v in ring_r][::-1]
    owned: set[tuple[int, int]] = set()
    kf = new_index[keep_faces]
    ef_r = ef + nh
    for faces in (kf, ef_r):
        for x, y, z in faces:
            owned |= {(x, y), (y, z), (z, x)}
    strip_r = _orient(_zipper(a, h, pos), owned)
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


def _to_scipy(m: torch.Tensor) -> sp.csr_matrix:
    m = m.coalesce()
    i = m.indices().numpy()
    return sp.csr_matrix((m.values().double().numpy(), (i[0], i[1])), shape=tuple(m.shape))


def _rings(triangles: np.ndarray, n: int, seeds: np.ndarray, depth: int) -> np.ndarray:
    """(n,) edge-ring distance from the ``seeds`` vertices (inf beyond ``depth``)."""
    rows = np.concatenate([triangles[:, 0], triangles[:, 1], triangles[:, 2]])
    cols = np.concatenate([triangles[:, 1], triangles[:, 2], triangles[:, 0]])
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    adj = ((adj + adj.T) > 0).astype(np.float64)
    dist = np.full(n, np.inf)
    reached = np.zeros(n, bool)
    reached[seeds] = True
    dist[seeds] = 0
    for r in range(1, depth + 1):
        grown = (np.asarray(adj @ reached.astype(np.float64)).ravel() > 0) & ~reached
        dist[grown] = r
        reached |= grown
    return dist


MERGE_METHODS: tuple[str, ...] = ("seam", "smoothing", "free_form")
"""The merges of :func:`merge_ear_model` (thesis §6.2.3 and Fig. 6.13):

- ``"seam"``: eq. 6.7 seam editing (the ear within ``edit_rings`` of the seam is edited, the
  rest is held), then implicit fairing of the seam band (the method of §6.2.3);
- ``"smoothing"``: the rigidly aligned ear, then the same fairing (Fig. 6.13 (3));
- ``"free_form"``: free-form Laplacian editing of the whole ear, only the seam ring
  constrained (Fig. 6.13 (4)), then the same fairing.
"""

ALIGNMENTS: tuple[str, ...] = ("icp", "ring")


class Merger:
    """The per-sample merge of §6.2.2-6.2.3 with its factorisations shared by every sample.

    Args:
        joint: the :class:`JointTemplate`.
        head_mean: (Vh, 3) head template the joint was made from.
        ear_mean: (Ne, 3) ear mean.
        head_triangles: (Fh, 3).
        head_sym: (Vh,).
        stiffness: λ of eq. 6.7 (on the constraint rows; large pulls the ring onto the head).
        fairing: λ dt of the implicit fairing.
        band_rings: rings around the seam that are faired.
        edit_rings: eq. 6.7 edits the ear within this many rings of the seam (``"seam"``).
        method: one of :data:`MERGE_METHODS`.
        alignment: ``"ring"`` (the closed-form similarity of the seam ring) or ``"icp"`` (then
            trimmed point-to-plane ICP of the ear onto the head's ear region, §6.2.2).
    """

    def __init__(
        self,
        joint: JointTemplate,
        head_mean: np.ndarray,
        ear_mean: np.ndarray,
        head_triangles: np.ndarray,
        head_sym: np.ndarray,
        stiffness: float = 100.0,
        fairing: float = 0.5,
        band_rings: int = 2,
        edit_rings: int = 2,
        method: str = "seam",
        alignment: str = "ring",
    ) -> None:
        if method not in MERGE_METHODS:
            raise ParameterError(f"method: expected one of {MERGE_METHODS}, got {method!r}")
        if alignment not in ALIGNMENTS:
            raise ParameterError(f"alignment: expected one of {ALIGNMENTS}, got {alignment!r}")
        self.method, self.alignment = method, alignment
        self.joint = joint
        self.head_triangles = torch.as_tensor(head_triangles)
        self.head_sym = np.asarray(head_sym)
        self.kept = joint.head_ids.numpy()
        self.seam = joint.seam_ids["right"].numpy()
        self.ring_template = head_mean[self.kept[self.seam]]
        self.loop_rms = _rms(ear_mean[joint.ear_loop])
        self.loop_centre = ear_mean[joint.ear_loop].mean(0)
        self.n_ear = joint.ear_ids["right"].numel()
        part = joint.part_ids["right"]
        L = cotangent_laplacian(joint.vertices[part].double(), joint.part_triangles)
        ring_local = np.arange(self.n_ear, part.numel())
        n = joint.vertices.shape[0]
        f = joint.triangles.numpy()
        seams = np.concatenate([joint.seam_ids["right"].numpy(), joint.seam_ids["left"].numpy()])
        self.ring_distance = _rings(f, n, seams, max(band_rings, edit_rings) + 8)
        # The edit's region of interest: the ear within edit_rings of the seam; the rest of
        # the ear is held at its rigid position (constraint rows of the same weight λ). The
        # free-form edit constrains the ring only.
        far = np.flatnonzero(self.ring_distance[part.numpy()[: self.n_ear]] > edit_rings)
        self.held = far if method == "seam" else far[:0]
        ids = torch.from_numpy(np.concatenate([ring_local, self.held]))
        # eq. 6.7 puts λ on the constraint rows: [L; λS] has the solution of [L/λ; S].
        self.edit = SparseLeastSquares(L, ids, lam=1.0 / float(stiffness))
        free = np.flatnonzero(self.ring_distance <= band_rings)
        fixed = np.flatnonzero(~(self.ring_distance <= band_rings))
        Lu = _to_scipy(uniform_laplacian(joint.triangles, n, normalized=True))
        A = (sp.eye(n) - float(fairing) * Lu).tocsr()
        self.free, self.fixed = free, fixed
        self.A_ff = spla.splu(A[free][:, free].tocsc())
        self.A_fc = A[free][:, fixed]
        # ICP: a subset of ear vertices against the head's (cut) ear region.
        step = max(1, self.n_ear // 500)
        self.icp_points = np.arange(0, self.n_ear, step)
        self.icp_region = joint.head_region
        self.icp_trim = 0.8
        self.head_mean, self.ear_mean = head_mean, ear_mean
        self._offset: tuple[np.ndarray, np.ndarray] | None = None

    def _ring_placement(self, ears: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, ...]:
        """Closed-form placement of ears (B, Ne, 3) on heads (B, Vh, 3).

        Each ear is moved by the similarity of the template's seam ring onto the head's,
        scale normalised to the template ear. Returns the similarities ``s`` (B,), ``R``
        (B, 3, 3), ``t`` (B, 3) of the ears, the rings' rest positions (B, R, 3) (the
        template ring moved by the same ring similarity) and the rings' targets (B, R, 3).
        """
        j = self.joint
        s0, R0, t0 = j.placement["right"]
        loop = j.ear_loop
        out: list[list[np.ndarray]] = [[], [], [], [], []]
        for ear, head in zip(ears, heads):
            ring = head[self.kept[self.seam]]
            Rr, sr, tr = _umeyama(self.ring_template, ring)
            s = sr * s0 * (self.loop_rms / _rms(ear[loop]))
            Rf = Rr @ R0
            # Centroid of the ear's boundary where the template's went, moved with the ring.
            c = sr * Rr @ (s0 * R0 @ self.loop_centre + t0) + tr
            tf = c - s * (Rf @ ear[loop].mean(0))
            # The ring's rest position follows the head's ring by the same similarity (the
            # strip takes up any difference of ear size).
            rest = sr * self.ring_template @ Rr.T + tr
            for lst, v in zip(out, (np.float64(s), Rf, tf, rest, ring)):
                lst.append(v)
        return tuple(np.stack(v) for v in out)

    def place(self, ears: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rigid alignment (§6.2.2) of canonical right ears to the right ear holes of heads.

        The ear is scale-normalised to the head's ear (its boundary's size relative to the
        seam ring as in the template) and placed by the closed-form similarity of the seam
        ring. With ``alignment="icp"`` the placement is then refined by trimmed point-to-plane
        ICP of the ear onto the head's ear region (the head vertices the ear replaces); the
        template's own ICP offset is taken out first (in the ear's frame), so that the
        template ear on the template head stays where the joint template put it. The ring's
        rest position moves rigidly with the ear.

        Args:
            ears: (B, Ne, 3) canonical right ears.
            heads: (B, Vh, 3) heads.

        Returns:
            The ear parts (B, Ne + R, 3), ring included, and their ring targets (B, R, 3).
        """
        s, R, t, rests, targets = self._ring_placement(ears, heads)
        placed = s[:, None, None] * ears @ R.transpose(0, 2, 1) + t[:, None]
        if self.alignment == "icp":
            Rd, td = self._template_offset()
            Ri, ti = self._icp_raw(placed, heads)
            # x ↦ Ri (s R (Rd x + td) + t) + ti for the ear; for the ring, the same motion
            # written in the head frame: y ↦ Ri (s R (Rd (Rᵀ (y − t) / s) + td) + t) + ti.
            corrected = (ears @ Rd.T + td) * s[:, None, None] @ R.transpose(0, 2, 1) + t[:, None]
            placed = corrected @ Ri.transpose(0, 2, 1) + ti[:, None]
            local = ((rests - t[:, None]) @ R) / s[:, None, None]
            moved = (local @ Rd.T + td) * s[:, None, None] @ R.transpose(0, 2, 1) + t[:, None]
            rests = moved @ Ri.transpose(0, 2, 1) + ti[:, None]
        return np.concatenate([placed, rests], 1), targets

    def _template_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """The rigid motion undoing the template's own ICP fit, in the canonical ear frame.

        ``x ↦ Rd x + td`` is ``D = P0⁻¹ T0⁻¹ P0``: P0 the template placement, T0 the ICP fit
        of the placed template ear on the template head.
        """
        if self._offset is None:
            s0, R0, t0 = self.joint.placement["right"]
            tpl = s0 * self.ear_mean @ R0.T + t0
            RT, tT = (v[0] for v in self._icp_raw(tpl[None], self.head_mean[None]))
            Rd = R0.T @ RT.T @ R0
            td = R0.T @ (RT.T @ (t0 - tT) - t0) / s0
            self._offset = (Rd, td)
        return self._offset

    def _icp_raw(self, placed: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trimmed point-to-plane ICP of placed ears (B, Ne, 3) onto the heads' ear regions.

        Returns ``R`` (B, 3, 3) and ``t`` (B, 3).
        """
        hv = torch.from_numpy(np.ascontiguousarray(heads))
        normals = vertex_normals(hv, self.head_triangles)
        reg = torch.from_numpy(self.icp_region)
        src = torch.from_numpy(np.ascontiguousarray(placed[:, self.icp_points]))
        return point_to_plane_icp(src, hv[:, reg], normals[:, reg], trim=self.icp_trim)

    def merge(self, heads: np.ndarray, ears: np.ndarray) -> dict[str, np.ndarray]:
        """Merge heads (B, Vh, 3) and canonical right ears (B, Ne, 3) into joint vertex sets.

        Returns ``{"merged", "edited", "rigid"}`` (B, V, 3) joint vertex sets (final, before
        fairing, rigid alignment only) and ``{"gap", "rigid_gap"}`` (2B, R) ring distances.
        """
        b = heads.shape[0]
        mirrored = _mirror(heads[:, self.head_sym])  # left side seen as a right side
        parts, targets = self.place(np.concatenate([ears, ears]), np.concatenate([heads, mirrored]))
        if self.method == "smoothing":
            edited = parts
        else:
            goal = np.concatenate([targets, parts[:, self.held]], 1)
            edited = self.edit.solve(torch.from_numpy(parts), torch.from_numpy(goal)).numpy()
        gap = np.linalg.norm(edited[:, self.n_ear :] - targets, axis=-1)  # (2B, R)
        j = self.joint
        out = np.empty((b, j.vertices.shape[0], 3))
        out[:, : len(self.kept)] = heads[:, self.kept]
        rigid = out.copy()
        for arr, src in ((out, edited), (rigid, parts)):
            arr[:, j.ear_ids["right"].numpy()] = src[:b, : self.n_ear]
            arr[:, j.ear_ids["left"].numpy()] = _mirror(src[b:, : self.n_ear])
        rigid_gap = np.linalg.norm(parts[:, self.n_ear :] - targets, axis=-1)
        return {
            "merged": self.fair(out),
            "edited": out,
            "rigid": rigid,
            "gap": gap,
            "rigid_gap": rigid_gap,
        }

    def fair(self, x: np.ndarray) -> np.ndarray:
        """Implicit fairing (Desbrun et al. 1999) of (B, V, 3) joint vertex sets on the band.

        ``(I − λ dt L) X' = X`` for the seam band's vertices, the others fixed.
        """
        b, n = x.shape[:2]
        cols = x.transpose(1, 0, 2).reshape(n, -1)
        out = cols.copy()
        out[self.free] = self.A_ff.solve(cols[self.free] - self.A_fc @ cols[self.fixed])
        return out.reshape(n, b, 3).transpose(1, 0, 2)


@dataclass
class MergeReport:
    """Measurements of a merge (millimetres, degrees).

    Attributes:
        seam_gap_mm: max distance between the ear part's ring and the head's seam after eq. 6.7.
        rigid_gap_mm: the same after the rigid alignment alone (smoothing-only merge).
        ear_change_mm: max displacement of ear vertices beyond 2 rings from the seam, merged
            against rigidly aligned.
        seam_dihedral_deg: 95th percentile of the dihedral angles on edges within 2 rings of
            the seam, merged; head_dihedral_deg: the same over the plain head's edges.
        rigid_dihedral_deg: seam band's 95th percentile after rigid alignment and fairing only.
        n_samples: merged samples behind the model. generalisation_mm, training_mm: mean vertex
            error of fresh and of training merged samples reconstructed by the model.
        seam_dihedral_percentiles: 50th, 95th and 99th percentiles of the seam band's dihedral
            angles over the measured merged samples; head_dihedral_percentiles: the same over
            all edges of the plain head mean.
        method, alignment: the merge (:data:`MERGE_METHODS`) and the rigid alignment used.
        rigid_gap_median_mm: median over samples of the per-sample max ring gap after the
            rigid alignment alone.
    """

    seam_gap_mm: float
    rigid_gap_mm: float
    ear_change_mm: float
    seam_dihedral_deg: float
    head_dihedral_deg: float
    rigid_dihedral_deg: float
    n_samples: int
    generalisation_mm: float
    training_mm: float
    seam_dihedral_percentiles: tuple[float, float, float] = (0.0, 0.0, 0.0)
    head_dihedral_percentiles: tuple[float, float, float] = (0.0, 0.0, 0.0)
    method: str = "seam"
    alignment: str = "ring"
    rigid_gap_median_mm: float = 0.0


def dihedral_angles(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (degrees) between the face normals at every interior edge, and the (E, 2) edges."""
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(v1 - v0, v2 - v0)
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-300)
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    face = np.tile(np.arange(len(triangles)), 3)
    key = np.sort(e, 1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    k, fo = key[order], face[order]
    same = (k[1:] == k[:-1]).all(1)
    a, b = fo[:-1][same], fo[1:][same]
    cos = (n[a] * n[b]).sum(1).clip(-1.0, 1.0)
    return np.rad2deg(np.arccos(cos)), k[:-1][same]


def _band_angles(x: np.ndarray, f: np.ndarray, ring_distance: np.ndarray) -> np.ndarray:
    """Dihedral angles (degrees) of the edges within 2 rings of the seam."""
    ang, edges = dihedral_angles(x, f)
    return ang[(ring_distance[edges] <= 2).all(1)]


def merge_ear_model(
    head_model: LinearModel,
    ear_model: LinearModel,
    *,
    ear_region: Any,
    n_samples: int | None = None,
    max_samples: int = 4096,
    stiffness: float = 100.0,
    fairing: float = 0.5,
    band_rings: int = 2,
    edit_rings: int = 2,
    generalisation_tol: float = 0.1,
    seed: int = 0,
    return_report: bool = False,
    method: str = "seam",
    alignment: str = "ring",
) -> LinearModel | tuple[LinearModel, MergeReport]:
    """Merge an ear model into a head model (thesis §6.2): one linear model of the joint mesh.

    Args:
        head_model: a head :class:`LinearModel` with ``triangles`` and ``sym``.
        ear_model: a canonical right ear :class:`LinearModel` (a disc, with ``triangles``),
            e.g. ``build_ear_model(...).model``.
        ear_region: (Q,) head vertices of the **right** ear region, replaced by the ear
            (``head_template(...).regions["ear_r"]`` for the synthetic head).
        n_samples: merged samples for the PCA; default: start at 4 (K_head + K_ear) and double
            until fresh samples are reconstructed within ``generalisation_tol`` mm of the
            training samples (at most ``max_samples``).
        stiffness: λ of eq. 6.7.
        fairing: λ dt of the implicit fairing.
        band_rings: width, in rings of the seam, of the band that the fairing smooths.
        edit_rings: eq. 6.7 edits the ear within this many rings of the seam; the ear beyond is
            held at its rigid position (constraint rows of weight λ).
        max_samples: the cap on that doubling.
        generalisation_tol: the reconstruction error (mm) that stops the doubling.
        seed: random coefficient pairs.
        return_report: also return a :class:`MergeReport`.
        method: ``"seam"`` (eq. 6.7 then fairing, default), ``"smoothing"`` (rigid alignment
            then fairing) or ``"free_form"`` (Laplacian editing of the whole ear, ring
            constrained, then fairing); see :data:`MERGE_METHODS`.
        alignment: ``"ring"`` (default: the closed-form similarity of the seam ring, scale
            normalised to the template ear) or ``"icp"`` (then trimmed point-to-plane ICP of the
            ear onto the head's ear region, §6.2.2). On the synthetic heads the per-sample ICP
            is less consistent than the ring fit (larger rigid gaps, a less linear merged
            model; ``benchmarks/ear.py``), hence the default.

    Returns:
        The merged :class:`LinearModel` (joint triangles, ``sym``, head landmarks off the ears
        and the ear landmarks as ``<name>_r`` / ``<name>_l``), and the report if asked.
    """
    for m, name in ((head_model, "head_model"), (ear_model, "ear_model")):
        if not isinstance(m, LinearModel) or m.triangles is None or m.dim != 3:
            raise ModelError(f"{name}: expected a 3D LinearModel with triangles")
    if head_model.sym is None:
        raise ModelError("head_model: expected a symmetric topology (sym) to place both ears")
    hm = head_model.mean.detach().double().numpy()
    em = ear_model.mean.detach().double().numpy()
    hf = head_model.triangles.numpy()
    hs = head_model.sym.numpy()
    joint = joint_template(hm, hf, hs, ear_region, em, ear_model.triangles)
    merger = Merger(
        joint, hm, em, hf, hs, stiffness, fairing, band_rings, edit_rings, method, alignment
    )
    g = torch.Generator().manual_seed(int(seed))
    kh, ke = head_model.n_components, ear_model.n_components

    def draw(n: int) -> dict[str, np.ndarray]:
        ch = torch.randn(n, kh, generator=g, dtype=torch.float64)
        ce = torch.randn(n, ke, generator=g, dtype=torch.float64)
        with torch.no_grad():
            heads = head_model(ch.to(head_model.dtype)).double().numpy()
            ears = ear_model(ce.to(ear_model.dtype)).double().numpy()
        return merger.merge(heads, ears)

    def error(model: LinearModel, x: np.ndarray) -> float:
        # Orthogonal projection onto the model's span (orthonormal components).
        xt = torch.from_numpy(x).double()
        basis = model.components.detach().double().reshape(model.n_components, -1)
        d = (xt - model.mean.detach().double()).reshape(len(x), -1)
        rec = (d @ basis.T) @ basis
        return float((rec - d).reshape(xt.shape).norm(dim=-1).mean())

    n = int(n_samples) if n_samples is not None else 4 * (kh + ke)
    fresh = draw(64)
    while True:
        train = draw(n)
        res = pca(torch.from_numpy(train["merged"]))
        model = _merged_model(res, joint, head_model, ear_model, n)
        gen, tr = error(model, fresh["merged"]), error(model, train["merged"])
        if n_samples is not None or gen - tr <= generalisation_tol or 2 * n > max_samples:
            break
        n *= 2
    model.metadata.update({"generalisation_mm": gen, "training_mm": tr})
    if not return_report:
        return model
    ring = merger.ring_distance
    ear_far = np.concatenate([joint.ear_ids["right"].numpy(), joint.ear_ids["left"].numpy()])
    ear_far = ear_far[ring[ear_far] > 2]
    f = joint.triangles.numpy()
    k = min(16, n)
    head_mean = head_model(torch.zeros(1, kh, dtype=head_model.dtype)).double().numpy()[0]
    head_all = dihedral_angles(head_mean, hf)[0]
    band = np.concatenate([_band_angles(x, f, ring) for x in train["merged"][:k]])
    rigid_band = [_band_angles(x, f, ring) for x in merger.fair(train["rigid"][:k])]
    q = (50, 95, 99)
    report = MergeReport(
        seam_gap_mm=float(train["gap"].max()),
        rigid_gap_mm=float(train["rigid_gap"].max()),
        ear_change_mm=float(
            np.linalg.norm(train["merged"][:, ear_far] - train["rigid"][:, ear_far], axis=-1).max()
        ),
        seam_dihedral_deg=float(np.percentile(band, 95)),
        head_dihedral_deg=float(np.percentile(head_all, 95)),
        rigid_dihedral_deg=float(np.percentile(np.concatenate(rigid_band), 95)),
        n_samples=n,
        generalisation_mm=gen,
        training_mm=tr,
        seam_dihedral_percentiles=tuple(float(v) for v in np.percentile(band, q)),
        head_dihedral_percentiles=tuple(float(v) for v in np.percentile(head_all, q)),
        method=method,
        alignment=alignment,
        rigid_gap_median_mm=float(np.median(train["rigid_gap"].max(-1))),
    )
    return model, report


def _merged_model(
    res: Any, joint: JointTemplate, head: LinearModel, ear: LinearModel, n: int
) -> LinearModel:
    kept = {int(h): i for i, h in enumerate(joint.head_ids.tolist())}
    landmarks = {name: kept[v] for name, v in head.landmarks.items() if v in kept}
    for side, tag in (("right", "_r"), ("left", "_l")):
        ids = joint.ear_ids[side]
        for name, v in ear.landmarks.items():
            landmarks[f"ear_{name}{tag}"] = int(ids[v])
    meta = {
        "kind": "merged head and ears",
        "n_samples": n,
        "ear_landmark_ids": {
            side: [int(joint.ear_ids[side][i]) for i in ear.metadata.get("landmark_ids", [])]
            for side in ("right", "left")
        },
    }
    return LinearModel(
        res.mean,
        res.components,
        res.stddev,
        triangles=joint.triangles,
        landmarks=landmarks,
        metadata=meta,
        sym=joint.sym,
        dtype=head.dtype,
    )
