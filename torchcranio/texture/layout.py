"""The template's UV layout: an ear-aware unwrap into charts, each flattened conformally.

Charts (for the synthetic head template, from its regions): the face (face, eyes, nose and mouth
regions), each ear, and the rest of the head split at the mid-sagittal plane into a left and a
right side (cranium and neck; the ear leaves a hole in it). Every connected piece is flattened by
least-squares conformal maps (Lévy et al., "Least squares conformal maps for automatic texture
atlas generation", SIGGRAPH 2002), with a free boundary and two pinned vertices fixing the
similarity, then relaxed by as-rigid-as-possible iterations (Liu et al., SGP 2008), which keep
texels nearly square and even out the conformal map's area distortion. Each chart is scaled to
its surface area times a texel-density factor (face and ears get ``detail`` times the linear
density of the rest), turned to its principal axes, and the charts are shelf-packed into the
unit square with a gutter that leaves room for seam dilation.

UVs are per triangle corner (F, 3, 2) in [0, 1], u to the right and v up (OBJ convention);
triangles are counter-clockwise in UV as on the surface.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import splu

from torchcranio.errors import MeshError, ParameterError
from torchcranio.structures import as_mesh

__all__ = ["UVLayout", "lscm", "template_uv_layout", "HEAD_CHARTS", "uv_stretch"]

# Chart name → template regions (the synthetic head's REGION_NAMES); "side" charts are split
# into a left ("_l") and right ("_r") half at x = 0.
HEAD_CHARTS: dict[str, tuple[str, ...]] = {
    "face": ("face", "eyes", "nose", "mouth"),
    "ear_l": ("ear_l",),
    "ear_r": ("ear_r",),
    "side": ("cranium", "neck"),
}


@dataclass
class UVLayout:
    """A UV layout of a triangle mesh.

    Attributes:
        triangles: (F, 3) int64, the mesh's triangles.
        uv: (F, 3, 2) float64 per-corner UVs in [0, 1] (u right, v up).
        chart: (F,) int64 chart index of each triangle.
        chart_names: the name of each chart.
    """

    triangles: torch.Tensor
    uv: torch.Tensor
    chart: torch.Tensor
    chart_names: list[str]
    _cache: dict[Any, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_charts(self) -> int:
        """Number of charts."""
        return len(self.chart_names)


def _local_frames(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each triangle's corners in its own plane: (F, 3, 2) and its doubled area (F,)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    e1 = b - a
    len1 = np.linalg.norm(e1, axis=1)
    x_axis = e1 / np.maximum(len1, 1e-30)[:, None]
    n = np.cross(e1, c - a)
    n /= np.maximum(np.linalg.norm(n, axis=1), 1e-30)[:, None]
    y_axis = np.cross(n, x_axis)
    local = np.zeros((len(f), 3, 2))
    local[:, 1, 0] = len1
    local[:, 2, 0] = ((c - a) * x_axis).sum(1)
    local[:, 2, 1] = ((c - a) * y_axis).sum(1)
    return local, local[:, 1, 0] * local[:, 2, 1]


def lscm(vertices: Any, triangles: Any, pins: Sequence[int], pin_uv: Any) -> np.ndarray:
    """Least-squares conformal map of a disk-like mesh (Lévy et al. 2002).

    Minimises ``Σ_T area_T |∂U/∂z̄|²`` over per-vertex U = u + i v, the deviation of each triangle's
    linear map from a conformal (holomorphic) one, with the ``pins`` held at ``pin_uv``.

    Args:
        vertices: (N, 3) float array.
        triangles: (F, 3) int array, every vertex used.
        pins: at least two vertex indices.
        pin_uv: (len(pins), 2) their UVs.

    Returns:
        (N, 2) float64 UVs.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(triangles, dtype=np.int64)
    pins = np.asarray(pins, dtype=np.int64)
    pin_uv = np.asarray(pin_uv, dtype=np.float64).reshape(len(pins), 2)
    if len(np.unique(pins)) < 2:
        raise ParameterError("pins: expected at least two distinct vertices")
    n, m = len(v), len(f)
    local, dbl = _local_frames(v, f)
    w = np.zeros((m, 3), complex)
    for j in range(3):
        k, l_ = (j + 1) % 3, (j + 2) % 3
        w[:, j] = (local[:, k, 0] - local[:, l_, 0]) + 1j * (local[:, k, 1] - local[:, l_, 1])
    w /= np.sqrt(np.maximum(np.abs(dbl), 1e-30))[:, None]
    rows = np.repeat(np.arange(m), 3)
    cols = f.reshape(-1)
    re, im = w.real.reshape(-1), w.imag.reshape(-1)
    # Real form of Σ W_j U_j: rows [Re; Im] over unknowns [u; v].
    a = sp.coo_matrix(
        (
            np.concatenate([re, -im, im, re]),
            (
                np.concatenate([rows, rows, rows + m, rows + m]),
                np.concatenate([cols, cols + n, cols, cols + n]),
            ),
        ),
        shape=(2 * m, 2 * n),
    ).tocsc()
    fixed = np.concatenate([pins, pins + n])
    free = np.setdiff1d(np.arange(2 * n), fixed)
    x_fixed = np.concatenate([pin_uv[:, 0], pin_uv[:, 1]])
    a_free, a_fixed = a[:, free], a[:, fixed]
    lhs = (a_free.T @ a_free).tocsc()
    rhs = -(a_free.T @ (a_fixed @ x_fixed))
    x = np.empty(2 * n)
    x[fixed] = x_fixed
    x[free] = splu(lhs).solve(rhs)
    return np.stack([x[:n], x[n:]], 1)


