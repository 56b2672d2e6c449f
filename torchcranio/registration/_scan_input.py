"""How :func:`~torchcranio.registration.register` reads its scans and landmarks.

A scan is a mesh-like object (a :class:`~torchcranio.structures.Mesh`, a ``trimesh.Trimesh``, a
``(vertices, triangles)`` tuple), an object with ``.vertices`` only, or a bare (N, 3) point cloud;
landmarks come from the template's and the scan's ``.landmarks`` or are given matched by order or
by name.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_finite, check_indices
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.structures import Mesh, as_mesh


@dataclass
class _Scan:
    points: torch.Tensor
    triangles: torch.Tensor | None
    landmarks: dict[str, Any]


def _read_scan(obj: Any, name: str) -> _Scan:
    """A scan given as a mesh-like object or a bare (N, 3) point cloud."""
    if isinstance(obj, (torch.Tensor, np.ndarray)):
        p = as_tensor(obj, name)
        p = p if p.is_floating_point() else p.double()
        if p.dim() != 2 or p.shape[1] != 3:
            raise ShapeError(f"{name}: expected an (N, 3) point cloud, got {tuple(p.shape)}")
        check_finite(p, name)
        return _Scan(p, None, {})
    if hasattr(obj, "vertices") and not (hasattr(obj, "triangles") or hasattr(obj, "faces")):
        p = as_tensor(obj.vertices, f"{name}.vertices")
        p = p if p.is_floating_point() else p.double()
        if p.dim() != 2 or p.shape[1] != 3:
            raise ShapeError(f"{name}.vertices: expected (N, 3), got {tuple(p.shape)}")
        check_finite(p, f"{name}.vertices")
        return _Scan(p, None, dict(getattr(obj, "landmarks", None) or {}))
    mesh = as_mesh(_faces_first(obj), name)
    tri = mesh.triangles if mesh.triangles.numel() else None
    return _Scan(mesh.vertices, tri, dict(mesh.landmarks))


def _faces_first(obj: Any) -> Any:
    """A ``trimesh.Trimesh`` as a (vertices, faces) tuple.

    Its ``.triangles`` are (F, 3, 3) corner coordinates, not indices.
    """
    if not isinstance(obj, Mesh) and hasattr(obj, "faces") and hasattr(obj, "vertices"):
        return (obj.vertices, obj.faces)
    return obj


def _is_single_scan(obj: Any) -> bool:
    if isinstance(obj, (torch.Tensor, np.ndarray)):
        return obj.ndim == 2
    if isinstance(obj, tuple) and len(obj) == 2:
        first = obj[0]
        return isinstance(first, (torch.Tensor, np.ndarray)) and first.ndim == 2
    return not isinstance(obj, (list, tuple))


def _template_landmarks(
    template: Mesh, scan: _Scan, template_landmarks: Any, scan_landmarks: Any
) -> tuple[torch.Tensor | None, torch.Tensor | None, list[str] | None]:
    """Matched (L,) template vertex ids, (L, 3) scan positions and their names (when known)."""
    dtype = template.vertices.dtype
    if template_landmarks is None and scan_landmarks is None:
        names = [n for n in template.landmarks if n in scan.landmarks]
        if not names:
            return None, None, None
        ids = torch.tensor([int(template.landmarks[n]) for n in names])
        pos = torch.stack(
            [as_tensor(scan.landmarks[n], f"scan.landmarks[{n!r}]", dtype=dtype) for n in names]
        )
        return ids, pos, names
    if template_landmarks is None or scan_landmarks is None:
        raise ParameterError(
            "template_landmarks and scan_landmarks: give both (matched by order) or neither"
        )
    if isinstance(scan_landmarks, Mapping):
        if not isinstance(template_landmarks, Mapping):
            raise ParameterError(
                "scan_landmarks: a name → position mapping needs template_landmarks as a "
                "name → vertex index mapping"
            )
        names = [n for n in template_landmarks if n in scan_landmarks]
        ids = torch.tensor([int(template_landmarks[n]) for n in names])
        pos = torch.stack(
            [as_tensor(scan_landmarks[n], "scan_landmarks", dtype=dtype) for n in names]
        )
        return check_indices(ids, template.n_vertices, "template_landmarks"), pos, names
    ids = check_indices(template_landmarks, template.n_vertices, "template_landmarks")
    pos = as_tensor(scan_landmarks, "scan_landmarks", dtype=dtype)
    if pos.shape != (ids.numel(), 3):
        raise ShapeError(f"scan_landmarks: expected ({ids.numel()}, 3), got {tuple(pos.shape)}")
    check_finite(pos, "scan_landmarks")
    inv = {int(i): n for n, i in template.landmarks.items()}
    names = [inv.get(int(i)) for i in ids]
    return ids, pos, (names if all(n is not None for n in names) else None)
