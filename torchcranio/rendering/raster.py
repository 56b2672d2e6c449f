"""A headless software renderer: orthographic z-buffer rasterisation with Lambert shading.

Every triangle is rasterised at once: the pixels of all bounding boxes are enumerated in one flat
array, tested with edge functions, and the nearest fragment of each pixel wins through a scatter
``amin`` on the depth (torch). Per-vertex normals and colours are interpolated with the fragment's
barycentric coordinates (Gouraud-style colours, per-pixel Lambert term). No OpenGL, no display.

References: the depth buffer of Catmull (1974, "A subdivision algorithm for computer display of
curved surfaces"); edge-function rasterisation of Pineda (1988, "A parallel algorithm for
polygon rasterization"), with the top-left rule replaced by inclusive edges (shared-edge
pixels are resolved by the depth test).
"""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_finite, check_triangles
from torchcranio.errors import ParameterError, ShapeError

__all__ = [
    "render",
    "view_rotation",
    "VIEWS",
    "save_png",
    "rasterise",
    "sample_image",
    "orthographic_pixels",
]

# Each view: (direction the camera looks along, the image's up direction), head frame.
VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "front": ((0.0, 0.0, -1.0), (0.0, 1.0, 0.0)),
    "back": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
    "left": ((-1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # seen from the subject's left
    "right": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # seen from the subject's right
    "side": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # right profile: the face points image-right
    "top": ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0)),  # from above, nose towards the image top
    "bottom": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "three_quarter": ((-0.6, -0.15, -0.78), (0.0, 1.0, 0.0)),
}


def view_rotation(view: Any) -> np.ndarray:
    """(3, 3) camera rotation whose rows are the image's right, up and towards-viewer axes.

    ``view`` is a name of :data:`VIEWS`, an (azimuth, elevation) pair in degrees (azimuth 0 looks
    at the face, 90 at the subject's left side), or a (3, 3) rotation matrix.
    """
    if isinstance(view, str):
        if view not in VIEWS:
            raise ParameterError(f"view: expected one of {sorted(VIEWS)}, got {view!r}")
        look, up = (np.asarray(a, float) for a in VIEWS[view])
    else:
        arr = np.asarray(view, dtype=float)
        if arr.shape == (3, 3):
            return arr
        if arr.shape != (2,):
            raise ParameterError(
                f"view: expected a name, (azimuth, elevation) or a (3, 3) matrix, got {view!r}"
            )
        az, el = np.deg2rad(arr)
        back = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
        look, up = -back, np.array([0.0, 1.0, 0.0])
    back = -look / np.linalg.norm(look)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return np.stack([right, up, back])


def _vertex_normals(v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    fn = torch.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]], dim=1)
    vn = torch.zeros_like(v).index_add_(0, f.reshape(-1), fn.repeat_interleave(3, 0))
    return vn / vn.norm(dim=1, keepdim=True).clamp_min(1e-12)