def _arap(v: np.ndarray, f: np.ndarray, uv: np.ndarray, iterations: int) -> np.ndarray:
    """As-rigid-as-possible refinement of a parameterisation.

    Liu et al., "A local/global approach to mesh parameterization", SGP 2008: alternately the
    closest rotation of each triangle's map and a cotangent-Laplacian solve. Trades LSCM's area
    distortion for a balance of area and angle distortion.
    """
    n = len(v)
    local, _ = _local_frames(v, f)
    cot = np.zeros((len(f), 3))
    for j in range(3):
        a, b = local[:, (j + 1) % 3] - local[:, j], local[:, (j + 2) % 3] - local[:, j]
        cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
        cot[:, j] = (a * b).sum(1) / np.maximum(np.abs(cross), 1e-30)
    cot = np.clip(cot, 1e-3, None)  # obtuse corners would break the solve's definiteness
    # Edge (j+1, j+2) of each triangle has the weight of the corner j opposite it.
    ei = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    ek = np.concatenate([f[:, 2], f[:, 0], f[:, 1]])
    w = np.concatenate([cot[:, 0], cot[:, 1], cot[:, 2]])
    lap = sp.coo_matrix(
        (
            np.concatenate([w, w, -w, -w]),
            (np.concatenate([ei, ek, ei, ek]), np.concatenate([ei, ek, ek, ei])),
        ),
        shape=(n, n),
    ).tolil()
    lap[0, :] = 0.0
    lap[0, 0] = 1.0
    solve = splu(lap.tocsc()).solve
    dx = np.stack(
        [local[:, 1] - local[:, 2], local[:, 2] - local[:, 0], local[:, 0] - local[:, 1]], 1
    )
    for _ in range(iterations):
        du = np.stack(
            [uv[f[:, 1]] - uv[f[:, 2]], uv[f[:, 2]] - uv[f[:, 0]], uv[f[:, 0]] - uv[f[:, 1]]], 1
        )
        cov = np.einsum("fj,fja,fjb->fab", cot, dx, du)
        u_, _, vt = np.linalg.svd(cov)
        rot = np.swapaxes(vt, 1, 2) @ np.swapaxes(u_, 1, 2)
        bad = np.linalg.det(rot) < 0
        u_[bad, :, 1] *= -1.0
        rot[bad] = np.swapaxes(vt[bad], 1, 2) @ np.swapaxes(u_[bad], 1, 2)
        rx = np.einsum("fab,fjb->fja", rot, dx) * cot[:, :, None]  # (F, 3, 2)
        rhs = np.zeros((n, 2))
        for j, (i, k) in enumerate(((1, 2), (2, 0), (0, 1))):
            np.add.at(rhs, f[:, i], rx[:, j])
            np.add.at(rhs, f[:, k], -rx[:, j])
        rhs[0] = uv[0]
        uv = np.stack([solve(rhs[:, 0]), solve(rhs[:, 1])], 1)
    return uv


def _far_pair(v: np.ndarray) -> tuple[int, int]:
    centred = v - v.mean(0)
    axis = np.linalg.svd(centred, full_matrices=False)[2][0]
    s = centred @ axis
    return int(np.argmin(s)), int(np.argmax(s))


