"""Face and vertex normals of triangle meshes, batched over shapes that share one topology.

Vertex normals are area-weighted: each vertex sums the cross products ``(b − a) × (c − a)`` of its
triangles (twice the area times the unit normal) before normalising, the "area" weighting of
libigl's ``per_vertex_normals``. Triangles are counter-clockwise seen from outside, so normals
point outwards.
"""

from __future__ import annotations

from typing import Any

import torch

from torchcranio._checks import check_points
from torchcranio.geometry._common import check_triangles

__all__ = ["face_normals", "vertex_normals"]


def _face_cross(v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    a, b, c = v[:, f[:, 0]], v[:, f[:, 1]], v[:, f[:, 2]]
    return torch.linalg.cross(b - a, c - a, dim=-1)


def _unit(x: torch.Tensor) -> torch.Tensor:
    # Zero vectors (degenerate faces, isolated vertices) stay zero instead of becoming NaN.
    n = x.norm(dim=-1, keepdim=True)
    return x / torch.where(n > 0, n, torch.ones_like(n))


def face_normals(vertices: Any, triangles: Any, normalized: bool = True) -> torch.Tensor:
    """Normals of the triangles.

    Args:
        vertices: (V, 3) or (B, V, 3) float tensor, millimetres.
        triangles: (F, 3) int64 vertex indices, shared by the batch.
        normalized: unit normals (True) or ``(b − a) × (c − a)``, whose length is twice the area.

    Returns:
        (F, 3) or (B, F, 3); zero for zero-area triangles.
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    f = check_triangles(triangles, v.shape[1], device=v.device)
    n = _face_cross(v, f)
    n = _unit(n) if normalized else n
    return n if batched else n[0]


def vertex_normals(vertices: Any, triangles: Any) -> torch.Tensor:
    """Area-weighted unit vertex normals.

    Args:
        vertices: (V, 3) or (B, V, 3) float tensor, millimetres.
        triangles: (F, 3) int64 vertex indices, shared by the batch.

    Returns:
        (V, 3) or (B, V, 3) unit normals (zero for vertices no triangle uses); differentiable.

    Example:
        >>> n = vertex_normals(meshes, template.triangles)  # (B, V, 3)
        >>> n.shape
        torch.Size([12, 1423, 3])
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    f = check_triangles(triangles, v.shape[1], device=v.device)
    fn = _face_cross(v, f)  # (B, F, 3)
    acc = torch.zeros_like(v)
    for k in range(3):
        acc = acc.index_add(1, f[:, k], fn)
    n = _unit(acc)
    return n if batched else n[0]
