"""Mesh files (OBJ, PLY, STL, OFF, ...) through trimesh, as :class:`torchcranio.Mesh`.

Vertices are read without trimesh's processing (no merging or reordering), so vertex indices
stay those of the file and correspondence with a template survives a round trip.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio.errors import FileFormatError, MeshError
from torchcranio.structures import Mesh, as_mesh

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
        loaded = trimesh.load(str(p), process=False, force="mesh")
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
    if not with_colors:
        return mesh
    colors = None
    visual = getattr(loaded, "visual", None)
    if visual is not None and getattr(visual, "kind", None) == "vertex":
        rgba = np.asarray(visual.vertex_colors)
        if rgba.shape[0] == verts.shape[0]:
            colors = torch.from_numpy(rgba[:, :3].astype(np.float64) / 255.0).to(mesh.vertices)
    return mesh, colors


def save_mesh(mesh: Any, path: str | os.PathLike, colors: Any = None) -> Path:
    """Write a mesh (a Mesh, trimesh, ``(vertices, triangles)`` tuple...) to ``path``.

    The format follows the suffix (.obj, .ply, .stl, .off). ``colors``: optional (V, 3)
    per-vertex RGB in [0, 1] (formats that store them: PLY, OFF, OBJ).
    """
    import trimesh

    p = Path(path)
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise FileFormatError(f"{p}: unknown mesh suffix; expected one of {MESH_SUFFIXES}")
    if not p.parent.exists():
        raise FileFormatError(f"{p}: the folder {p.parent} does not exist")
    m = as_mesh(mesh, "mesh")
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
