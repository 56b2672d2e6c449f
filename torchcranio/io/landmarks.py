"""Landmark files: JSON and MeshLab PickedPoints (``.pp``).

JSON files map names to positions (``{"nasion": [x, y, z], ...}``) or to vertex indices
(``{"nasion": 1234}``); a list of ``{"name": ..., "position": [x, y, z]}`` (or ``"id"`` /
``"coordinates"``, the Basel layout) is accepted too. MeshLab's ``.pp`` is XML with one
``<point x= y= z= name= active=/>`` per landmark; inactive points are skipped.
"""

from __future__ import annotations

import json
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from torchcranio.errors import FileFormatError

__all__ = ["load_landmarks", "save_landmarks"]


def _position(value: Any, name: str, path: Path) -> torch.Tensor | int:
    if isinstance(value, bool):
        raise FileFormatError(f"{path}: landmark {name!r} is a boolean, not a position")
    if isinstance(value, int):
        if value < 0:
            raise FileFormatError(f"{path}: landmark {name!r} has a negative vertex index")
        return value
    if isinstance(value, Mapping):
        if all(k in value for k in ("x", "y", "z")):
            value = [value["x"], value["y"], value["z"]]
        else:
            value = value.get("position", value.get("coordinates"))
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 3
        or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)
    ):
        raise FileFormatError(
            f"{path}: landmark {name!r} must be a vertex index or [x, y, z], got {value!r}"
        )
    if not all(math.isfinite(float(c)) for c in value):
        raise FileFormatError(f"{path}: landmark {name!r} has NaN or infinite coordinates")
    return torch.tensor([float(c) for c in value], dtype=torch.float64)


def _load_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{path}: not valid JSON ({exc})") from exc
    if isinstance(data, Mapping) and isinstance(data.get("landmarks"), (list, Mapping)):
        data = data["landmarks"]
    out: dict[str, Any] = {}
    if isinstance(data, Mapping):
        for name, value in data.items():
            out[str(name)] = _position(value, str(name), path)
    elif isinstance(data, list):
        for i, item in enumerate(data):
            if not isinstance(item, Mapping) or not ("name" in item or "id" in item):
                raise FileFormatError(f"{path}: entry {i} needs a 'name' (or 'id')")
            name = str(item.get("name", item.get("id")))
            out[name] = _position(item, name, path)
    else:
        raise FileFormatError(f"{path}: expected a JSON object or list of landmarks")
    return out


def _load_pp(path: Path) -> dict[str, Any]:
    try:
        root = ET.parse(str(path)).getroot()
    except ET.ParseError as exc:
        raise FileFormatError(f"{path}: not a valid MeshLab .pp (XML) file ({exc})") from exc
    if root.tag != "PickedPoints":
        raise FileFormatError(f"{path}: expected a <PickedPoints> document, got <{root.tag}>")
    out: dict[str, Any] = {}
    for i, pt in enumerate(root.iter("point")):
        if pt.get("active", "1") in ("0", "false"):
            continue
        name = pt.get("name") or f"point_{i}"
        try:
            xyz = [float(pt.get(k, "nan")) for k in ("x", "y", "z")]
        except ValueError as exc:
            raise FileFormatError(f"{path}: point {name!r} has non-numeric coordinates") from exc
        out[name] = _position(xyz, name, path)
    return out


def load_landmarks(path: str | os.PathLike) -> dict[str, torch.Tensor | int]:
    """Read landmarks: name → (3,) float64 position (mm), or name → vertex index (JSON ints)."""
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"{p}: no such file")
    suffix = p.suffix.lower()
    if suffix == ".pp":
        return _load_pp(p)
    if suffix == ".json":
        return _load_json(p)
    head = p.read_bytes()[:64].lstrip()
    if head.startswith(b"<"):
        return _load_pp(p)
    if head[:1] in (b"{", b"["):
        return _load_json(p)
    raise FileFormatError(f"{p}: unknown landmark format (expected .json or MeshLab .pp)")


def save_landmarks(landmarks: Mapping[str, Any], path: str | os.PathLike) -> Path:
    """Write name → (3,) positions (or vertex indices, JSON only) as .json or MeshLab .pp."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in (".json", ".pp"):
        raise FileFormatError(f"{p}: expected a .json or .pp file name")
    rows: dict[str, Any] = {}
    for name, value in landmarks.items():
        if isinstance(value, int) and not isinstance(value, bool):
            rows[name] = value
        else:
            t = torch.as_tensor(value, dtype=torch.float64).reshape(-1)
            if t.numel() != 3:
                raise FileFormatError(f"{p}: landmark {name!r} must have 3 coordinates")
            rows[name] = [float(c) for c in t]
    if suffix == ".json":
        p.write_text(json.dumps(rows, indent=1), encoding="utf-8")
        return p
    root = ET.Element("PickedPoints")
    for name, value in rows.items():
        if isinstance(value, int):
            raise FileFormatError(f"{p}: MeshLab .pp stores positions, not vertex indices")
        attrs = {"x": repr(value[0]), "y": repr(value[1]), "z": repr(value[2])}
        ET.SubElement(root, "point", {**attrs, "active": "1", "name": name})
    ET.ElementTree(root).write(str(p), encoding="utf-8", xml_declaration=True)
    return p
