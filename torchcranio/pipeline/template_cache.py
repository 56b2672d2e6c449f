"""The template of a build, kept in its output folder so that a rerun need not make it again.

Making the synthetic template (a signed-distance head cast onto a geodesic sphere) would be most
of the work of a fully resumed ``torchcranio build``. :func:`cached_template` stores the template's
vertices, triangles, mirror pairs, regions and landmarks as ``<output>/cache/template-<key>.
safetensors`` (tensors plus a JSON record, no pickle) and reads them back on the next run.

The key is a hash of what the template depends on: the template section, the content of a
template mesh and landmark file, and the source of the code that makes the template
(:mod:`torchcranio.synthetic`, the region restriction). Any change there gives another key, so a
stale file is never read; a file that fails verification (its checksum) is made again.
"""

from __future__ import annotations

import hashlib
import json
import numbers
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchcranio._files import atomic_write
from torchcranio.errors import FileFormatError
from torchcranio.pipeline.jobs import load_template
from torchcranio.structures import Mesh

__all__ = ["CACHE_FOLDER", "cached_template", "source_digest", "template_key"]

CACHE_FOLDER = "cache"
_META_KEY = "torchcranio_template"
_PACKAGE = Path(__file__).resolve().parents[1]
# The code a template is made by: the synthetic head, and the region restriction of the pipeline.
_SOURCES = ("synthetic", "pipeline/jobs.py", "registration/partial.py")


def source_digest(entries: tuple[str, ...]) -> str:
    """SHA-256 of the source of the named parts of the package (folders or ``.py`` files).

    Args:
        entries: paths inside the package, e.g. ``("synthetic", "pipeline/jobs.py")``.

    Returns:
        A hex digest that changes with any edit of that code (so a cache made by other code is
        never read).
    """
    h = hashlib.sha256()
    for entry in entries:
        path = _PACKAGE / entry
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        for file in (f for f in files if f.is_file()):  # an install without sources: skipped
            h.update(str(file.relative_to(_PACKAGE)).encode())
            h.update(file.read_bytes())
    return h.hexdigest()


def template_key(spec: Mapping[str, Any]) -> str:
    """A hash of what the template of a ``template:`` section depends on.

    Args:
        spec: the checked template section (``synthetic``, ``mesh``, ``landmarks``, ``regions``).

    Returns:
        A 32-character hex digest: the section, the bytes of the files it names and the source
        of the code that builds a template.
    """
    h = hashlib.sha256(json.dumps(dict(spec), sort_keys=True, default=str).encode())
    for key in ("mesh", "landmarks"):
        if spec.get(key) is not None:
            h.update(Path(spec[key]).read_bytes())
    h.update(source_digest(_SOURCES).encode())
    return h.hexdigest()[:32]


def _tensors(mesh: Mesh) -> dict[str, torch.Tensor]:
    out = {"vertices": mesh.vertices, "triangles": mesh.triangles}
    if mesh.sym is not None:
        out["sym"] = mesh.sym
    out.update({f"region.{name}": ids for name, ids in mesh.regions.items()})
    return {k: v.detach().cpu().contiguous() for k, v in out.items()}


def _checksum(tensors: Mapping[str, torch.Tensor], landmarks: Mapping[str, int]) -> str:
    h = hashlib.sha256(json.dumps(dict(landmarks), sort_keys=True).encode())
    for name in sorted(tensors):
        t = tensors[name]
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def _read(path: Path, key: str) -> Mesh:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            record = json.loads((fh.metadata() or {})[_META_KEY])
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - not a dict
    except (SafetensorError, OSError, KeyError, ValueError, TypeError) as exc:
        raise FileFormatError(f"{path}: not a readable template cache ({exc})") from exc
    if not isinstance(record, dict) or record.get("key") != key:
        raise FileFormatError(f"{path}: made for another template")
    landmarks = record.get("landmarks")
    if not isinstance(landmarks, dict) or record.get("checksum") != _checksum(tensors, landmarks):
        raise FileFormatError(f"{path}: the stored template does not match its checksum")
    regions = record.get("regions")
    if not isinstance(regions, list) or {f"region.{n}" for n in regions} != {
        k for k in tensors if k.startswith("region.")
    }:
        raise FileFormatError(f"{path}: the stored regions do not match their list")
    return Mesh(
        vertices=tensors["vertices"],
        triangles=tensors["triangles"],
        landmarks=landmarks,
        regions={n: tensors[f"region.{n}"] for n in regions},  # in the order they were made
        sym=tensors.get("sym"),
    )


def _write(path: Path, mesh: Mesh, key: str) -> None:
    from safetensors.torch import save_file

    tensors = _tensors(mesh)
    landmarks = {n: int(i) for n, i in mesh.landmarks.items()}
    record = {
        "key": key,
        "landmarks": landmarks,
        "regions": list(mesh.regions),
        "checksum": _checksum(tensors, landmarks),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        save_file(tensors, str(tmp), metadata={_META_KEY: json.dumps(record)})


def _cacheable(mesh: Mesh) -> bool:
    """Plain geometry with landmarks as vertex indices (colours and atlases are not stored)."""
    return (
        mesh.colors is None
        and mesh.atlas is None
        and all(isinstance(i, numbers.Integral) for i in mesh.landmarks.values())
    )


def cached_template(
    spec: Mapping[str, Any], output: str | os.PathLike, *, reuse: bool = True
) -> Mesh:
    """The template of a ``template:`` section, read from the output folder when stored there.

    Args:
        spec: the checked template section (paths as strings).
        output: the build's output folder; the template is stored under ``cache/``.
        reuse: read a stored template (False: make it again, and store it).

    Returns:
        The template mesh: vertices (V, 3), triangles (F, 3), landmarks (name → vertex index),
        regions and mirror pairs. A stored one equals the one made afresh bit for bit.
    """
    key = template_key(spec)
    path = Path(output) / CACHE_FOLDER / f"template-{key}.safetensors"
    if reuse and path.is_file():
        try:
            return _read(path, key)
        except FileFormatError:
            pass  # damaged or foreign: made again and stored over it
    template = load_template(spec)
    if _cacheable(template):
        try:
            _write(path, template, key)
        except OSError:
            pass  # a cache that cannot be written costs the next run time, nothing else
    return template
