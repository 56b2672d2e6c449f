"""The UV-map pixel embedding of a scan's texture atlas into the template layout (thesis §4.5).

1. eq. 4.12, candidate source UVs: each registered vertex's closest scan point, expressed in
   every camera view that textures a scan triangle around it (the closest triangle and those
   sharing a vertex with it, through the affine map of that triangle's corner UVs), so a point
   near a view boundary has a candidate in each view it borders;
2. eq. 4.13: for each template triangle, the combination of its corners' candidates whose
   triangle has the least area h in the atlas (the views side by side, so a combination that
   mixes views spans a large area);
3. the affine refinement: a triangle whose chosen corners still lie in different views takes
   the missing corners through the affine map T from the template UVs to the source UVs of an
   edge-adjacent triangle of the majority view, source = T(template UV) (without such a
   neighbour: through the affine map of the scan triangle that gave a majority corner);
4. pixel embedding: every pixel of a template UV triangle maps to its source position by the
   triangle's affine map (its barycentric coordinates in the UV triangle), sampled bilinearly in
   one vectorised pass per view (torch ``grid_sample`` or OpenCV ``remap``);
5. seams: a few pixels of dilation around the charts, so that bilinear lookups near a chart
   border stay in colour.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch

from torchcranio.errors import MeshError, ParameterError, ShapeError
from torchcranio.structures import Mesh
from torchcranio.texture.layout import UVLayout
from torchcranio.texture.transfer import (
    _closest,
    _registered_vertices,
    _scan_mesh,
    sample_atlas,
)

__all__ = [
    "UVMap",
    "transfer_uv_map",
    "uv_candidates",
    "select_candidates",
    "rasterise_layout",
    "dilate",
]

_BACKENDS = ("torch", "opencv")
# A neighbouring triangle's affine map offers a candidate only while the point lies within this
# many triangle-heights outside it (its smallest barycentric coordinate above -0.5).
_MIN_INSIDE = -0.5


class UVMap(NamedTuple):
    """A scan's texture in the template's UV layout.

    Attributes:
        image: (H, W, 3) float32 tensor, RGB in [0, 1] (0 outside the charts and the dilation).
        mask: (H, W) bool tensor, the pixels copied from the scan (the charts).
        view: (F,) int64 tensor, the scan view each template triangle was copied from.
        refined: number of template triangles given UVs by the affine refinement.
    """

    image: torch.Tensor
    mask: torch.Tensor
    view: torch.Tensor
    refined: int


def _vertex_faces(faces: np.ndarray, n: int) -> np.ndarray:
    """(n, D) triangles around each vertex, padded with -1."""
    corner_v = faces.reshape(-1)
    corner_f = np.repeat(np.arange(len(faces)), 3)
    order = np.argsort(corner_v, kind="stable")
    corner_v, corner_f = corner_v[order], corner_f[order]
    count = np.bincount(corner_v, minlength=n)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    slot = np.arange(len(corner_v)) - start[corner_v]
    out = -np.ones((n, max(int(count.max(initial=1)), 1)), np.int64)
    out[corner_v, slot] = corner_f
    return out


def _plane_barycentric(p: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (..., 3) of points p (..., 3) in triangle planes (..., 3, 3).

    Extrapolated outside the triangles.
    """
    a = corners[..., 0, :]
    e0, e1, d = corners[..., 1, :] - a, corners[..., 2, :] - a, p - a
    d00, d01, d11 = (e0 * e0).sum(-1), (e0 * e1).sum(-1), (e1 * e1).sum(-1)
    d20, d21 = (d * e0).sum(-1), (d * e1).sum(-1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) > 1e-300, den, 1e-300)
    l1 = (d11 * d20 - d01 * d21) / den
    l2 = (d00 * d21 - d01 * d20) / den
    return np.stack([1.0 - l1 - l2, l1, l2], -1)


