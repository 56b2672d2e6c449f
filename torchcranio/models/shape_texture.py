"""A shape model and a colour model on one topology (thesis §4.5)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from torchcranio._checks import check_mapping
from torchcranio.errors import ModelError, ShapeError
from torchcranio.models.linear import LinearModel

__all__ = ["ShapeTextureModel"]


class ShapeTextureModel(nn.Module):
    """A shape model and a colour model on one topology: per-vertex colours or a texture map.

    Args:
        shape: LinearModel of vertex positions (N, 3), millimetres.
        texture: LinearModel of per-vertex colours (N, 3), RGB in [0, 1], or a
            :class:`~torchcranio.models.texture.TextureMapModel` of texture-map pixels (P, 3)
            (with ``texture.uv`` the template's UV layout and ``texture.images`` the maps).

    ``model(shape_coeffs, texture_coeffs)`` returns ``(vertices (B, N, 3), colours (B, N, 3))``,
    or ``(vertices, pixels (B, P, 3))`` for a texture map.
    """

    def __init__(self, shape: LinearModel, texture: LinearModel) -> None:
        super().__init__()
        if not isinstance(shape, LinearModel) or not isinstance(texture, LinearModel):
            raise ModelError(
                f"shape, texture: expected two LinearModels, got {type(shape).__name__} and "
                f"{type(texture).__name__}"
            )
        per_vertex = not hasattr(texture, "image_size")
        if per_vertex and shape.n_vertices != texture.n_vertices:
            raise ModelError(
                f"texture: expected {shape.n_vertices} vertices to match the shape model, got "
                f"{texture.n_vertices}"
            )
        self.shape = shape
        self.texture = texture

    @property
    def n_vertices(self) -> int:
        """Number of vertices N of the shape model."""
        return self.shape.n_vertices

    @property
    def is_texture_map(self) -> bool:
        """True when the colour model is a texture map (UV-space pixels), not per-vertex."""
        return hasattr(self.texture, "image_size")

    @property
    def triangles(self) -> torch.Tensor | None:
        """(F, 3) triangles of the shape model, or None."""
        return self.shape.triangles

    @property
    def landmarks(self) -> dict[str, int]:
        """Landmark name → vertex index of the shape model."""
        return self.shape.landmarks

    def onnx_inputs(self) -> dict[str, int]:
        """Input name → coefficient count of the exported graph."""
        return {
            "shape_coeffs": self.shape.n_components,
            "texture_coeffs": self.texture.n_components,
        }

    def onnx_outputs(self) -> list[str]:
        """Output names of the exported graph."""
        return ["vertices", "texture_pixels" if self.is_texture_map else "colours"]

    def forward(
        self, shape_coeffs: torch.Tensor, texture_coeffs: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Vertices and colours for shape coefficients (B, k_s) and texture ones (B, k_t).

        ``texture_coeffs=None`` gives the mean colours.
        """
        vertices = self.shape(shape_coeffs)
        if texture_coeffs is None:
            lead = vertices.shape[:-2]
            colours = self.texture.mean.expand(*lead, *self.texture.mean.shape)
        else:
            colours = self.texture(texture_coeffs)
            if colours.shape[:-2] != vertices.shape[:-2]:
                raise ShapeError(
                    f"texture_coeffs: expected batch {tuple(vertices.shape[:-2])} to match "
                    f"shape_coeffs, got {tuple(colours.shape[:-2])}"
                )
        return vertices, colours

    def to_native(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Return the tensors and metadata of both parts for the native file."""
        tensors: dict[str, torch.Tensor] = {}
        meta: dict[str, Any] = {}
        for part in ("shape", "texture"):
            t, m = getattr(self, part).to_native()
            tensors.update({f"{part}.{k}": v for k, v in t.items()})
            meta[part] = m
        if self.is_texture_map:
            meta["texture_class"] = "TextureMapModel"
        return tensors, meta

    @classmethod
    def from_native(
        cls, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, Any]
    ) -> ShapeTextureModel:
        """Rebuild the model from the tensors and metadata of a native file."""
        parts = []
        metadata = check_mapping(metadata, "metadata", ModelError)
        for part in ("shape", "texture"):
            prefix = f"{part}."
            sub = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
            kind: Any = LinearModel
            if part == "texture" and metadata.get("texture_class") == "TextureMapModel":
                from torchcranio.models.texture import TextureMapModel as kind
            parts.append(kind.from_native(sub, metadata.get(part) or {}))
        return cls(*parts)
