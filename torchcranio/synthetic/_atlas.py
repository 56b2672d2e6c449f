"""The colour side of a simulated scan: per-vertex colours and a multi-camera texture atlas.

A multi-camera head scanner (3dMD, Headspace's) photographs the head from several fixed views
and textures each triangle from one of them, so a surface point near a view boundary appears in
more than one image. Here each view is an orthographic camera of the scanner frame aimed at the
scan; its image is the true albedo of the visible surface times the view's own illumination gain
(RGB), with a black background. Each triangle is textured from the view that sees it most
frontally among those in which it is not occluded.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from torchcranio.errors import ParameterError
from torchcranio.structures import TextureAtlas

__all__ = ["default_views", "capture_atlas"]

# (azimuth, elevation) in degrees (azimuth 0 looks at the face, 90 at the subject's left side).
_HEAD_VIEWS = ((0.0, 10.0), (72.0, 10.0), (-72.0, 10.0), (144.0, 10.0), (-144.0, 10.0), (0.0, 80.0))
_FACE_VIEWS = ((0.0, 5.0), (50.0, 5.0), (-50.0, 5.0))


def default_views(partial: Any) -> tuple[tuple[float, float], ...]:
    """Camera views of the simulated scanner.

    Three around the face for ``partial="face"``, else five around the head plus one from above.
    """
    return _FACE_VIEWS if isinstance(partial, str) and partial == "face" else _HEAD_VIEWS


def _check_views(views: Sequence[Any]) -> list[Any]:
    out = list(views)
    if len(out) < 1:
        raise ParameterError(f"views: expected at least one camera view, got {views!r}")
    return out


def capture_atlas(
    points: np.ndarray,
    faces: np.ndarray,
    colour_at: Callable[[np.ndarray, np.ndarray], np.ndarray],
    views: Sequence[Any],
    size: int,
    rng: np.random.Generator,
) -> TextureAtlas:
    """Photograph a scan surface from every view and texture each triangle from one of them.

    Args:
        points: (M, 3) float64 surface points, scanner frame, millimetres.
        faces: (F, 3) int64 triangles on them.
        colour_at: ``colour_at(triangle_ids (P,), barycentrics (P, 3)) -> (P, 3)`` true albedo.
        views: camera views (names, (azimuth, elevation) pairs or (3, 3) rotations).
        size: image side, pixels.
        rng: random generator for the illumination gains.

    Returns:
        :class:`~torchcranio.TextureAtlas` with float32 images (C, size, size, 3).
    """
    from torchcranio.rendering.raster import orthographic_pixels, rasterise

    views = _check_views(views)
    pts = torch.from_numpy(points)
    f = torch.from_numpy(faces)
    n_views = len(views)
    gains = rng.uniform(0.94, 1.06, (n_views, 1)) * (1.0 + rng.normal(0.0, 0.01, (n_views, 3)))
    images = np.zeros((n_views, size * size, 3), np.float32)
    vertex_uv = np.zeros((n_views, len(points), 2))
    facing = np.full((n_views, len(faces)), -np.inf)
    visible = np.zeros((n_views, len(faces)), bool)
    for c, view in enumerate(views):
        xy, cam = orthographic_pixels(pts, view, (size, size), None, 0.04, f)
        pix, tri, bary = rasterise(xy, cam[:, 2], f, (size, size))
        pix, tri, bary = pix.numpy(), tri.numpy(), bary.numpy()
        images[c, pix] = np.clip(colour_at(tri, bary) * gains[c], 0.0, 1.0)
        # Occlusion: a triangle is seen when its centroid is not behind the depth buffer there.
        zbuf = np.full(size * size, -np.inf)
        zbuf[pix] = (bary * cam[:, 2].numpy()[faces[tri]]).sum(1)
        xy_n, z = xy.numpy(), cam[:, 2].numpy()
        centre = xy_n[faces].mean(1)
        cz = z[faces].mean(1)
        col = np.clip(np.round(centre[:, 0]), 0, size - 1).astype(np.int64)
        row = np.clip(np.round(centre[:, 1]), 0, size - 1).astype(np.int64)
        cam_n = cam.numpy()
        normal = np.cross(
            cam_n[faces[:, 1]] - cam_n[faces[:, 0]], cam_n[faces[:, 2]] - cam_n[faces[:, 0]]
        )
        cos = normal[:, 2] / np.maximum(np.linalg.norm(normal, axis=1), 1e-12)
        facing[c] = cos
        visible[c] = (cos > 0.05) & (cz >= zbuf[row * size + col] - 1.0)
        vertex_uv[c] = np.stack([(xy_n[:, 0] + 0.5) / size, 1.0 - (xy_n[:, 1] + 0.5) / size], 1)
    # The most frontal view among those that see the triangle (the most frontal one otherwise).
    score = np.where(visible, facing, facing - 10.0)
    view = np.argmax(score, axis=0)
    uv = vertex_uv[view[:, None], faces]  # (F, 3, 2)
    return TextureAtlas(
        images=torch.from_numpy(images.reshape(n_views, size, size, 3)),
        uv=torch.from_numpy(uv),
        view=torch.from_numpy(view.astype(np.int64)),
        gains=torch.from_numpy(gains),
    )
