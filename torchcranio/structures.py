"""The mesh container the library hands out and accepts.

Every mesh torchcranio returns (the synthetic template, a simulated scan, a loaded OBJ) carries
the same attribute names: ``.vertices`` (V, 3), ``.triangles`` (F, 3), ``.landmarks`` (name → vertex
index, or name → (3,) position for scans), ``.regions`` (name → vertex indices) and ``.sym`` (the
symmetric-partner permutation, when the topology is symmetric). :func:`as_mesh` turns what users
pass in (a ``trimesh.Trimesh``, a ``(vertices, triangles)`` tuple, any object with those attributes)
into a :class:`Mesh`.

Frame and units, used everywhere: millimetres; x towards the subject's left, y up, z forward; the
symmetry plane is x = 0; rigid motions act as ``points @ R.T + t``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_finite, check_indices, check_triangles
from torchcranio.errors import MeshError, ShapeError

__all__ = ["Mesh", "as_mesh"]


@dataclass
class Mesh:
    """A triangle mesh with optional landmarks, regions and symmetry.

    Attributes:
        vertices: (V, 3) float tensor, millimetres.
        triangles: (F, 3) int64 tensor of 0-based vertex indices, counter-clockwise seen from
            outside.
        landmarks: name → vertex index (int) or name → (3,) tensor position.
        regions: name → (R,) int64 tensor of vertex indices.
        sym: (V,) int64 permutation with ``sym[sym[i]] == i``, or None.
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    landmarks: dict[str, Any] = field(default_factory=dict)
    regions: dict[str, torch.Tensor] = field(default_factory=dict)
    sym: torch.Tensor | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        return int(self.triangles.shape[0])

    def landmark_positions(self, names: list[str] | None = None) -> torch.Tensor:
        """(L, 3) positions of the named landmarks (all of them when ``names`` is None)."""
        names = list(self.landmarks) if names is None else names
        rows = []
        for n in names:
            if n not in self.landmarks:
                raise MeshError(f"landmark {n!r} is not defined on this mesh")
            v = self.landmarks[n]
            if isinstance(v, (int,)) or (isinstance(v, torch.Tensor) and v.dim() == 0):
                rows.append(self.vertices[int(v)])
            else:
                rows.append(as_tensor(v, f"landmarks[{n!r}]", dtype=self.vertices.dtype))
        return torch.stack(rows) if rows else self.vertices.new_zeros((0, 3))

    def to_trimesh(self) -> Any:
        """A ``trimesh.Trimesh`` copy (float64 vertices), without processing."""
        import trimesh

        return trimesh.Trimesh(
            self.vertices.detach().cpu().double().numpy(),
            self.triangles.cpu().numpy(),
            process=False,
        )


def as_mesh(obj: Any, name: str = "mesh", dtype: torch.dtype | None = None) -> Mesh:
    """Read a :class:`Mesh` from a Mesh, a ``trimesh.Trimesh``, a ``(vertices, triangles)`` tuple,
    or any object with ``.vertices`` and ``.triangles`` (or ``.faces``).

    Validates shapes, finiteness and index range; raises :class:`MeshError` or
    :class:`ShapeError` naming ``name``.
    """
    if isinstance(obj, Mesh):
        src_v, src_f = obj.vertices, obj.triangles
        extra = {"landmarks": obj.landmarks, "regions": obj.regions, "sym": obj.sym}
    elif isinstance(obj, (tuple, list)) and len(obj) == 2:
        src_v, src_f = obj
        extra = {}
    elif hasattr(obj, "vertices") and (hasattr(obj, "triangles") or hasattr(obj, "faces")):
        src_v = obj.vertices
        # trimesh's ``.triangles`` holds corner coordinates (F, 3, 3); its indices are ``.faces``.
        use_faces = hasattr(obj, "faces") and (
            not hasattr(obj, "triangles") or type(obj).__module__.startswith("trimesh")
        )
        src_f = obj.faces if use_faces else obj.triangles
        extra = {k: getattr(obj, k) for k in ("landmarks", "regions", "sym") if hasattr(obj, k)}
    else:
        raise MeshError(
            f"{name}: expected a Mesh, a trimesh.Trimesh, a (vertices, triangles) tuple or an "
            f"object with .vertices and .triangles, got {type(obj).__name__}"
        )
    v = as_tensor(src_v, f"{name}.vertices")
    v = v.to(dtype) if dtype is not None else (v if v.is_floating_point() else v.double())
    if v.dim() != 2 or v.shape[1] != 3:
        raise ShapeError(f"{name}.vertices: expected shape (V, 3), got {tuple(v.shape)}")
    check_finite(v, f"{name}.vertices")
    f = check_triangles(src_f, v.shape[0], f"{name}.triangles")
    raw_landmarks = extra.get("landmarks") or {}
    if not isinstance(raw_landmarks, Mapping):
        raise MeshError(
            f"{name}.landmarks: expected a name → index or name → position mapping, got "
            f"{type(raw_landmarks).__name__}"
        )
    landmarks = dict(raw_landmarks)
    regions_src = extra.get("regions") or {}
    if not isinstance(regions_src, Mapping):
        raise MeshError(
            f"{name}.regions: expected a name → vertex indices mapping, got "
            f"{type(regions_src).__name__}"
        )
    regions = {
        k: check_indices(r, v.shape[0], f"{name}.regions[{k!r}]") for k, r in regions_src.items()
    }
    sym = extra.get("sym")
    sym = None if sym is None else check_indices(sym, v.shape[0], f"{name}.sym")
    return Mesh(v, f, landmarks, regions, sym)