def _rasterise(xy: torch.Tensor, depth: torch.Tensor, f: torch.Tensor, h: int, w: int):
    """Nearest visible triangle and barycentric coordinates per pixel.

    xy: (V, 2) pixel coordinates (x right, y down), depth: (V,) larger = nearer.
    Returns pixel ids (P,), triangle ids (P,), barycentrics (P, 3).
    """
    xy = xy.to(torch.float64)
    a, b, c = xy[f[:, 0]], xy[f[:, 1]], xy[f[:, 2]]
    # Signed doubled area in image coordinates (y down): front faces are negative here.
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    lo = torch.minimum(torch.minimum(a, b), c).ceil().clamp(min=0)
    hi = torch.maximum(torch.maximum(a, b), c).floor()
    hi = torch.stack([hi[:, 0].clamp(max=w - 1), hi[:, 1].clamp(max=h - 1)], 1)
    keep = (area < -1e-12) & (hi[:, 0] >= lo[:, 0]) & (hi[:, 1] >= lo[:, 1])
    tri = torch.nonzero(keep).squeeze(1)
    a, b, c, area, lo, hi = a[tri], b[tri], c[tri], area[tri], lo[tri], hi[tri]

    # Barycentric coordinates are affine in the pixel position, λ_i = α_i x + β_i y + γ_i, and
    # so is the depth; written relative to the box corner (small numbers), they are accurate in
    # float32. One gather of 9 per-triangle numbers then serves every fragment of a triangle.
    def plane(p: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, ...]:
        # Edge function of the edge p → q at (lo + (x, y)), divided by the doubled area.
        px, py = p[:, 0] - lo[:, 0], p[:, 1] - lo[:, 1]
        qx, qy = q[:, 0] - lo[:, 0], q[:, 1] - lo[:, 1]
        return (py - qy) / area, (qx - px) / area, (px * qy - qx * py) / area

    a0, b0, g0 = plane(b, c)
    a1, b1, g1 = plane(c, a)
    zt = depth.to(torch.float64)[f[tri]]
    a2, b2, g2 = -a0 - a1, -b0 - b1, 1.0 - g0 - g1
    za = a0 * zt[:, 0] + a1 * zt[:, 1] + a2 * zt[:, 2]
    zb = b0 * zt[:, 0] + b1 * zt[:, 1] + b2 * zt[:, 2]
    zg = g0 * zt[:, 0] + g1 * zt[:, 1] + g2 * zt[:, 2]
    bw = hi[:, 0] - lo[:, 0] + 1
    count = (bw * (hi[:, 1] - lo[:, 1] + 1)).long()
    origin = lo[:, 1] * w + lo[:, 0]  # pixel id of each box's corner (exact in float32)
    # Rows: α0 β0 γ0 α1 β1 γ1 αz βz γz box-width corner; gathered as rows, every later
    # operation runs on contiguous memory.
    coef = torch.stack([a0, b0, g0, a1, b1, g1, za, zb, zg, bw, origin]).to(torch.float32)
    zbuf = torch.full((h * w,), -math.inf, dtype=torch.float32)
    frags = []
    # Chunk the triangles so that the candidate fragments never exceed a few million.
    csum = torch.cumsum(count, 0)
    budget, first = 4_000_000, 0
    while first < tri.numel():
        base = int(csum[first - 1]) if first else 0
        stop = int(torch.searchsorted(csum, torch.tensor(base + budget), right=True))
        stop = max(stop, first + 1)
        cnt = count[first:stop]
        owner = torch.repeat_interleave(torch.arange(first, stop), cnt)
        k = torch.index_select(coef, 1, owner)
        local_start = torch.cumsum(cnt, 0) - cnt
        offs = (torch.arange(owner.numel()) - torch.repeat_interleave(local_start, cnt)).to(
            torch.float32
        )
        dy = torch.floor(offs / k[9])
        dx = offs - dy * k[9]
        l0 = k[0] * dx + k[1] * dy + k[2]
        l1 = k[3] * dx + k[4] * dy + k[5]
        inside = (l0 >= 0) & (l1 >= 0) & (l0 + l1 <= 1.0)
        z = torch.where(inside, k[6] * dx + k[7] * dy + k[8], -math.inf)
        pix = (k[10] + dy * w + dx).long()
        zbuf.scatter_reduce_(0, pix, z, reduce="amax")
        frags.append((pix, owner, z, l0, l1, inside))
        first = stop
    pix_all, tri_all, bary_all = [], [], []
    for pix, owner, z, l0, l1, inside in frags:
        win = torch.nonzero(inside & (z >= zbuf[pix])).squeeze(1)
        u, v = l0[win], l1[win]
        pix_all.append(pix[win])
        tri_all.append(owner[win])
        bary_all.append(torch.stack([u, v, 1.0 - u - v], 1))
    if not pix_all:
        empty = torch.zeros(0, dtype=torch.long)
        return empty, empty, xy.new_zeros((0, 3))
    pix, owner, bary = torch.cat(pix_all), torch.cat(tri_all), torch.cat(bary_all)
    # Ties: keep one fragment per pixel (the last written, consistently for all three arrays).
    slot = torch.full((h * w,), -1, dtype=torch.long)
    slot[pix] = torch.arange(pix.numel())
    sel = slot[slot >= 0]
    return pix[sel], tri[owner[sel]], bary[sel].to(xy.dtype)


