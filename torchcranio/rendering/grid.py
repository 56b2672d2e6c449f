"""Figure helpers: a grid of renders, and the "mean ± k SD of the first modes" grid of a model."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from torchcranio.errors import ModelError, ParameterError
from torchcranio.rendering.raster import render, save_png, view_rotation

__all__ = ["image_grid", "label_image", "mode_grid", "texture_mode_grid"]


def label_image(img: np.ndarray, text: str) -> np.ndarray:
    """Write a caption in the top-left corner of an image.

    Args:
        img: (H, W, 3) uint8 image (not changed).
        text: the caption.

    Returns:
        (H, W, 3) uint8 copy with the caption, its size following the image height.
    """
    import cv2

    out = np.ascontiguousarray(img.copy())
    scale = max(0.35, img.shape[0] / 700.0)
    cv2.putText(
        out,
        text,
        (6, int(18 * scale / 0.5)),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (20, 20, 20),
        1,
        cv2.LINE_AA,
    )
    return out


def _view_name(view: Any) -> str:
    """A header for a view: its name, or "view" for a rotation matrix."""
    return view if isinstance(view, str) else "view"


def _headers(grid: np.ndarray, names: Sequence[str], cell: int, pad: int) -> np.ndarray:
    """Put a white strip above ``grid`` with each name centred over its group of 3 columns."""
    import cv2

    scale = max(0.4, cell / 400.0)
    (_, th), base = cv2.getTextSize("front", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    height = th + base + 2 * pad
    strip = np.full((height, grid.shape[1], 3), 255, np.uint8)
    group = 3 * (cell + pad)
    for v, name in enumerate(names):
        (tw, _), _ = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        x = pad + v * group + max(0, (group - pad - tw) // 2)
        org = (x, pad + th)
        cv2.putText(strip, name, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (20, 20, 20), 1, cv2.LINE_AA)
    return np.concatenate([strip, grid], axis=0)


def image_grid(images: Sequence[Sequence[np.ndarray]], pad: int = 4) -> np.ndarray:
    """Tile rows of equally sized (H, W, 3) uint8 images into one image (white padding)."""
    rows = [list(r) for r in images]
    if not rows or not rows[0]:
        raise ParameterError("images: expected at least one row with one image")
    h, w = rows[0][0].shape[:2]
    n_cols = max(len(r) for r in rows)
    out = np.full((len(rows) * (h + pad) + pad, n_cols * (w + pad) + pad, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        for j, img in enumerate(row):
            if img.shape[:2] != (h, w):
                raise ParameterError(f"images: image ({i}, {j}) has shape {img.shape}, not {h, w}")
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            out[y : y + h, x : x + w] = img
    return out


def mode_grid(
    model: Any,
    k: int = 3,
    sd: float = 3.0,
    view: Any = "front",
    size: int = 256,
    path: str | None = None,
    triangles: Any = None,
    labels: bool = True,
) -> np.ndarray:
    """Render the mean and mean ± ``sd`` standard deviations along each of the first ``k`` modes.

    Args:
        model: a :class:`torchcranio.LinearModel` (anything callable on (B, K) coefficients in SD
            units returning (B, N, 3) with ``.n_components`` and ``.triangles``).
        k: number of modes (rows), at most the model's number of components.
        sd: how many standard deviations either side.
        view: the camera (see :func:`torchcranio.render`), or a sequence of views to show each
            shape from several sides (columns grouped by shape).
        size: side of each cell in pixels.
        path: if given, the grid is also written there as a PNG.
        triangles: (F, 3) faces when the model carries none.
        labels: write "mode j: -3 SD / mean / +3 SD" in each cell, and the name of each view
            ("front", "side", ...) in a header strip above its three columns.

    Returns:
        (H, W, 3) uint8 image with ``k`` rows and 3 × (number of views) columns (below the
        header strip when ``labels``).
    """
    n_comp = int(getattr(model, "n_components", 0))
    if n_comp < 1:
        raise ModelError("model: expected a model with at least one component")
    if not 1 <= int(k) <= n_comp:
        raise ParameterError(f"k: expected an integer in [1, {n_comp}], got {k!r}")
    faces = triangles if triangles is not None else getattr(model, "triangles", None)
    if faces is None:
        raise ModelError("model: has no triangles; pass triangles=")
    views = [view] if isinstance(view, str) or np.asarray(view).ndim != 1 else list(view)
    if isinstance(view, (list, tuple)) and all(isinstance(v, str) for v in view):
        views = list(view)
    steps = (-float(sd), 0.0, float(sd))
    coeffs = torch.zeros(k * 3, n_comp)
    for j in range(k):
        for c, s in enumerate(steps):
            coeffs[3 * j + c, j] = s
    param = next(iter(model.parameters()), None) if hasattr(model, "parameters") else None
    if param is not None:
        coeffs = coeffs.to(param.dtype)
    with torch.no_grad():
        shapes = model(coeffs).detach().cpu().double()
    if shapes.dim() != 3 or shapes.shape[-1] != 3:
        raise ModelError(f"model: expected (B, N, 3) shapes, got {tuple(shapes.shape)}")
    rows = []
    for vw in views:
        # One framing for every cell of a view, so that size differences stay visible.
        rot = torch.as_tensor(view_rotation(vw), dtype=torch.float64)
        cam = shapes.reshape(-1, 3) @ rot.T
        lo, hi = cam[:, :2].min(0).values, cam[:, :2].max(0).values
        pad = 0.05 * float((hi - lo).max())
        bounds = (float(lo[0]) - pad, float(hi[0]) + pad, float(lo[1]) - pad, float(hi[1]) + pad)
        block = []
        for j in range(k):
            row = []
            for c, s in enumerate(steps):
                img = render(shapes[3 * j + c], faces, view=vw, size=size, bounds=bounds)
                if labels:
                    text = "mean" if s == 0 else f"{s:+g} SD"
                    img = label_image(img, f"mode {j + 1}: {text}")
                row.append(img)
            block.append(row)
        rows.append(block)
    grid = image_grid([sum((rows[v][j] for v in range(len(views))), []) for j in range(k)])
    if labels:
        grid = _headers(grid, [_view_name(vw) for vw in views], size, pad=4)
    if path is not None:
        save_png(grid, path)
    return grid


def texture_mode_grid(
    model: Any,
    k: int = 3,
    sd: float = 3.0,
    view: Any = "front",
    size: int = 256,
    path: str | None = None,
    labels: bool = True,
) -> np.ndarray:
    """The mean shape coloured by the mean texture and by mean ± ``sd`` SDs of its first modes.

    Args:
        model: a :class:`torchcranio.ShapeTextureModel` (per-vertex colours or a texture map).
        k: number of texture modes (rows).
        sd: standard deviations either side.
        view: as for :func:`mode_grid` (one view).
        size: as for :func:`mode_grid` (one view).
        path: as for :func:`mode_grid` (one view).
        labels: write "mode j: -3 SD / mean / +3 SD" in each cell.

    Returns:
        (H, W, 3) uint8 image with ``k`` rows and 3 columns.
    """
    tex = getattr(model, "texture", None)
    if tex is None or not hasattr(tex, "n_components"):
        raise ModelError("model: expected a ShapeTextureModel")
    if not 1 <= int(k) <= tex.n_components:
        raise ParameterError(f"k: expected an integer in [1, {tex.n_components}], got {k!r}")
    faces = model.shape.triangles
    if faces is None:
        raise ModelError("model: the shape model has no triangles")
    texture_map = hasattr(tex, "image_size")
    if texture_map and tex.uv is None:
        raise ModelError("model: the texture map model carries no UV layout (texture.uv)")
    steps = (-float(sd), 0.0, float(sd))
    coeffs = torch.zeros(int(k) * 3, tex.n_components, dtype=tex.dtype)
    for j in range(int(k)):
        for c, s in enumerate(steps):
            coeffs[3 * j + c, j] = s
    with torch.no_grad():
        shape = model.shape.mean.detach().double()
        colours = tex.images(coeffs) if texture_map else tex(coeffs)
    rows = []
    for j in range(int(k)):
        row = []
        for c, s in enumerate(steps):
            col = colours[3 * j + c].double().clamp(0, 1)
            if texture_map:
                img = render(shape, faces, view=view, size=size, texture=col, uv=tex.uv)
            else:
                img = render(shape, faces, view=view, size=size, colors=col)
            if labels:
                text = "mean" if s == 0 else f"{s:+g} SD"
                img = label_image(img, f"texture {j + 1}: {text}")
            row.append(img)
        rows.append(row)
    grid = image_grid(rows)
    if path is not None:
        save_png(grid, path)
    return grid
