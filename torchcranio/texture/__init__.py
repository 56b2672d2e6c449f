"""Texture: colour from scans into correspondence, and the template's UV layout (thesis §4.5).

- :func:`transfer_vertex_colors`: the scan's colour at each registered vertex (per-vertex
  texture), barycentric on the closest scan triangle, from vertex colours or the texture atlas.
- :func:`transfer_uv_map`: the thesis' pixel embedding (eq. 4.12-4.13 with the affine
  refinement) of a scan's texture atlas into the template's UV layout.
- :func:`template_uv_layout`: the ear-aware conformal UV layout of the head template.

Pure functions on meshes and images; the texture models are built in
:mod:`torchcranio.building.texture`.
"""

from torchcranio.texture.layout import (
    HEAD_CHARTS,
    UVLayout,
    lscm,
    template_uv_layout,
    uv_stretch,
)
from torchcranio.texture.transfer import sample_atlas, transfer_vertex_colors
from torchcranio.texture.uvmap import (
    UVMap,
    dilate,
    rasterise_layout,
    select_candidates,
    transfer_uv_map,
    uv_candidates,
)

__all__ = [
    "HEAD_CHARTS",
    "UVLayout",
    "lscm",
    "template_uv_layout",
    "uv_stretch",
    "transfer_vertex_colors",
    "sample_atlas",
    "UVMap",
    "transfer_uv_map",
    "uv_candidates",
    "select_candidates",
    "rasterise_layout",
    "dilate",
]
