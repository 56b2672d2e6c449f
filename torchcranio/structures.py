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

__all__ = ["Mesh", "TextureAtlas", "as_mesh"]


@dataclass
class TextureAtlas:
    """Texture images of a mesh and where each triangle corner lies in them.

    A multi-camera scanner gives one image per camera view; a textured OBJ gives one image.
    Each triangle takes its colour from one view, through its corners' UV coordinates.

    Attributes:
        images: (C, H, W, 3) float tensor, RGB in [0, 1], one image per view.
        uv: (F, 3, 2) float tensor, the UV coordinates of each triangle corner in its view's
            image: u from the left edge, v from the bottom edge, both in [0, 1] (OBJ convention).
        view: (F,) int64 tensor, the view (image) each triangle is textured from.
        gains: (C, 3) per-view illumination gain (RGB) when known (synthetic scans), else None.
    """

    images: torch.Tensor
    uv: torch.Tensor
    view: torch.Tensor
    gains: torch.Tensor | None = None

    @property
    def n_views(self) -> int:
        """Number of views C."""
        return int(self.images.shape[0])

    def tiled(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The views side by side in one image, and every corner's UV in it.

        Returns:
            image: (H, C·W, 3) float tensor; uv: (F, 3, 2) coordinates into it.
        """
        c, h, w, _ = self.images.shape
        image = self.images.permute(1, 0, 2, 3).reshape(h, c * w, 3)
        u = (self.uv[..., 0] + self.view[:, None].to(self.uv.dtype)) / c
        return image, torch.stack([u, self.uv[..., 1]], -1)

    def check(self, n_triangles: int, name: str = "atlas") -> TextureAtlas:
        """Validated copy (shapes, ranges, finiteness); raises ShapeError / MeshError."""
        images = as_tensor(self.images, f"{name}.images")
        if images.dim() == 3:
            images = images.unsqueeze(0)
        if images.dim() != 4 or images.shape[-1] != 3:
            raise ShapeError(f"{name}.images: expected (C, H, W, 3), got {tuple(images.shape)}")
        if not images.is_floating_point():
            images = images.float() / 255.0
        uv = as_tensor(self.uv, f"{name}.uv")
        if uv.shape != (n_triangles, 3, 2):
            raise ShapeError(f"{name}.uv: expected ({n_triangles}, 3, 2), got {tuple(uv.shape)}")
        uv = uv if uv.is_floating_point() else uv.double()
        view = as_tensor(self.view, f"{name}.view").long().reshape(-1)
        if view.shape != (n_triangles,):
            raise ShapeError(f"{name}.view: expected ({n_triangles},), got {tuple(view.shape)}")
        if view.numel() and (int(view.min()) < 0 or int(view.max()) >= images.shape[0]):
            raise MeshError(f"{name}.view: views must lie in [0, {images.shape[0]})")
        check_finite(images, f"{name}.images")
        check_finite(uv, f"{name}.uv")
        return TextureAtlas(images, uv, view, self.gains)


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
        colors: (V, 3) per-vertex RGB in [0, 1], or None.
        atlas: a :class:`TextureAtlas` (texture images and per-corner UVs), or None.
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    landmarks: dict[str, Any] = field(default_factory=dict)
    regions: dict[str, torch.Tensor] = field(default_factory=dict)
    sym: torch.Tensor | None = None
    colors: torch.Tensor | None = None
    atlas: TextureAtlas | None = None

    @property
    def n_vertices(self) -> int:
        """Number of vertices V."""
        return int(self.vertices.shape[0])

    @property
    def n_triangles(self) -> int:
        """Number of triangles F."""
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
    """Read a :class:`Mesh` from a Mesh, a ``trimesh.Trimesh`` or a ``(vertices, triangles)``.

    Or from any object with ``.vertices`` and ``.triangles`` (or ``.faces``).

    Validates shapes, finiteness and index range; raises :class:`MeshError` or
    :class:`ShapeError` naming ``name``.
    """
    if isinstance(obj, Mesh):
        src_v, src_f = obj.vertices, obj.triangles
        extra = {
            "landmarks": obj.landmarks,
            "regions": obj.regions,
            "sym": obj.sym,
            "colors": obj.colors,
            "atlas": obj.atlas,
        }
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
        keys = ("landmarks", "regions", "sym", "colors", "atlas")
        extra = {k: getattr(obj, k) for k in keys if hasattr(obj, k)}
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
    colors = extra.get("colors")
    if colors is not None:
        colors = as_tensor(colors, f"{name}.colors")
        colors = colors if colors.is_floating_point() else colors.double() / 255.0
        if colors.shape != (v.shape[0], 3):
            raise ShapeError(
                f"{name}.colors: expected ({v.shape[0]}, 3), got {tuple(colors.shape)}"
            )
        check_finite(colors, f"{name}.colors")
    atlas = extra.get("atlas")
    if atlas is not None and not isinstance(atlas, TextureAtlas):
        raise ShapeError(f"{name}.atlas: expected a TextureAtlas, got {type(atlas).__name__}")
    atlas = None if atlas is None else atlas.check(f.shape[0], f"{name}.atlas")
    return Mesh(v, f, landmarks, regions, sym, colors, atlas)
