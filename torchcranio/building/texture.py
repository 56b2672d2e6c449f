"""Texture models (thesis §4.5): PCA of per-vertex colours or of texture maps.

Colours are modelled as they come (no alignment: they are already in correspondence), in RGB
in [0, 1]; a texture map is modelled over the pixels of an optional mask (the layout's charts),
so the background never enters the basis.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_finite
from torchcranio.building.pca import pca
from torchcranio.errors import ParameterError, ShapeError

__all__ = ["build_texture_model"]


def build_texture_model(
    textures: Any,
    mask: Any = None,
    n_components: int | None = None,
    uv: Any = None,
    *,
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> Any:
    """PCA texture model from S textures in correspondence.

    Args:
        textures: (S, N, 3) per-vertex colours, or (S, H, W, 3) texture maps, RGB in [0, 1].
        mask: for texture maps, (H, W) bool pixels to model (default: all).
        n_components: keep at most this many components (default: all, ≤ S - 1).
        uv: for texture maps, the template's (F, 3, 2) UV layout, stored on the model.
        metadata: extra provenance.
        dtype: the model's dtype.

    Returns:
        A :class:`~torchcranio.LinearModel` over the vertices (per-vertex colours) or a
        :class:`~torchcranio.models.texture.TextureMapModel` over the masked pixels.

    Example:
        >>> build_texture_model(torch.rand(5, 16, 16, 3), n_components=2).image_size
        (16, 16)
    """
    x = as_tensor(textures, "textures")
    if not x.is_floating_point():
        x = x.to(torch.float32) / 255.0
    check_finite(x, "textures")
    if x.dim() not in (3, 4) or x.shape[-1] != 3 or x.shape[0] < 2:
        raise ShapeError(
            f"textures: expected (S, N, 3) colours or (S, H, W, 3) maps with S ≥ 2, got "
            f"{tuple(x.shape)}"
        )
    meta = {"builder": "torchcranio.build_texture_model", "n_samples": int(x.shape[0])}
    meta.update(dict(metadata or {}))
    if x.dim() == 3:
        if mask is not None or uv is not None:
            raise ParameterError("mask, uv: apply to texture maps (S, H, W, 3) only")
        res = pca(x, n_components=n_components)
        meta["total_variance"] = res.total_variance
        from torchcranio.models.linear import LinearModel

        return LinearModel(res.mean, res.components, res.stddev, metadata=meta, dtype=dtype)
    s, h, w, _ = x.shape
    if mask is None:
        pixels = torch.arange(h * w)
    else:
        m = as_tensor(mask, "mask").bool()
        if m.shape != (h, w):
            raise ShapeError(f"mask: expected ({h}, {w}), got {tuple(m.shape)}")
        pixels = torch.nonzero(m.reshape(-1)).squeeze(1)
        if pixels.numel() == 0:
            raise ParameterError("mask: selects no pixels")
    values = x.reshape(s, h * w, 3)[:, pixels]
    res = pca(values, n_components=n_components)
    meta["total_variance"] = res.total_variance
    from torchcranio.models.texture import TextureMapModel

    return TextureMapModel(
        res.mean,
        res.components,
        res.stddev,
        image_size=(h, w),
        pixels=pixels,
        uv=uv,
        metadata=meta,
        dtype=dtype,
    )
