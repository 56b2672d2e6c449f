"""Headless pictures: a software z-buffer renderer, colour maps and figure grids.

``torchcranio.render(vertices, triangles, path=None, view="front", colors=None, size=512)``
returns an (H, W, 3) uint8 image (and writes a PNG when ``path`` is given); no display, no OpenGL.
"""

from torchcranio.rendering.colormaps import add_colorbar, scalar_colors
from torchcranio.rendering.grid import image_grid, mode_grid, texture_mode_grid
from torchcranio.rendering.raster import (
    VIEWS,
    orthographic_pixels,
    rasterise,
    render,
    sample_image,
    save_png,
    view_rotation,
)

__all__ = [
    "render",
    "rasterise",
    "orthographic_pixels",
    "sample_image",
    "save_png",
    "view_rotation",
    "VIEWS",
    "scalar_colors",
    "add_colorbar",
    "image_grid",
    "mode_grid",
    "texture_mode_grid",
]