def _flatten(v: np.ndarray, f: np.ndarray, arap: int) -> np.ndarray:
    """(F, 3, 2) per-corner UVs of one connected chart, area-true (mm) and counter-clockwise.

    LSCM, then ``arap`` ARAP iterations when they leave no triangle flipped.
    """
    used, local_f = np.unique(f, return_inverse=True)
    local_f = local_f.reshape(-1, 3)
    pv = v[used]
    i, j = _far_pair(pv)
    d = float(np.linalg.norm(pv[i] - pv[j]))
    uv = lscm(pv, local_f, [i, j], [[0.0, 0.0], [d, 0.0]])
    if _signed_areas(uv[local_f]).sum() < 0:
        uv[:, 0] *= -1.0
    if arap > 0:
        refined = _arap(pv, local_f, uv, arap)
        if (_signed_areas(refined[local_f]) > 0).sum() >= (_signed_areas(uv[local_f]) > 0).sum():
            uv = refined
    corners = uv[local_f]
    signed = _signed_areas(corners)
    if signed.sum() < 0:
        corners[..., 0] *= -1.0
        signed = -signed
    a3 = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    corners *= np.sqrt(a3.sum() / max(abs(signed.sum()), 1e-30))
    # Principal axes: the longer side along u.
    pts = corners.reshape(-1, 2)
    mean = pts.mean(0)
    _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
    rot = vt if np.linalg.det(vt) > 0 else vt * np.array([[1.0], [-1.0]])
    return (corners - mean) @ rot.T


def _signed_areas(corners: np.ndarray) -> np.ndarray:
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _components(f: np.ndarray, n: int) -> np.ndarray:
    """Connected-component label of each triangle (vertex-sharing connectivity)."""
    m = len(f)
    rows = np.repeat(np.arange(m), 3)
    inc = sp.coo_matrix((np.ones(3 * m), (rows, f.reshape(-1))), shape=(m, n)).tocsr()
    _, label = connected_components(inc @ inc.T, directed=False)
    return label


def _pack(charts: list[np.ndarray], padding: float) -> list[np.ndarray]:
    """Shelf-pack charts (each (F_c, 3, 2)) into [0, 1]²; returns them moved and scaled."""
    boxes = []
    for c in charts:
        pts = c.reshape(-1, 2)
        boxes.append((pts.min(0), pts.max(0) - pts.min(0)))
    total = sum(float(s[0] * s[1]) for _, s in boxes)
    gap = padding * np.sqrt(total)
    order = sorted(range(len(charts)), key=lambda i: -boxes[i][1][1])
    best = None
    widest = max(float(s[0]) for _, s in boxes)
    for factor in np.linspace(0.8, 2.0, 25):
        width = max(widest, factor * np.sqrt(total))
        x = y = shelf = 0.0
        places = {}
        for i in order:
            w, h = boxes[i][1]
            if x > 0 and x + w > width:
                x, y, shelf = 0.0, y + shelf + gap, 0.0
            places[i] = (x, y)
            x += w + gap
            shelf = max(shelf, h)
        extent = max(max(places[i][0] + boxes[i][1][0] for i in order), y + shelf)
        if best is None or extent < best[0]:
            best = (extent, places)
    extent, places = best
    scale = (1.0 - 2 * gap / (extent + 2 * gap)) / extent
    offset = gap / (extent + 2 * gap)
    out = []
    for i, c in enumerate(charts):
        lo = boxes[i][0]
        out.append(((c - lo) + np.asarray(places[i])) * scale + offset)
    return out


def _chart_labels(mesh: Any, charts: Mapping[str, Sequence[str]]) -> tuple[np.ndarray, list[str]]:
    """Per-triangle chart names from the mesh's regions (majority vote of the corners)."""
    v = mesh.vertices.detach().cpu().double().numpy()
    f = mesh.triangles.cpu().numpy()
    label = np.full(len(v), -1)
    names: list[str] = []
    for name, regions in charts.items():
        missing = [r for r in regions if r not in mesh.regions]
        if missing:
            raise ParameterError(
                f"charts[{name!r}]: the mesh has no region(s) {missing}; it has "
                f"{sorted(mesh.regions)}"
            )
        for r in regions:
            label[mesh.regions[r].cpu().numpy()] = len(names)
        names.append(name)
    if (label < 0).any():
        raise MeshError(f"charts: {int((label < 0).sum())} vertices belong to no chart's regions")
    corner = label[f]
    tri = np.where(corner[:, 1] == corner[:, 2], corner[:, 1], corner[:, 0])
    # Split the "side" chart at x = 0 into left and right halves.
    out_names: list[str] = []
    out = np.empty(len(f), np.int64)
    x = v[f].mean(1)[:, 0]
    for k, name in enumerate(names):
        if name == "side":
            out[(tri == k) & (x >= 0)] = len(out_names)
            out[(tri == k) & (x < 0)] = len(out_names) + 1
            out_names += ["side_l", "side_r"]
        else:
            out[tri == k] = len(out_names)
            out_names.append(name)
    return out, out_names


