"""Mesh checks and cleaning.

Duplicate and unreferenced vertices, degenerate, duplicate and flipped triangles, non-manifold
edges.

:func:`check_mesh` inspects a mesh and returns a :class:`MeshReport`; with ``fix=True`` the
report also carries the repaired mesh and the maps from old to new vertex and triangle indices
(so landmarks and per-vertex data can follow). Repairs: merge duplicate vertices, drop
degenerate and repeated triangles, make the orientation consistent across every manifold edge
(outwards for closed parts, by majority for open ones) and drop unreferenced vertices.
Non-manifold edges (shared by more than two triangles) and non-orientable parts cannot be
repaired without guessing which triangles are wrong, so they are reported and, with
``strict=True``, raise :class:`~torchcranio.errors.MeshError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.spatial import cKDTree

from torchcranio.errors import MeshError, ParameterError
from torchcranio.structures import Mesh, as_mesh

__all__ = ["MeshReport", "check_mesh"]


@dataclass
class MeshReport:
    """What :func:`check_mesh` found (counts refer to the input mesh).

    Attributes:
        n_vertices, n_triangles: sizes of the input.
        duplicate_vertices: vertices that coincide (within ``tol``) with an earlier one.
        unreferenced_vertices: vertices no triangle uses (after merging duplicates).
        degenerate_triangles: triangles with a repeated vertex or an area ≤ ``area_tol``.
        duplicate_triangles: triangles over the same three vertices as an earlier one.
        flipped_triangles: triangles whose orientation disagrees with their part's consistent
            orientation (outward for closed parts, the majority for open ones).
        non_manifold_edges: edges shared by more than two triangles.
        non_orientable_edges: manifold edges left inconsistent because a part is non-orientable.
        boundary_edges: edges with a single triangle (information only, not a problem).
        n_components: connected parts (through shared edges).
        mesh: the repaired :class:`~torchcranio.Mesh` when ``fix=True``, else the input.
        vertex_map: (V_in,) int64, new index of each input vertex or −1 if removed (identity
            when not fixed).
        triangle_map: (F_out,) int64, input index of each output triangle.
        fixed: whether ``mesh`` is the repaired one.
    """

    n_vertices: int
    n_triangles: int
    duplicate_vertices: int = 0
    unreferenced_vertices: int = 0
    degenerate_triangles: int = 0
    duplicate_triangles: int = 0
    flipped_triangles: int = 0
    non_manifold_edges: int = 0
    non_orientable_edges: int = 0
    boundary_edges: int = 0
    n_components: int = 0
    mesh: Mesh | None = None
    vertex_map: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    triangle_map: torch.Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.long))
    fixed: bool = False

    _FIXABLE: ClassVar[tuple[str, ...]] = (
        "duplicate_vertices",
        "unreferenced_vertices",
        "degenerate_triangles",
        "duplicate_triangles",
        "flipped_triangles",
    )
    _UNFIXABLE: ClassVar[tuple[str, ...]] = ("non_manifold_edges", "non_orientable_edges")

    def problems(self) -> list[str]:
        """Readable lines, one per kind of problem found in the input."""
        return [
            f"{getattr(self, k)} {k.replace('_', ' ')}"
            for k in self._FIXABLE + self._UNFIXABLE
            if getattr(self, k)
        ]

    @property
    def ok(self) -> bool:
        """True when the input had no problem at all."""
        return not self.problems()

    @property
    def repairable(self) -> bool:
        """True when ``fix=True`` leaves a valid mesh (no non-manifold or non-orientable edge)."""
        return not any(getattr(self, k) for k in self._UNFIXABLE)

    def raise_if_invalid(self, name: str = "mesh") -> None:
        """Raise :class:`MeshError` listing the problems (the unfixable ones only, if fixed)."""
        if self.fixed:
            bad = [
                p
                for p in self.problems()
                if any(p.endswith(k.replace("_", " ")) for k in self._UNFIXABLE)
            ]
        else:
            bad = self.problems()
        if bad:
            hint = "" if self.fixed else "; check_mesh(..., fix=True) repairs the fixable ones"
            raise MeshError(f"{name}: invalid mesh: " + ", ".join(bad) + hint)


def _merge_vertices(v: np.ndarray, tol: float) -> tuple[np.ndarray, int]:
    """Representative index for each vertex (the first of its coincident group)."""
    n = len(v)
    if tol == 0:
        _, first, inverse = np.unique(v, axis=0, return_index=True, return_inverse=True)
        rep = first[inverse.reshape(-1)]
    else:
        pairs = cKDTree(v).query_pairs(tol, output_type="ndarray")
        graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, label = connected_components(graph, directed=False)
        first = np.full(label.max() + 1 if n else 0, n, dtype=np.int64)
        np.minimum.at(first, label, np.arange(n))
        rep = first[label]
    return rep, int((rep != np.arange(n)).sum())


def _orientation(f: np.ndarray, v: np.ndarray):
    """Which triangles to flip for a consistent (outward / majority) orientation.

    Returns (flip mask (F,), non-manifold edge count, non-orientable edge count, boundary edge
    count, number of components).
    """
    n_f = len(f)
    fe = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1).reshape(-1, 2)
    face_of = np.repeat(np.arange(n_f), 3)
    key = np.sort(fe, axis=1)
    _, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    non_manifold = int((count > 2).sum())
    boundary = int((count == 1).sum())
    # Pairs of face-edges on manifold interior edges.
    on2 = count[inverse] == 2
    idx = np.flatnonzero(on2)
    idx = idx[np.argsort(inverse[idx], kind="stable")]
    a, b = idx[0::2], idx[1::2]
    # Same direction along the shared edge means one of the two triangles must flip.
    rel = (fe[a, 0] == fe[b, 0]).astype(np.int8)
    fa, fb = face_of[a], face_of[b]
    graph = sp.coo_matrix((np.ones(len(a)), (fa, fb)), shape=(n_f, n_f)).tocsr()
    n_comp, label = connected_components(graph, directed=False)
    # Look-up of rel for a face pair, through a sorted pair code.
    code = np.minimum(fa, fb) * n_f + np.maximum(fa, fb)
    sort = np.argsort(code)
    code, rel_sorted = code[sort], rel[sort]
    parity = np.zeros(n_f, dtype=np.int8)
    for start in np.unique(label, return_index=True)[1]:
        order, pred = breadth_first_order(graph, int(start), directed=False)
        if len(order) < 2:
            continue
        child = order[1:]
        parent = pred[child]
        r = rel_sorted[
            np.searchsorted(code, np.minimum(parent, child) * n_f + np.maximum(parent, child))
        ]
        # Parents come before their children in BFS order: propagate the parity in one pass.
        par = parity.tolist()
        for c, p, x in zip(child.tolist(), parent.tolist(), r.tolist()):
            par[c] = par[p] ^ x
        parity = np.asarray(par, dtype=np.int8)
    bad = int((parity[fa] ^ parity[fb] != rel).sum())
    # Per component: outward if closed (positive signed volume), else keep the majority.
    comp_boundary = np.zeros(n_comp, dtype=bool)
    comp_boundary[label[face_of[count[inverse] != 2]]] = True
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = np.einsum("ij,ij->i", p0, np.cross(p1, p2)) * np.where(parity == 1, -1.0, 1.0)
    comp_vol = np.bincount(label, weights=vol, minlength=n_comp)
    n_odd = np.bincount(label, weights=parity, minlength=n_comp)
    n_all = np.bincount(label, minlength=n_comp)
    flip_comp = np.where(comp_boundary, n_odd > n_all - n_odd, comp_vol < 0)
    flip = (parity == 1) ^ flip_comp[label]
    return flip, non_manifold, bad, boundary, n_comp


def check_mesh(
    mesh: Any,
    fix: bool = False,
    strict: bool = False,
    tol: float = 0.0,
    area_tol: float = 0.0,
    name: str = "mesh",
) -> MeshReport:
    """Inspect a triangle mesh and optionally repair it.

    Args:
        mesh: a :class:`~torchcranio.Mesh`, ``trimesh.Trimesh``, ``(vertices, triangles)`` tuple
            or any object with ``.vertices`` and ``.triangles``.
        fix: return the repaired mesh in ``report.mesh`` (see the module docstring).
        strict: raise :class:`MeshError` if problems remain: any problem when ``fix=False``,
            non-manifold or non-orientable edges when ``fix=True``.
        tol: vertices closer than this (millimetres) count as duplicates; 0 means identical.
        area_tol: triangles with an area ≤ this (square millimetres) count as degenerate.
        name: how the mesh is called in error messages.

    Returns:
        :class:`MeshReport`.

    Example:
        >>> report = check_mesh(scan, fix=True)
        >>> clean = report.mesh
        >>> report.problems()
        []
    """
    if tol < 0 or area_tol < 0:
        raise ParameterError(f"tol, area_tol: expected >= 0, got {tol} and {area_tol}")
    m = as_mesh(mesh, name)
    v = m.vertices.detach().cpu().double().numpy()
    f0 = m.triangles.cpu().numpy()
    n_v, n_f = len(v), len(f0)
    report = MeshReport(n_vertices=n_v, n_triangles=n_f)

    rep, report.duplicate_vertices = _merge_vertices(v, tol) if n_v else (np.zeros(0, int), 0)
    f = rep[f0] if n_f else f0
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    degenerate = repeated | (area <= area_tol)
    report.degenerate_triangles = int(degenerate.sum())
    keep = ~degenerate
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    unique_mask = np.zeros(n_f, dtype=bool)
    unique_mask[first] = True
    dup = keep & ~unique_mask
    # A triangle repeated only after a degenerate copy was dropped still counts once.
    report.duplicate_triangles = int(dup.sum())
    keep &= unique_mask
    kept = np.flatnonzero(keep)
    fk = f[kept]
    used = np.zeros(n_v, dtype=bool)
    used[fk.reshape(-1)] = True
    report.unreferenced_vertices = int((~used & (rep == np.arange(n_v))).sum())
    if len(fk):
        flip, nm, bad, boundary, n_comp = _orientation(fk, v)
    else:
        flip, nm, bad, boundary, n_comp = np.zeros(0, bool), 0, 0, 0, 0
    report.flipped_triangles = int(flip.sum())
    report.non_manifold_edges = nm
    report.non_orientable_edges = bad
    report.boundary_edges = boundary
    report.n_components = n_comp

    if fix:
        fk = fk.copy()
        fk[flip] = fk[flip][:, [0, 2, 1]]
        new_index = np.full(n_v, -1, dtype=np.int64)
        new_index[used] = np.arange(int(used.sum()))
        vmap = new_index[rep]
        vmap[~used[rep]] = -1
        vt = m.vertices[torch.from_numpy(np.flatnonzero(used))]
        ft = torch.from_numpy(new_index[fk].astype(np.int64)).reshape(-1, 3)
        landmarks = {}
        for k, val in m.landmarks.items():
            if isinstance(val, int) or (isinstance(val, torch.Tensor) and val.dim() == 0):
                if vmap[int(val)] >= 0:
                    landmarks[k] = int(vmap[int(val)])
            else:
                landmarks[k] = val
        regions = {}
        vm = torch.from_numpy(vmap)
        for k, r in m.regions.items():
            mapped = vm[r]
            regions[k] = torch.unique(mapped[mapped >= 0])
        report.mesh = Mesh(vt, ft, landmarks, regions, None)
        report.vertex_map = vm
        report.triangle_map = torch.from_numpy(kept.astype(np.int64))
        report.fixed = True
    else:
        report.mesh = m
        report.vertex_map = torch.arange(n_v)
        report.triangle_map = torch.arange(n_f)
    if strict:
        report.raise_if_invalid(name)
    return report
