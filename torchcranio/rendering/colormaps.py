"""Per-vertex colours from scalar values (e.g. per-vertex error) and a colour-bar helper."""

from __future__ import annotations

from typing import Any

import numpy as np

from torchcranio._checks import as_tensor, check_finite
from torchcranio.errors import ParameterError, ShapeError

__all__ = ["scalar_colors", "add_colorbar"]


def _cmap(name: str):
    import matplotlib

    try:
        return matplotlib.colormaps[name]
    except KeyError as exc:
        raise ParameterError(f"cmap: unknown matplotlib colour map {name!r}") from exc


def scalar_colors(
    values: Any, vmin: float | None = None, vmax: float | None = None, cmap: str = "viridis"
) -> np.ndarray:
    """Map scalars to RGB colours through a matplotlib colour map.

    Args:
        values: (V,) floats (e.g. per-vertex error in millimetres).
        vmin: the bottom of the colour range (default: the values' minimum).
        vmax: the top of the colour range (default: the values' maximum).
        cmap: a matplotlib colour map name.

    Returns:
        (V, 3) float64 colours in [0, 1], for :func:`torchcranio.render`'s ``colors``.
    """
    v = as_tensor(values, "values").double()
    if v.dim() != 1:
        raise ShapeError(f"values: expected shape (V,), got {tuple(v.shape)}")
    check_finite(v, "values")
    arr = v.numpy()
    lo = float(arr.min()) if vmin is None else float(vmin)
    hi = float(arr.max()) if vmax is None else float(vmax)
    if not hi > lo:
        hi = lo + 1.0
    return np.asarray(_cmap(cmap)(np.clip((arr - lo) / (hi - lo), 0.0, 1.0)))[:, :3]


def add_colorbar(
    image: np.ndarray,
    vmin: float,
    vmax: float,
    cmap: str = "viridis",
    label: str = "mm",
    ticks: int = 5,
    width: int | None = None,
) -> np.ndarray:
    """Append a vertical colour bar with tick labels to the right of an (H, W, 3) uint8 image.

    Returns:
        (H, W + bar, 3) uint8 image.
    """
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ShapeError(f"image: expected an (H, W, 3) uint8 array, got {img.shape} {img.dtype}")
    if not float(vmax) > float(vmin):
        raise ParameterError(f"vmax: expected vmax > vmin, got vmin={vmin}, vmax={vmax}")
    h = img.shape[0]
    panel_w = width or max(60, h // 5)
    panel = np.full((h, panel_w, 3), 255, np.uint8)
    top, bottom = int(0.1 * h), int(0.9 * h)
    bar_w = max(6, panel_w // 5)
    ramp = np.linspace(1.0, 0.0, bottom - top)
    colours = (np.asarray(_cmap(cmap)(ramp))[:, :3] * 255).astype(np.uint8)
    panel[top:bottom, 4 : 4 + bar_w] = colours[:, None, :]
    scale = max(0.3, h / 900.0)
    for k in range(ticks):
        frac = k / max(ticks - 1, 1)
        y = int(bottom - frac * (bottom - top - 1))
        value = float(vmin) + frac * (float(vmax) - float(vmin))
        cv2.line(panel, (4 + bar_w, y), (8 + bar_w, y), (0, 0, 0), 1)
        cv2.putText(
            panel,
            f"{value:.3g}",
            (10 + bar_w, y + 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            scale,
            (0, 0, 0),
            1,
            cv2.LINE_AA,
        )
    cv2.putText(
        panel,
        label,
        (4, max(top - 8, 12)),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (0, 0, 0),
        1,
        cv2.LINE_AA,
    )
    return np.concatenate([img, panel], axis=1)