def rasterise(
    xy: torch.Tensor, depth: torch.Tensor, triangles: torch.Tensor, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The visible triangle and barycentric coordinates of every covered pixel.

    Args:
        xy: (V, 2) float tensor, pixel coordinates (x right, y down; pixel (i, j) has its
            centre at x = j, y = i).
        depth: (V,) float tensor, larger is nearer (the nearest fragment wins).
        triangles: (F, 3) int64; triangles wound clockwise in these y-down coordinates
            (counter-clockwise seen by a y-up viewer) are drawn, the others culled.
        size: (H, W) image size.

    Returns:
        pixels (P,) int64 flat ids ``i * W + j``, triangles (P,) int64, barycentrics (P, 3).
    """
    return _rasterise(xy, depth, triangles.long(), int(size[0]), int(size[1]))


def sample_image(image: torch.Tensor, uv: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Bilinear samples of an image at UV coordinates (torch ``grid_sample``).

    Args:
        image: (H, W, 3) float tensor.
        uv: (P, 2) UV coordinates, u from the left edge, v from the bottom edge, in [0, 1];
            pixel centres sit at ((j + ½) / W, 1 - (i + ½) / H). Outside: the border colour.
        mode: ``"bilinear"`` or ``"nearest"``.

    Returns:
        (P, 3) colours in the image's dtype.
    """
    if uv.shape[0] == 0:
        return image.new_zeros((0, image.shape[-1]))
    grid = torch.stack([2.0 * uv[:, 0] - 1.0, 1.0 - 2.0 * uv[:, 1]], -1).to(image.dtype)
    out = torch.nn.functional.grid_sample(
        image.permute(2, 0, 1)[None],
        grid[None, None],
        mode=mode,
        padding_mode="border",
        align_corners=False,
    )
    return out[0, :, 0].T


def _corner_uv(uv: Any, n_vertices: int, triangles: torch.Tensor) -> torch.Tensor:
    """(F, 3, 2) per-corner UVs from (V, 2) per-vertex or (F, 3, 2) per-corner ones."""
    t = as_tensor(uv, "uv").to(torch.float32)
    if t.shape == (n_vertices, 2):
        return t[triangles]
    if t.shape == (triangles.shape[0], 3, 2):
        return t
    raise ShapeError(
        f"uv: expected ({n_vertices}, 2) per vertex or ({triangles.shape[0]}, 3, 2) per corner, "
        f"got {tuple(t.shape)}"
    )


def _texture_image(texture: Any) -> torch.Tensor:
    tex = as_tensor(texture, "texture")
    if tex.dim() != 3 or tex.shape[-1] != 3:
        raise ShapeError(f"texture: expected an (H, W, 3) image, got {tuple(tex.shape)}")
    # Finiteness is checked on the sampled colours: a full pass over a large texture would
    # cost more than the rendering.
    return tex.to(torch.float32) / 255.0 if not tex.is_floating_point() else tex.to(torch.float32)


def orthographic_pixels(
    vertices: torch.Tensor,
    view: Any,
    size: tuple[int, int],
    bounds: tuple[float, float, float, float] | None = None,
    margin: float = 0.05,
    triangles: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel coordinates of the renderer's orthographic camera.

    Args:
        vertices: (V, 3) float64 tensor, millimetres.
        view: as for :func:`render`.
        size: (H, W).
        bounds: as for :func:`render`; without ``bounds`` the extent of the vertices used by
            ``triangles`` (all vertices when None) plus the margin is framed.
        margin: as for :func:`render`.
        triangles: optional (F, 3) triangles whose vertices set the framed extent.

    Returns:
        xy: (V, 2) pixel coordinates for :func:`rasterise`; cam: (V, 3) camera-frame
        coordinates (x right, y up, z towards the viewer, millimetres).
    """
    h, w = int(size[0]), int(size[1])
    rot = torch.as_tensor(view_rotation(view), dtype=torch.float64)
    cam = vertices.to(torch.float64) @ rot.T
    if bounds is None:
        seen = cam[torch.unique(triangles)] if triangles is not None and triangles.numel() else cam
        lo, hi = seen[:, :2].min(0).values, seen[:, :2].max(0).values
        pad = margin * float((hi - lo).max())
        x0, x1 = float(lo[0]) - pad, float(hi[0]) + pad
        y0, y1 = float(lo[1]) - pad, float(hi[1]) + pad
    else:
        x0, x1, y0, y1 = (float(b) for b in bounds)
    # One isotropic scale (millimetres per pixel) so that shapes are not distorted.
    scale = min(w / max(x1 - x0, 1e-9), h / max(y1 - y0, 1e-9))
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    xy = torch.stack(
        [(cam[:, 0] - cx) * scale + 0.5 * w - 0.5, (cy - cam[:, 1]) * scale + 0.5 * h - 0.5], 1
    )
    return xy, cam


@contextlib.contextmanager
def _single_thread():
    """Run the rasteriser's many small, memory-bound tensor operations on one intra-op thread.

    On a busy machine, thread hand-offs cost far more than they save (measured 6x).
    """
    previous = torch.get_num_threads()
    if previous > 1:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if previous > 1:
            torch.set_num_threads(previous)


@_single_thread()
def render(
    vertices: Any,
    triangles: Any,
    path: str | None = None,
    view: Any = "front",
    colors: Any = None,
    size: int | tuple[int, int] = 512,
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    bounds: tuple[float, float, float, float] | None = None,
    light: tuple[float, float, float] = (0.3, 0.4, 1.0),
    ambient: float = 0.25,
    margin: float = 0.05,
    texture: Any = None,
    uv: Any = None,
) -> np.ndarray:
    """Render a triangle mesh to an RGB image (orthographic camera, z-buffer, Lambert shading).

    Args:
        vertices: (V, 3) float tensor or array, millimetres, head frame.
        triangles: (F, 3) int tensor or array, counter-clockwise seen from outside.
        path: if given, the image is also written there as a PNG.
        view: a name of :data:`VIEWS` ("front", "side", "top", "left", "right", "back",
            "three_quarter"), an (azimuth, elevation) pair in degrees or a (3, 3) rotation.
        colors: None (light grey), an (3,) RGB colour, or (V, 3) per-vertex colours in [0, 1].
        size: image side in pixels, or (height, width).
        background: RGB in [0, 1].
        bounds: (left, right, bottom, top) of the visible area in camera millimetres; by default
            the mesh's extent plus ``margin``. Pass the same bounds to frame several meshes alike.
        light: direction towards the light in camera coordinates (x right, y up, z to viewer).
        ambient: ambient fraction of the shading, in [0, 1].
        margin: fractional margin around the mesh when ``bounds`` is None.
        texture: an (H, W, 3) texture image (float in [0, 1] or uint8), sampled bilinearly
            at each pixel's interpolated UV; replaces ``colors``.
        uv: with ``texture``: (V, 2) per-vertex or (F, 3, 2) per-corner UV coordinates (u
            from the left, v from the bottom of the texture, in [0, 1]).

    Returns:
        (H, W, 3) uint8 image.

    Example:
        >>> from torchcranio.synthetic import head_template
        >>> t = head_template(12)
        >>> render(t.vertices, t.triangles, view="side", size=128).shape
        (128, 128, 3)
    """
    v = as_tensor(vertices, "vertices")
    v = v.double() if not v.is_floating_point() else v.to(torch.float64)
    if v.dim() != 2 or v.shape[1] != 3:
        raise ShapeError(f"vertices: expected shape (V, 3), got {tuple(v.shape)}")
    check_finite(v, "vertices")
    f = check_triangles(triangles, v.shape[0])
    h, w = (int(size), int(size)) if np.isscalar(size) else (int(size[0]), int(size[1]))
    if h < 2 or w < 2:
        raise ParameterError(f"size: expected at least 2 pixels, got {size!r}")
    if colors is None:
        col = torch.full((v.shape[0], 3), 0.82, dtype=torch.float64)
    else:
        col = as_tensor(colors, "colors").to(torch.float64)
        if col.shape == (3,):
            col = col.expand(v.shape[0], 3)
        if col.shape != (v.shape[0], 3):
            raise ShapeError(f"colors: expected (3,) or ({v.shape[0]}, 3), got {tuple(col.shape)}")
        check_finite(col, "colors")
        col = col.clamp(0.0, 1.0)
    if (texture is None) != (uv is None):
        raise ParameterError("texture, uv: give both (a texture image and its UV coordinates)")
    if texture is not None:
        tex = _texture_image(texture)
        corner_uv = _corner_uv(uv, v.shape[0], f)
    xy, cam = orthographic_pixels(v, view, (h, w), bounds, margin, f)
    # Shading in float32: colours need no more.
    image = torch.empty((h * w, 3), dtype=torch.float32)
    image[:] = torch.as_tensor(background, dtype=torch.float32)
    if f.numel():
        pix, t, bary = _rasterise(xy, cam[:, 2], f, h, w)
        bary = bary.to(torch.float32)
        corners = f[t]
        normals = _vertex_normals(cam, f).to(torch.float32)
        ld = torch.as_tensor(light, dtype=torch.float32)
        ld = ld / ld.norm()
        # Interpolated normal, then its Lambert term: n·l / |n|.
        n = torch.einsum("pk,pkd->pd", bary, normals[corners])
        lambert = ((n @ ld) / n.norm(dim=1).clamp_min(1e-12)).clamp_min(0.0)
        shade = ambient + (1.0 - ambient) * lambert
        if texture is None:
            rgb = torch.einsum("pk,pkd->pd", bary, col.to(torch.float32)[corners])
        else:
            rgb = sample_image(tex, torch.einsum("pk,pkd->pd", bary, corner_uv[t]))
            check_finite(rgb, "texture")
        image[pix] = rgb * shade[:, None]
    out = (image.reshape(h, w, 3).clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).numpy()
    if path is not None:
        save_png(out, path)
    return out


def save_png(image: np.ndarray, path: str) -> str:
    """Write an (H, W, 3) uint8 RGB image as a PNG; returns the path."""
    import os

    import cv2

    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
        raise ShapeError(f"image: expected an (H, W, 3) uint8 array, got {arr.shape} {arr.dtype}")
    directory = os.path.dirname(os.fspath(path))
    if directory:
        os.makedirs(directory, exist_ok=True)
    if not cv2.imwrite(os.fspath(path), np.ascontiguousarray(arr[:, :, ::-1])):
        raise ParameterError(f"path: could not write a PNG to {path!r}")
    return os.fspath(path)
