"""Per-vertex deviation maps: where, and by how much, a shape differs from the population norm.

The deviation of a shape ``x`` (aligned to the model mean ``μ``) at vertex v is its signed
displacement along the mean's outward normal, ``(x_v − μ_v) · n_v`` in millimetres: positive where
the shape bulges out, negative where it is flatter. Dividing by the model's per-vertex marginal
standard deviation of that displacement, ``σ_v = sqrt(Σ_j λ_j (c_j[v] · n_v)²)``, gives the same
map in units of the population's spread at that vertex (a z-score per vertex), which tells a
normal 4 mm at the occiput from an abnormal 4 mm at the nose.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from torchcranio._checks import as_tensor
from torchcranio.analysis.distance import align_to_model, as_linear_model
from torchcranio.errors import ModelError, ParameterError

__all__ = [
    "mean_normals",
    "marginal_normal_sd",
    "normal_deviation",
    "deviation_colors",
    "render_deviation",
]

UNITS = ("mm", "sd")


def _triangles(lin: Any) -> torch.Tensor:
    if lin.triangles is None or lin.dim != 3:
        raise ModelError("model: deviation maps need a 3D model with triangles")
    return lin.triangles


def mean_normals(model: Any) -> torch.Tensor:
    """(N, 3) unit outward vertex normals of the model's mean (area-weighted)."""
    from torchcranio.geometry.normals import vertex_normals

    lin = as_linear_model(model)
    return vertex_normals(lin.mean.detach(), _triangles(lin))


def marginal_normal_sd(model: Any, n_components: int | None = None) -> torch.Tensor:
    """(N,) standard deviation of each vertex's displacement along the mean normal, millimetres.

    ``σ_v = sqrt(Σ_j stddev_j² (component_j[v] · n_v)²)`` over the first ``n_components`` (all by
    default): the marginal of the model's Gaussian at vertex v, projected on the normal.
    """
    lin = as_linear_model(model)
    k = lin.n_components if n_components is None else int(n_components)
    if not 1 <= k <= lin.n_components:
        raise ParameterError(f"n_components: expected 1..{lin.n_components}, got {n_components}")
    n = mean_normals(lin)
    along = (lin.components.detach()[:k] * n).sum(-1)  # (k, N)
    var = (lin.stddev.detach()[:k, None] ** 2 * along**2).sum(0)
    return var.sqrt()


def normal_deviation(
    model: Any, vertices: Any, *, units: str = "mm", align: bool = True
) -> torch.Tensor:
    """Signed deviation of shapes from the model mean along the mean's normals.

    Args:
        model: a LinearModel with triangles (3D).
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres, in correspondence with the model.
        units: "mm" (millimetres) or "sd" (per-vertex marginal SDs, :func:`marginal_normal_sd`).
        align: first move the shapes onto the mean by their best rigid motion (similarity for
            a model built with ``scale=True``).

    Returns:
        (B, N) or (N,) deviations, positive outwards.
    """
    if units not in UNITS:
        raise ParameterError(f"units: expected one of {UNITS}, got {units!r}")
    lin = as_linear_model(model)
    x = align_to_model(lin, vertices) if align else as_tensor(vertices, "vertices").to(lin.dtype)
    dev = ((x - lin.mean.detach()) * mean_normals(lin)).sum(-1)
    if units == "sd":
        dev = dev / marginal_normal_sd(lin).clamp_min(1e-9)
    return dev


def deviation_colors(values: Any, limit: float | None = None, cmap: str = "RdBu_r") -> np.ndarray:
    """(N, 3) colours in [0, 1] for signed per-vertex values, centred on zero.

    ``limit`` is the value mapped to the ends of the colour map (default: the largest absolute
    value); with the default diverging map, red is outwards, blue inwards, white no change.
    """
    from torchcranio.rendering import scalar_colors

    v = as_tensor(values, "values").double().reshape(-1)
    top = float(v.abs().max()) if limit is None else float(limit)
    if not top > 0:
        top = 1.0
    return scalar_colors(v, vmin=-top, vmax=top, cmap=cmap)


def render_deviation(
    model: Any,
    vertices: Any,
    path: str | None = None,
    *,
    units: str = "sd",
    limit: float | None = None,
    view: Any = "front",
    size: int = 320,
    colorbar: bool = True,
) -> np.ndarray:
    """Render one shape coloured by its deviation from the model mean → (H, W, 3) uint8.

    Args:
        model: a LinearModel with triangles.
        vertices: (N, 3) float tensor, millimetres, in correspondence with the model.
        path: also write a PNG there.
        units: "sd" (default) or "mm", see :func:`normal_deviation`.
        limit: the value at the ends of the colour map (default 3 SD, or the largest ``|mm|``).
        view: a view of :func:`torchcranio.render`.
        size: image side in pixels.
        colorbar: append a labelled colour bar.
    """
    from torchcranio.rendering import add_colorbar, render, save_png

    lin = as_linear_model(model)
    x = as_tensor(vertices, "vertices")
    if x.dim() != 2:
        raise ParameterError(f"vertices: expected one (N, 3) shape, got {tuple(x.shape)}")
    aligned = align_to_model(lin, x)
    dev = normal_deviation(lin, aligned, units=units, align=False).detach()
    top = limit if limit is not None else (3.0 if units == "sd" else float(dev.abs().max()))
    colors = deviation_colors(dev, top)
    img = render(aligned.detach(), _triangles(lin), view=view, colors=colors, size=size)
    if colorbar:
        label = "SD" if units == "sd" else "mm"
        img = add_colorbar(img, -float(top), float(top), cmap="RdBu_r", label=label)
    if path is not None:
        save_png(img, str(path))
    return img
