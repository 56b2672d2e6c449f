"""The colour side of the model-building job (``texture: {mode: vertex | uv, size: 1024}``).

Per scan, after registration: the registered template's colours from the scan
(:func:`torchcranio.texture.transfer_vertex_colors`) or its texture map in the template's UV
layout (:func:`torchcranio.texture.transfer_uv_map`), written beside the registered mesh
(``registered/<name>.colors.safetensors`` or ``registered/<name>.texture.png``). After all
scans: a texture PCA over the accepted scans' files, combined with the shape model into a
:class:`~torchcranio.ShapeTextureModel`, and its compactness, generalisation and specificity.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio._files import atomic_write
from torchcranio.errors import FileFormatError, ParameterError
from torchcranio.structures import Mesh, TextureAtlas

__all__ = ["scan_colour_payload", "scan_colour_source", "write_item_texture", "texture_model"]

_LAYOUTS: dict[int, Any] = {}


def scan_colour_payload(mesh: Any) -> dict[str, Any]:
    """Plain arrays of an in-memory scan's colours and atlas, for a task."""
    out: dict[str, Any] = {}
    colors = getattr(mesh, "colors", None)
    if colors is not None:
        out["colors"] = torch.as_tensor(colors).detach().cpu().double().numpy()
    atlas = getattr(mesh, "atlas", None)
    if atlas is not None:
        out["atlas"] = {
            "images": atlas.images.detach().cpu().float().numpy(),
            "uv": atlas.uv.detach().cpu().double().numpy(),
            "view": atlas.view.detach().cpu().numpy(),
        }
    return out


def scan_colour_source(mesh: Mesh, payload: Mapping[str, Any]) -> Mesh:
    """The scan with the colours and atlas of its task payload attached."""
    if payload.get("colors") is not None:
        mesh.colors = torch.as_tensor(payload["colors"])
    if payload.get("atlas") is not None:
        a = payload["atlas"]
        mesh.atlas = TextureAtlas(
            torch.as_tensor(a["images"]), torch.as_tensor(a["uv"]), torch.as_tensor(a["view"])
        ).check(mesh.n_triangles, "scan.atlas")
    return mesh


def _layout(template: Mesh) -> Any:
    from torchcranio.texture import template_uv_layout

    key = id(template)
    if key not in _LAYOUTS:
        if not template.regions:
            raise ParameterError(
                "texture.mode: 'uv' needs a template with regions for its UV layout (the "
                "synthetic template); use mode 'vertex' with a template mesh from a file"
            )
        _LAYOUTS[key] = template_uv_layout(template)
    return _LAYOUTS[key]


def _texture_path(registered_file: Path, mode: str) -> Path:
    stem = registered_file.with_suffix("")
    return Path(f"{stem}.colors.safetensors") if mode == "vertex" else Path(f"{stem}.texture.png")


def write_item_texture(
    settings: Mapping[str, Any], template: Mesh, scan: Mesh, vertices: torch.Tensor, out: Path
) -> str:
    """Transfer the scan's colour onto the registered vertices and write it; returns the file."""
    from torchcranio.texture import transfer_uv_map, transfer_vertex_colors

    mode = settings["mode"]
    path = _texture_path(out, mode)
    if mode == "vertex":
        from safetensors.torch import save_file

        colors = transfer_vertex_colors(vertices, scan)
        with atomic_write(path) as tmp:
            save_file({"colors": colors.double().contiguous()}, str(tmp))
    else:
        from torchcranio.rendering.raster import save_png

        if scan.atlas is None:
            raise ParameterError("texture.mode 'uv': the scan has no texture atlas")
        uv_map = transfer_uv_map(
            vertices, scan, _layout(template), int(settings["size"]), int(settings["dilation"])
        )
        image = (uv_map.image.clamp(0, 1).numpy() * 255.0 + 0.5).astype(np.uint8)
        with atomic_write(path) as tmp:
            save_png(image, str(tmp))
    return str(path)


def _read_texture(path: str) -> torch.Tensor:
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(f"{p}: the scan's texture file is missing")
    if p.suffix == ".png":
        import cv2

        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise FileFormatError(f"{p}: not a readable PNG")
        return torch.from_numpy(img[:, :, ::-1].astype(np.float32) / 255.0)
    from safetensors.torch import load_file

    return load_file(str(p))["colors"]


def texture_model(
    settings: Mapping[str, Any],
    template: Mesh,
    records: list[dict[str, Any]],
    shape: Any,
    n_components: int | None,
    metrics: Mapping[str, Any],
) -> tuple[Any, dict[str, Any]]:
    """The ShapeTextureModel of the accepted scans and the texture model's quality curves."""
    from torchcranio.building.texture import build_texture_model
    from torchcranio.metrics import model as qm
    from torchcranio.models.shape_texture import ShapeTextureModel

    x = torch.stack([_read_texture(r["texture_file"]) for r in records]).double()
    mask = uv = None
    if settings["mode"] == "uv":
        from torchcranio.texture import rasterise_layout

        layout = _layout(template)
        size = int(settings["size"])
        pix = rasterise_layout(layout, size)[0]
        mask = torch.zeros(size * size, dtype=torch.bool)
        mask[pix] = True
        mask = mask.reshape(size, size)
        uv = layout.uv
    tex = build_texture_model(
        x,
        mask=mask,
        uv=uv,
        n_components=n_components,
        dtype=torch.float64,
        metadata={"pipeline": "torchcranio.pipeline.build_from_scans", "mode": settings["mode"]},
    )
    model = ShapeTextureModel(shape, tex)
    values = x if mask is None else x.reshape(x.shape[0], -1, 3)[:, tex.pixels]
    out: dict[str, Any] = {"compactness": [float(c) for c in qm.compactness(tex)]}
    s = values.shape[0]
    cap = metrics.get("max_components")
    if s >= 3:
        k = min(s - 2, cap or s - 2)
        out["generalisation"] = [float(g) for g in qm.generalisation(values, k, align=None)]
    else:
        out["generalisation"] = None
    k = min(tex.n_components, cap or tex.n_components)
    g = torch.Generator().manual_seed(int(metrics.get("seed", 0)))
    spec = qm.specificity(
        tex, values, n_samples=int(metrics.get("n_samples", 200)), max_components=k, generator=g
    )
    out["specificity"] = [float(v) for v in spec]
    out["units"] = "RGB in [0, 1], mean per-vertex (or per-pixel) Euclidean distance"
    return model, out