def uv_candidates(
    points: np.ndarray, closest_triangle: np.ndarray, scan: Mesh
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 4.12: the candidate source UVs of points on a scan, one per atlas view.

    Args:
        points: (P, 3) closest points on the scan surface, millimetres.
        closest_triangle: (P,) the scan triangle holding each.
        scan: the scan, with ``.atlas``.

    Returns:
        uv: (P, C, 2) the point in each view's image; ok: (P, C) bool, whether the view
        offers it; face: (P, C) the scan triangle whose affine map gave it (-1 where none).
    """
    atlas = scan.atlas
    f = scan.triangles.numpy()
    v = scan.vertices.numpy()
    n_views = atlas.n_views
    ring = _vertex_faces(f, len(v))[f[closest_triangle]].reshape(len(points), -1)  # (P, 3D)
    valid = ring >= 0
    ring_safe = np.where(valid, ring, 0)
    lam = _plane_barycentric(points[:, None, :], v[f[ring_safe]])  # (P, 3D, 3)
    inside = np.where(valid, lam.min(-1), -np.inf)
    # The closest triangle itself always offers its exact candidate.
    own = ring_safe == closest_triangle[:, None]
    inside = np.where(own, 1.0, inside)
    ring_view = atlas.view.numpy()[ring_safe]
    atlas_uv = atlas.uv.double().numpy()
    uv = np.zeros((len(points), n_views, 2))
    ok = np.zeros((len(points), n_views), bool)
    face = -np.ones((len(points), n_views), np.int64)
    rows = np.arange(len(points))
    for c in range(n_views):
        score = np.where(ring_view == c, inside, -np.inf)
        best = np.argmax(score, axis=1)
        good = score[rows, best] >= _MIN_INSIDE
        fc = ring_safe[rows, best]
        w = np.where(
            own[rows, best][:, None], _plane_barycentric(points, v[f[fc]]), lam[rows, best]
        )
        uv[:, c] = (atlas_uv[fc] * w[:, :, None]).sum(1)
        ok[:, c] = good
        face[:, c] = np.where(good, fc, -1)
    return uv, ok, face


def select_candidates(
    uv: np.ndarray, ok: np.ndarray, triangles: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4.13: per triangle, the corners' candidates spanning the least area in the atlas.

    The views are laid side by side (view c's image spans u in [c, c + 1]), so a combination
    mixing views has a large area and one within a view the area of the triangle in it.

    Args:
        uv: (P, C, 2) candidate UVs per vertex and view.
        ok: (P, C) which exist.
        triangles: (F, 3) vertex indices.

    Returns:
        choice: (F, 3) the view chosen for each corner; area: (F,) the least area h.
    """
    n_views = uv.shape[1]
    tiled = uv + np.stack([np.arange(n_views), np.zeros(n_views)], 1)[None]
    a, b, c = (tiled[triangles[:, k]] for k in range(3))  # (F, C, 2)
    # Doubled areas of every combination (F, C, C, C).
    ab = b[:, None, :, None, :] - a[:, :, None, None, :]
    ac = c[:, None, None, :, :] - a[:, :, None, None, :]
    area = 0.5 * np.abs(ab[..., 0] * ac[..., 1] - ab[..., 1] * ac[..., 0])
    fine = ok[triangles[:, 0]][:, :, None, None] & ok[triangles[:, 1]][:, None, :, None]
    fine = fine & ok[triangles[:, 2]][:, None, None, :]
    area = np.where(fine, area, np.inf).reshape(len(triangles), -1)
    best = np.argmin(area, axis=1)
    choice = np.stack(np.unravel_index(best, (n_views,) * 3), 1)
    return choice, area[np.arange(len(triangles)), best]


def _edge_neighbours(triangles: np.ndarray) -> np.ndarray:
    """(F, 3) the triangle across each edge (k, k+1), or -1 on a boundary."""
    m = len(triangles)
    e = np.stack([triangles, np.roll(triangles, -1, axis=1)], -1).reshape(-1, 2)
    key = np.sort(e, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks = key[order]
    same = (ks[1:] == ks[:-1]).all(1)
    out = -np.ones(3 * m, np.int64)
    i = np.flatnonzero(same)
    out[order[i]] = order[i + 1] // 3
    out[order[i + 1]] = order[i] // 3
    return out.reshape(m, 3)


def _affine_from(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(N, 2, 3) affine maps taking triangles src (N, 3, 2) onto dst (N, 3, 2)."""
    s = np.concatenate([src, np.ones(src.shape[:2] + (1,))], -1)  # (N, 3, 3)
    return np.swapaxes(np.linalg.solve(s, dst), 1, 2)


def _refine(
    choice: np.ndarray,
    src_uv: np.ndarray,
    layout_uv: np.ndarray,
    chart: np.ndarray,
    neighbours: np.ndarray,
    fallback: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The affine refinement of triangles whose corners lie in different views.

    choice: (F, 3) views; src_uv: (F, 3, 2) source UVs; layout_uv: (F, 3, 2) template UVs;
    fallback: (F, 3, C, 2) each corner's position by the affine map of the scan triangle that
    gave another corner's candidate in view c. Returns (view (F,), src_uv, refined mask).
    """
    mixed = ~((choice == choice[:, :1]).all(1))
    view = choice[:, 0].copy()
    # Majority view (corner 0's when all three differ).
    two = choice[:, 1] == choice[:, 2]
    view[mixed & two] = choice[mixed & two, 1]
    clean = ~mixed
    out = src_uv.copy()
    idx = np.flatnonzero(mixed)
    if len(idx) == 0:
        return view, out, mixed
    nb = neighbours[idx]  # (S, 3)
    nb_safe = np.where(nb >= 0, nb, 0)
    usable = (
        (nb >= 0)
        & clean[nb_safe]
        & (view[nb_safe] == view[idx][:, None])
        & (chart[nb_safe] == chart[idx][:, None])
    )
    has = usable.any(1)
    pick = nb_safe[np.arange(len(idx)), np.argmax(usable, axis=1)]
    t = _affine_from(layout_uv[pick], src_uv[pick])  # template UV → source UV
    hom = np.concatenate([layout_uv[idx], np.ones((len(idx), 3, 1))], -1)
    by_neighbour = np.einsum("nij,nkj->nki", t, hom)
    by_scan = fallback[idx, :, view[idx]]  # (S, 3, 2)
    repl = np.where(has[:, None, None], by_neighbour, by_scan)
    off = choice[idx] != view[idx][:, None]
    out[idx] = np.where(off[:, :, None], repl, src_uv[idx])
    return view, out, mixed


def rasterise_layout(layout: UVLayout, size: int) -> tuple[torch.Tensor, ...]:
    """The template triangle and barycentric coordinates of every pixel inside the charts.

    The layout's charts at ``size`` × ``size``; cached on the layout.

    Returns:
        pixels (P,) flat ids ``row * size + col`` (row 0 at the top, v = 1), triangles (P,),
        barycentrics (P, 3) float32.
    """
    from torchcranio.rendering.raster import rasterise

    key = ("raster", int(size))
    if key not in layout._cache:
        uv = layout.uv.double()
        n = uv.shape[0]
        xy = torch.stack([uv[..., 0] * size - 0.5, (1.0 - uv[..., 1]) * size - 0.5], -1)
        faces = torch.arange(3 * n).reshape(n, 3)
        pix, tri, bary = rasterise(xy.reshape(-1, 2), torch.zeros(3 * n), faces, (size, size))
        layout._cache[key] = (pix, tri, bary.to(torch.float32))
    return layout._cache[key]


def dilate(image: torch.Tensor, mask: torch.Tensor, pixels: int) -> torch.Tensor:
    """Grow a masked image by ``pixels`` rings.

    Each new pixel is the mean of its filled 3 × 3 neighbours (seam dilation; OpenCV box filters).
    image: (H, W, 3); mask: (H, W) bool.
    """
    import cv2

    filled = mask.numpy().astype(np.float32)
    img = np.ascontiguousarray(image.numpy().astype(np.float32) * filled[:, :, None])
    for _ in range(int(pixels)):
        total = cv2.boxFilter(img, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        count = cv2.boxFilter(filled, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        grow = (count > 0) & (filled == 0)
        if not grow.any():
            break
        img[grow] = total[grow] / count[grow][:, None]
        filled[grow] = 1.0
    return torch.from_numpy(img)


def transfer_uv_map(
    registered: Any,
    scan: Any,
    template_uv: UVLayout,
    size: int = 1024,
    dilation: int = 4,
    backend: str = "opencv",
) -> UVMap:
    """Embed a scan's texture atlas into the template's UV layout (thesis §4.5, eq. 4.12-4.13).

    Args:
        registered: (V, 3) float tensor (or a mesh), the template registered to the scan, in the
            scan's frame, millimetres, on the layout's triangles.
        scan: a mesh with a texture atlas (``.atlas``, e.g. :func:`torchcranio.synthetic.scan`).
        template_uv: the template's :class:`~torchcranio.texture.UVLayout`
            (:func:`~torchcranio.texture.template_uv_layout`), or its (F, 3, 2) per-corner UVs
            when ``registered`` is a mesh with triangles.
        size: side of the texture map, pixels.
        dilation: rings of pixels grown around the charts.
        backend: ``"opencv"`` (``cv2.remap``) or ``"torch"`` (``grid_sample``) for the
            bilinear lookups; they agree to float rounding (``benchmarks/texture.py`` times both).

    Returns:
        :class:`UVMap` (image (size, size, 3), mask, the view of each triangle, the number of
        refined triangles).
    """
    if not isinstance(template_uv, UVLayout):
        template_uv = _as_layout(template_uv, registered)
    if backend not in _BACKENDS:
        raise ParameterError(f"backend: expected one of {_BACKENDS}, got {backend!r}")
    if isinstance(size, bool) or not isinstance(size, (int, np.integer)) or not 8 <= size <= 16384:
        raise ParameterError(f"size: expected an integer in [8, 16384], got {size!r}")
    v = _registered_vertices(registered)
    tf = template_uv.triangles.numpy()
    if tf.size and int(tf.max()) >= v.shape[0]:
        raise ShapeError(
            f"registered: the layout's triangles index {int(tf.max()) + 1} vertices, got "
            f"{v.shape[0]}"
        )
    mesh = _scan_mesh(scan)
    if mesh.atlas is None:
        raise MeshError("scan: transfer_uv_map needs a texture atlas (.atlas)")
    tri, _, point = _closest(v, mesh)
    cand_uv, cand_ok, cand_face = uv_candidates(point, tri, mesh)
    choice, _ = select_candidates(cand_uv, cand_ok, tf)
    src = cand_uv[tf, choice]  # (F, 3, 2)
    fallback = _scan_fallback(point, tf, choice, cand_face, mesh)
    neighbours = template_uv._cache.get("neighbours")
    if neighbours is None:
        neighbours = template_uv._cache.setdefault("neighbours", _edge_neighbours(tf))
    layout_uv = template_uv.uv.double().numpy()
    view, src, mixed = _refine(
        choice, src, layout_uv, template_uv.chart.numpy(), neighbours, fallback
    )
    pix, ftri, bary = rasterise_layout(template_uv, int(size))
    src_t = torch.from_numpy(src).to(torch.float32)
    pix_uv = torch.einsum("pk,pkd->pd", bary, src_t[ftri]).numpy()
    rgb = sample_atlas(mesh.atlas, view[ftri.numpy()], pix_uv, backend)
    image = torch.zeros(size * size, 3)
    image[pix] = torch.from_numpy(np.clip(rgb, 0.0, 1.0))
    mask = torch.zeros(size * size, dtype=torch.bool)
    mask[pix] = True
    image, mask = image.reshape(size, size, 3), mask.reshape(size, size)
    if dilation > 0:
        image = dilate(image, mask, int(dilation))
    return UVMap(image, mask, torch.from_numpy(view.astype(np.int64)), int(mixed.sum()))


def _as_layout(uv: Any, registered: Any) -> UVLayout:
    """A one-chart layout from (F, 3, 2) per-corner UVs and the registered mesh's triangles."""
    from torchcranio._checks import as_tensor

    tri = getattr(registered, "triangles", None)
    t = None
    try:
        t = as_tensor(uv, "template_uv")
    except ShapeError:
        pass
    if tri is None or t is None or t.dim() != 3 or t.shape[1:] != (3, 2):
        raise ParameterError(
            "template_uv: expected a UVLayout (texture.template_uv_layout), or (F, 3, 2) "
            f"per-corner UVs with a registered mesh that has triangles; got {type(uv).__name__}"
        )
    tri = torch.as_tensor(tri).long()
    if tri.shape[0] != t.shape[0]:
        raise ShapeError(f"template_uv: expected ({tri.shape[0]}, 3, 2), got {tuple(t.shape)}")
    return UVLayout(tri, t.double(), torch.zeros(tri.shape[0], dtype=torch.int64), ["chart"])


def _scan_fallback(
    point: np.ndarray, tf: np.ndarray, choice: np.ndarray, cand_face: np.ndarray, mesh: Mesh
) -> np.ndarray:
    """(F, 3, C, 2): each corner extended by the affine map of one scan triangle.

    The scan triangle that gave the first corner with a candidate in view c (used where no adjacent
    template triangle helps).
    """
    n_views = cand_face.shape[1]
    f = mesh.triangles.numpy()
    v = mesh.vertices.numpy()
    atlas_uv = mesh.atlas.uv.double().numpy()
    out = np.zeros(tf.shape + (n_views, 2))
    mixed = ~((choice == choice[:, :1]).all(1))
    idx = np.flatnonzero(mixed)
    if len(idx) == 0:
        return out
    faces = cand_face[tf[idx]]  # (S, 3, C)
    first = np.argmax(faces >= 0, axis=1)  # (S, C) the first corner with a face in view c
    donor = np.take_along_axis(faces, first[:, None, :], axis=1)[:, 0]  # (S, C)
    donor = np.where(donor >= 0, donor, 0)
    p = point[tf[idx]]  # (S, 3, 3)
    lam = _plane_barycentric(p[:, :, None, :], v[f[donor]][:, None])  # (S, 3, C, 3)
    out[idx] = np.einsum("sjck,sckd->sjcd", lam, atlas_uv[donor])
    return out
