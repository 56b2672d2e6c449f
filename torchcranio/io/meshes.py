"""Mesh files (OBJ, PLY, STL, OFF, ...) through trimesh, as :class:`torchcranio.Mesh`.

Vertices are read without trimesh's processing (no merging or reordering), so vertex indices
stay those of the file and correspondence with a template survives a round trip.

Colour survives too: per-vertex colours (PLY, OFF, OBJ) become ``mesh.colors``, and a textured
OBJ (``mtllib`` + ``map_Kd`` image, per-corner ``vt``) becomes ``mesh.atlas``, a one-view
:class:`~torchcranio.TextureAtlas`. Saving a mesh with an atlas as OBJ writes the OBJ, an MTL and a
PNG (the atlas' views side by side) with one ``vt`` per triangle corner, so vertices are never
split at texture seams.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio.errors import FileFormatError, MeshError
from torchcranio.structures import Mesh, TextureAtlas, as_mesh

__all__ = ["load_mesh", "save_mesh", "MESH_SUFFIXES"]

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")


# Formats that are text only: binary bytes in them mean a damaged or misnamed file.
_TEXT_SUFFIXES = (".obj", ".off")


def _looks_binary(path: Path, probe: int = 1 << 16) -> bool:
    """True when the first 64 KiB hold a NUL byte or more than 1 % control bytes."""
    with path.open("rb") as fh:
        head = fh.read(probe)
    if b"\x00" in head:
        return True
    control = sum(head.count(bytes([c])) for c in range(32) if c not in (9, 10, 12, 13))
    return control > 0.01 * max(len(head), 1)


def load_mesh(
    path: str | os.PathLike, dtype: torch.dtype | None = None, with_colors: bool = False
) -> Mesh | tuple[Mesh, torch.Tensor | None]:
    """Read a triangle mesh file.

    Args:
        path: an OBJ, PLY, STL, OFF (or other trimesh-readable) file.
        dtype: vertex dtype (default ``torch.get_default_dtype()``).
        with_colors: also return per-vertex RGB colours (V, 3) in [0, 1], or None when the
            file has none.

    Returns:
        A :class:`~torchcranio.Mesh` ((V, 3) vertices, (F, 3) 0-based triangles), and the
        colours when ``with_colors``.
    """
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"{p}: no such file")
    if p.stat().st_size == 0:
        raise FileFormatError(f"{p}: the file is empty")
    if p.suffix.lower() in _TEXT_SUFFIXES and _looks_binary(p):
        raise FileFormatError(
            f"{p}: binary content in a {p.suffix} file, which is a text format (corrupt, or "
            "another format under this name?)"
        )
    try:
        # maintain_order: an OBJ's vertices stay in file order, not split at texture seams.
        extra = {"maintain_order": True} if p.suffix.lower() == ".obj" else {}
        loaded = trimesh.load(str(p), process=False, force="mesh", **extra)
    except ImportError as exc:  # trimesh falls back to guessing a text encoding, needing extras
        raise FileFormatError(
            f"{p}: not a readable {p.suffix} mesh (neither valid binary nor text content)"
        ) from exc
    except Exception as exc:  # trimesh's parsers raise many kinds for malformed files
        raise FileFormatError(f"{p}: cannot read the mesh ({type(exc).__name__}: {exc})") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.vertices) == 0:
        raise FileFormatError(f"{p}: no triangle mesh found in the file")
    if len(loaded.faces) == 0:
        raise MeshError(f"{p}: the mesh has vertices but no triangles")
    verts = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.isfinite(verts).all():
        raise FileFormatError(f"{p}: vertex coordinates hold NaN or infinite values")
    mesh = as_mesh(
        (torch.from_numpy(verts), torch.from_numpy(np.asarray(loaded.faces, dtype=np.int64))),
        name=str(p),
        dtype=dtype or torch.get_default_dtype(),
    )
    colors = None
    visual = getattr(loaded, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        rgba = np.asarray(visual.vertex_colors)
        if rgba.shape[0] == verts.shape[0]:
            colors = torch.from_numpy(rgba[:, :3].astype(np.float64) / 255.0).to(mesh.vertices)
    if p.suffix.lower() == ".obj":
        atlas, own = _obj_atlas(p, loaded)
        if own is not None:
            # trimesh drops vertices no face uses (scan outliers): keep the file's own list.
            mesh = as_mesh(own, name=str(p), dtype=dtype or torch.get_default_dtype())
            colors = None
        mesh.atlas = atlas
    mesh.colors = colors
    if not with_colors:
        return mesh
    return mesh, colors


def _parse_obj(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Vertices (V, 3), triangles (F, 3) and per-corner UVs (F, 3, 2) of an OBJ file.

    The UVs are None without ``vt`` references; polygons are fanned into triangles, as trimesh does.
    """
    v: list[list[float]] = []
    vt: list[list[float]] = []
    faces: list[int] = []
    corners: list[int] = []
    textured = True
    with path.open("r", encoding="utf-8", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                v.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("vt "):
                vt.append([float(x) for x in line.split()[1:3]])
            elif line.startswith("f "):
                parts = [ref.split("/") for ref in line.split()[1:]]
                ids = [int(q[0]) for q in parts]
                tex = [int(q[1]) if len(q) > 1 and q[1] else 0 for q in parts]
                textured &= all(tex)
                for k in range(1, len(ids) - 1):
                    faces += [ids[0], ids[k], ids[k + 1]]
                    corners += [tex[0], tex[k], tex[k + 1]]

    def zero_based(idx: list[int], n: int, what: str) -> np.ndarray:
        a = np.asarray(idx, dtype=np.int64)
        a = np.where(a < 0, n + a, a - 1)
        if a.size and (a.min() < 0 or a.max() >= n):
            raise FileFormatError(f"{path}: {what} index out of range")
        return a

    verts = np.asarray(v, dtype=np.float64).reshape(-1, 3)
    tri = zero_based(faces, len(verts), "vertex").reshape(-1, 3)
    if not (textured and vt and corners):
        return verts, tri, None
    table = np.asarray(vt, dtype=np.float64)
    uv = table[zero_based(corners, len(table), "texture coordinate")].reshape(-1, 3, 2)
    return verts, tri, uv


def _obj_atlas(path: Path, loaded: Any) -> tuple[TextureAtlas | None, Any]:
    """The texture of an OBJ (trimesh's material image, the file's per-corner UVs).

    Also the file's own (vertices, triangles) when trimesh's differ from them.
    """
    material = getattr(getattr(loaded, "visual", None), "material", None)
    image = getattr(material, "image", None)
    if image is None:
        image = getattr(material, "baseColorTexture", None)
    if image is None:
        return None, None
    verts, tri, uv = _parse_obj(path)
    if uv is None:
        return None, None
    own = None
    if len(verts) != len(loaded.vertices) or len(tri) != len(loaded.faces):
        own = (torch.from_numpy(verts), torch.from_numpy(tri))
    rgb = np.asarray(image.convert("RGB"), dtype=np.float32) / 255.0
    atlas = TextureAtlas(
        images=torch.from_numpy(rgb)[None],
        uv=torch.from_numpy(uv),
        view=torch.zeros(len(tri), dtype=torch.int64),
    )
    return atlas, own


def _save_textured_obj(mesh: Mesh, path: Path) -> None:
    """OBJ + MTL + PNG with one ``vt`` per triangle corner."""
    from torchcranio.rendering.raster import save_png

    image, uv = mesh.atlas.tiled()
    png = path.with_suffix(".png")
    mtl = path.with_suffix(".mtl")
    save_png((image.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8), str(png))
    mtl.write_text(f"newmtl texture\nKd 1 1 1\nmap_Kd {png.name}\n", encoding="utf-8")
    v = mesh.vertices.detach().cpu().double().numpy()
    f = mesh.triangles.cpu().numpy()
    corner = uv.detach().cpu().double().numpy().reshape(-1, 2)
    lines = [f"mtllib {mtl.name}"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
    lines += [f"vt {a:.9g} {b:.9g}" for a, b in corner]
    lines.append("usemtl texture")
    t = np.arange(1, 3 * len(f) + 1).reshape(-1, 3)
    lines += [f"f {a + 1}/{ta} {b + 1}/{tb} {c + 1}/{tc}" for (a, b, c), (ta, tb, tc) in zip(f, t)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def save_mesh(mesh: Any, path: str | os.PathLike, colors: Any = None) -> Path:
    """Write a mesh (a Mesh, trimesh, ``(vertices, triangles)`` tuple...) to ``path``.

    The format follows the suffix (.obj, .ply, .stl, .off). ``colors``: optional (V, 3)
    per-vertex RGB in [0, 1] (formats that store them: PLY, OFF, OBJ), by default the mesh's
    own ``.colors``. A mesh with a texture atlas saved as ``.obj`` is written as OBJ + MTL + PNG
    (the PNG and MTL beside it, with the same stem).
    """
    import trimesh

    p = Path(path)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise FileFormatError(f"{p}: unknown mesh suffix; expected one of {MESH_SUFFIXES}")
    if not p.parent.exists():
        raise FileFormatError(f"{p}: the folder {p.parent} does not exist")
    m = as_mesh(mesh, "mesh")
    if m.atlas is not None and p.suffix.lower() == ".obj" and colors is None:
        _save_textured_obj(m, p)
        return p
    if colors is None:
        colors = m.colors
    tm = trimesh.Trimesh(
        m.vertices.detach().cpu().double().numpy(), m.triangles.cpu().numpy(), process=False
    )
    if colors is not None:
        c = torch.as_tensor(colors).detach().cpu().double().numpy()
        if c.shape != (m.n_vertices, 3):
            raise MeshError(f"colors: expected shape ({m.n_vertices}, 3), got {c.shape}")
        tm.visual.vertex_colors = np.clip(np.round(c * 255), 0, 255).astype(np.uint8)
    tm.export(str(p))
    return p
