"""UV-map texture models: a :class:`~torchcranio.LinearModel` over the pixels of a texture map.

The model's "vertices" are the P pixels of an H × W texture map inside an optional mask (the
layout's charts), each with an RGB value, so every LinearModel operation (decode, project,
sample, save, ONNX export) applies unchanged; :meth:`TextureMapModel.images` and
:meth:`TextureMapModel.component_images` give the (B, H, W, 3) and (K, H, W, 3) views for
pictures, and ``uv`` keeps the template's per-corner UV layout for rendering.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from torchcranio._checks import as_tensor
from torchcranio.errors import ModelError
from torchcranio.models.linear import LinearModel

__all__ = ["TextureMapModel"]


class TextureMapModel(LinearModel):
    """A PCA model of texture maps (thesis §4.5): a LinearModel over masked pixels.

    Args:
        mean, components, stddev: as for :class:`LinearModel`, over P pixels with D = 3.
        image_size: (H, W) of the texture maps.
        pixels: (P,) int64 flat pixel ids ``row * W + col`` of the modelled pixels (the mask),
            or None for all H·W pixels in row-major order.
        uv: (F, 3, 2) per-corner UV layout of the template the maps belong to, or None.
        metadata, dtype: as for :class:`LinearModel`.
    """

    def __init__(
        self,
        mean: Any,
        components: Any,
        stddev: Any,
        image_size: tuple[int, int],
        pixels: Any = None,
        uv: Any = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__(mean, components, stddev, metadata=metadata, dtype=dtype)
        h, w = (int(s) for s in image_size)
        if h < 1 or w < 1:
            raise ModelError(f"image_size: expected positive (H, W), got {image_size!r}")
        self.image_size = (h, w)
        if pixels is None:
            if self.n_vertices != h * w:
                raise ModelError(
                    f"pixels: None needs {h * w} modelled pixels, the model has {self.n_vertices}"
                )
            ids = torch.arange(h * w, device=self.device)
        else:
            ids = as_tensor(pixels, "pixels").long().reshape(-1)
            if ids.numel() != self.n_vertices:
                raise ModelError(
                    f"pixels: expected {self.n_vertices} ids to match the mean, got {ids.numel()}"
                )
            if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= h * w):
                raise ModelError(f"pixels: ids must lie in [0, {h * w})")
        self.register_buffer("pixels", ids.contiguous())
        layout = None
        if uv is not None:
            layout = as_tensor(uv, "uv").detach().to(torch.float64)
            if layout.dim() != 3 or layout.shape[1:] != (3, 2):
                raise ModelError(f"uv: expected (F, 3, 2), got {tuple(layout.shape)}")
        self.register_buffer("uv", layout)

    def extra_repr(self) -> str:
        """Return the image size and sizes for the module's printout."""
        h, w = self.image_size
        return f"image_size=({h}, {w}), pixels={self.n_vertices}, n_components={self.n_components}"

    @property
    def mask(self) -> torch.Tensor:
        """(H, W) bool, the modelled pixels."""
        h, w = self.image_size
        m = torch.zeros(h * w, dtype=torch.bool, device=self.pixels.device)
        m[self.pixels] = True
        return m.reshape(h, w)

    def to_image(self, values: torch.Tensor, background: float = 0.0) -> torch.Tensor:
        """(..., P, 3) pixel values → (..., H, W, 3) images (``background`` off the mask)."""
        h, w = self.image_size
        lead = values.shape[:-2]
        out = values.new_full((*lead, h * w, values.shape[-1]), float(background))
        out[..., self.pixels, :] = values
        return out.reshape(*lead, h, w, values.shape[-1])

    def from_image(self, images: Any) -> torch.Tensor:
        """(..., H, W, 3) images → (..., P, 3) the modelled pixels."""
        x = as_tensor(images, "images").to(dtype=self.dtype, device=self.device)
        h, w = self.image_size
        if x.shape[-3:] != (h, w, 3):
            raise ModelError(f"images: expected (..., {h}, {w}, 3), got {tuple(x.shape)}")
        return x.reshape(*x.shape[:-3], h * w, 3)[..., self.pixels, :]

    def images(self, coeffs: torch.Tensor) -> torch.Tensor:
        """Texture maps (B, H, W, 3) (or (H, W, 3)) for coefficients in SD units."""
        return self.to_image(self(coeffs))

    def component_images(self, scale: bool = True) -> torch.Tensor:
        """(K, H, W, 3) the components as images, times their standard deviations when ``scale``.

        A picture of one SD along each mode.
        """
        comps = self.components.detach()
        if scale:
            comps = comps * self.stddev.detach()[:, None, None]
        return self.to_image(comps)

    def _derived(self, **overrides: Any) -> TextureMapModel:
        kw: dict[str, Any] = {
            "mean": self.mean.detach().clone(),
            "components": self.components.detach().clone(),
            "stddev": self.stddev.detach().clone(),
            "image_size": self.image_size,
            "pixels": self.pixels.clone(),
            "uv": None if self.uv is None else self.uv.clone(),
            "metadata": dict(self.metadata),
            "dtype": self.dtype,
        }
        kw.update({k: v for k, v in overrides.items() if k in kw})
        return TextureMapModel(**kw).to(self.device)

    def subset(self, vertex_ids: torch.Tensor) -> LinearModel:
        """Raise ModelError: a texture map has no vertex subset (select pixels instead)."""
        raise ModelError("subset: not defined for texture-map models (select pixels instead)")

    def to_native(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Return the tensors (with pixels and UVs) and metadata for the native file."""
        tensors = self._basis_tensors()
        tensors["pixels"] = self.pixels.detach()
        if self.uv is not None:
            tensors["uv"] = self.uv.detach()
        return tensors, {"image_size": list(self.image_size), "metadata": self.metadata}

    @classmethod
    def from_native(
        cls, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, Any]
    ) -> TextureMapModel:
        """Rebuild the model from the tensors and metadata of a native file."""
        cls._require_basis(tensors)
        if "pixels" not in tensors or "image_size" not in metadata:
            raise ModelError("a texture-map model needs 'pixels' and 'image_size'")
        return cls(
            tensors["mean"],
            tensors["components"],
            tensors["stddev"],
            image_size=tuple(metadata["image_size"]),
            pixels=tensors["pixels"],
            uv=tensors.get("uv"),
            metadata=metadata.get("metadata") or {},
            dtype=tensors["mean"].dtype,
        )