def template_uv_layout(
    template: Any,
    charts: Mapping[str, Sequence[str]] | None = None,
    detail: float = 1.6,
    padding: float = 0.01,
    arap: int = 10,
) -> UVLayout:
    """The ear-aware UV layout of a head template (see the module docstring).

    Args:
        template: a mesh ((V, 3) vertices, (F, 3) triangles) with ``regions`` (the synthetic
            :class:`HeadTemplate`, or any mesh with the regions named by ``charts``).
        charts: chart name → region names (default :data:`HEAD_CHARTS`; a chart named "side" is
            split at x = 0). Each connected piece of a chart becomes a chart of its own.
        detail: linear texel-density factor of the face and ear charts relative to the sides.
        padding: gutter between charts, as a fraction of the packed side.
        arap: as-rigid-as-possible iterations after LSCM (0: conformal only); they even out
            LSCM's area distortion on the protruding nose and ears.

    Returns:
        :class:`UVLayout`.
    """
    mesh = as_mesh(template, "template")
    if not (np.isfinite(detail) and detail > 0):
        raise ParameterError(f"detail: expected a positive factor, got {detail!r}")
    if not 0 <= padding < 0.2:
        raise ParameterError(f"padding: expected a fraction in [0, 0.2), got {padding!r}")
    v = mesh.vertices.detach().cpu().double().numpy()
    f = mesh.triangles.cpu().numpy()
    label, names = _chart_labels(mesh, HEAD_CHARTS if charts is None else charts)
    pieces, piece_faces, piece_names = [], [], []
    for k, name in enumerate(names):
        ids = np.flatnonzero(label == k)
        if len(ids) == 0:
            continue
        comp = _components(f[ids], len(v))
        for c in np.unique(comp):
            sel = ids[comp == c]
            uv = _flatten(v, f[sel], int(arap))
            if not name.startswith("side"):
                uv = uv * float(detail)
            pieces.append(uv)
            piece_faces.append(sel)
            piece_names.append(name if c == comp.min() else f"{name}.{int(c)}")
    packed = _pack(pieces, float(padding))
    uv_all = np.zeros((len(f), 3, 2))
    chart = np.zeros(len(f), np.int64)
    for i, (sel, uv) in enumerate(zip(piece_faces, packed)):
        uv_all[sel] = uv
        chart[sel] = i
    return UVLayout(
        triangles=mesh.triangles.clone(),
        uv=torch.from_numpy(uv_all),
        chart=torch.from_numpy(chart),
        chart_names=piece_names,
    )


def uv_stretch(vertices: Any, layout: UVLayout) -> dict[str, np.ndarray]:
    """Per-triangle distortion of a layout: singular values of each triangle's UV → surface map.

    Returns:
        ``"sigma"``: (F, 2) singular values (mm on the surface per UV unit, largest first);
        ``"anisotropy"``: (F,) their ratio (1 for a conformal triangle);
        ``"area_ratio"``: (F,) surface area per UV area, normalised to a median of 1 per chart;
        ``"flipped"``: (F,) bool, triangles reversed in UV.
    """
    v = torch.as_tensor(vertices).detach().cpu().double().numpy()
    f = layout.triangles.cpu().numpy()
    uv = layout.uv.cpu().numpy()
    local, dbl = _local_frames(v, f)
    p = np.stack([local[:, 1] - local[:, 0], local[:, 2] - local[:, 0]], 2)  # (F, 2, 2)
    q = np.stack([uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]], 2)
    det_q = q[:, 0, 0] * q[:, 1, 1] - q[:, 0, 1] * q[:, 1, 0]
    ok = np.abs(det_q) > 1e-300
    jac = np.zeros_like(p)
    jac[ok] = p[ok] @ np.linalg.inv(q[ok])
    sigma = np.linalg.svd(jac, compute_uv=False)
    area = np.abs(dbl) / np.maximum(np.abs(det_q), 1e-300)
    chart = layout.chart.cpu().numpy()
    ratio = np.empty_like(area)
    for c in np.unique(chart):
        sel = chart == c
        ratio[sel] = area[sel] / np.median(area[sel])
    return {
        "sigma": sigma,
        "anisotropy": sigma[:, 0] / np.maximum(sigma[:, 1], 1e-300),
        "area_ratio": ratio,
        "flipped": det_q <= 0,
    }
