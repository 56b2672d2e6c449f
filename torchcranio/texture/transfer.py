"""Colour from a scan into correspondence: per-vertex colours (thesis §4.5, Fig. 4.10 centre).

After registration the deformed template lies on the scan; each of its vertices takes the scan's
colour barycentrically on the closest scan triangle. The UV-map alternative, which keeps the
resolution of the scan's photographs, is :mod:`torchcranio.texture.uvmap`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_finite
from torchcranio.errors import MeshError, ParameterError, ShapeError
from torchcranio.structures import Mesh, TextureAtlas, as_mesh

__all__ = ["transfer_vertex_colors", "sample_atlas"]

_SOURCES = ("auto", "vertex", "atlas")


def _registered_vertices(registered: Any) -> torch.Tensor:
    if hasattr(registered, "vertices") and not isinstance(registered, torch.Tensor):
        registered = registered.vertices
    v = as_tensor(registered, "registered")
    if v.dim() != 2 or v.shape[1] != 3:
        raise ShapeError(f"registered: expected (V, 3) vertices, got {tuple(v.shape)}")
    v = v if v.is_floating_point() else v.double()
    check_finite(v, "registered")
    return v


def _scan_mesh(scan: Any) -> Mesh:
    mesh = as_mesh(scan, "scan", dtype=torch.float64)
    if mesh.colors is None and mesh.atlas is None:
        raise MeshError(
            "scan: has neither per-vertex colours (.colors) nor a texture atlas (.atlas)"
        )
    return mesh


def _closest(points: torch.Tensor, mesh: Mesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest scan triangle, barycentric coordinates and point of each query (numpy)."""
    from torchcranio.geometry.distance import point_to_surface

    used = torch.unique(mesh.triangles)
    if used.numel() == 0:
        raise MeshError("scan: has no triangles")
    proj = point_to_surface(points.double(), mesh.vertices, mesh.triangles)
    return proj.triangle.numpy(), proj.barycentric.numpy(), proj.point.numpy()


def sample_atlas(
    atlas: TextureAtlas, view: np.ndarray, uv: np.ndarray, backend: str = "torch"
) -> np.ndarray:
    """Bilinear colours of an atlas at (view, UV) pairs.

    Args:
        atlas: the texture atlas.
        view: (P,) int view ids.
        uv: (P, 2) UVs in those views.
        backend: ``"torch"`` (``grid_sample``) or ``"opencv"`` (``cv2.remap``).

    Returns:
        (P, 3) float32 colours.
    """
    from torchcranio.rendering.raster import sample_image

    out = np.zeros((len(view), 3), np.float32)
    for c in np.unique(view):
        sel = np.flatnonzero(view == c)
        image = atlas.images[int(c)].to(torch.float32)
        if backend == "opencv":
            import cv2

            h, w = image.shape[:2]
            # remap's maps are images (each side < 32767): lay the points out in rows of 1024.
            n = len(sel)
            rows = -(-n // 1024)
            mx = np.zeros(rows * 1024, np.float32)
            my = np.zeros(rows * 1024, np.float32)
            mx[:n] = uv[sel, 0] * w - 0.5
            my[:n] = (1.0 - uv[sel, 1]) * h - 0.5
            src = np.ascontiguousarray(image.numpy())
            got = cv2.remap(
                src,
                mx.reshape(rows, 1024),
                my.reshape(rows, 1024),
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_REPLICATE,
            )
            out[sel] = got.reshape(-1, 3)[:n]
        else:
            out[sel] = sample_image(image, torch.from_numpy(uv[sel])).numpy()
    return out


def transfer_vertex_colors(registered: Any, scan: Any, source: str = "auto") -> torch.Tensor:
    """The scan's colour at each registered vertex: a per-vertex texture (thesis §4.5).

    Each vertex takes the colour of its closest point on the scan surface: the barycentric
    blend of the closest triangle's vertex colours, or the atlas sampled at the barycentric
    blend of that triangle's corner UVs.

    Args:
        registered: (V, 3) float tensor (or a mesh), the template registered to the scan, in the
            scan's frame, millimetres.
        scan: a mesh with ``.colors`` (N, 3) and/or ``.atlas`` (e.g. a
            :func:`torchcranio.synthetic.scan`, or a textured OBJ / coloured PLY read by
            :func:`torchcranio.io.load_mesh`).
        source: ``"vertex"``, ``"atlas"`` or ``"auto"`` (vertex colours when present).

    Returns:
        (V, 3) RGB in [0, 1], in the dtype of ``registered``.

    Example:
        >>> from torchcranio.synthetic import population, scan
        >>> pop = population(1, resolution=12)
        >>> s = scan(pop.vertices[0], max_rotation_deg=0, max_translation_mm=0, atlas_size=0)
        >>> transfer_vertex_colors(pop.vertices[0], s).shape
        torch.Size([1423, 3])
    """
    if source not in _SOURCES:
        raise ParameterError(f"source: expected one of {_SOURCES}, got {source!r}")
    v = _registered_vertices(registered)
    mesh = _scan_mesh(scan)
    use_atlas = source == "atlas" or (source == "auto" and mesh.colors is None)
    if use_atlas and mesh.atlas is None:
        raise MeshError("scan: source='atlas' but the scan has no texture atlas")
    if not use_atlas and mesh.colors is None:
        raise MeshError("scan: source='vertex' but the scan has no per-vertex colours")
    tri, bary, _ = _closest(v, mesh)
    if use_atlas:
        atlas = mesh.atlas
        uv = (atlas.uv.double().numpy()[tri] * bary[:, :, None]).sum(1)
        rgb = sample_atlas(atlas, atlas.view.numpy()[tri], uv)
    else:
        corners = mesh.colors.double().numpy()[mesh.triangles.numpy()[tri]]
        rgb = (corners * bary[:, :, None]).sum(1)
    return torch.from_numpy(np.clip(rgb, 0.0, 1.0)).to(v.dtype)
