"""Software renderer: coverage, z-buffer order, views, colours, PNG and figures.

Coverage is checked against an independent point-in-polygon test.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from matplotlib.path import Path as MplPath

from torchcranio import MeshError, ParameterError, ShapeError
from torchcranio.rendering import (
    add_colorbar,
    image_grid,
    mode_grid,
    render,
    scalar_colors,
    view_rotation,
)
from torchcranio.synthetic import head_template


@pytest.fixture(scope="module")
def head():
    return head_template(12)


def _quad(z: float, x0: float, x1: float):
    v = torch.tensor(
        [[x0, -1.0, z], [x1, -1.0, z], [x1, 1.0, z], [x0, 1.0, z]], dtype=torch.float64
    )
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    return v, f


def test_head_is_where_expected(head):
    img = render(head.vertices, head.triangles, view="front", size=200)
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    mask = (img != 255).any(-1)
    assert 0.25 < mask.mean() < 0.8
    assert not mask[0, 0] and not mask[-1, -1]
    # Left-right balance of a symmetric head seen from the front.
    cols = np.flatnonzero(mask.any(0))
    assert abs((cols.min() + cols.max()) / 2 - 99.5) <= 2
    # Side view (right profile): the face, hence the nose tip, points to the image's right.
    side = render(head.vertices, head.triangles, view="side", size=200)
    smask = (side != 255).any(-1)
    cols = np.flatnonzero(smask.any(0))
    rot = torch.as_tensor(view_rotation("side"))
    cam = head.vertices @ rot.T
    assert float(cam[head.landmarks["pronasale"], 0]) == pytest.approx(float(cam[:, 0].max()))
    assert smask[:, cols.max() - 2].any()


def test_coverage_matches_point_in_polygon(head):
    size = 96
    img = render(head.vertices, head.triangles, view="front", size=size, margin=0.0)
    mask = (img != 255).any(-1)
    # Independent reference: pixel centres inside any projected front-facing triangle.
    v = head.vertices.numpy()
    lo, hi = v[:, :2].min(0), v[:, :2].max(0)
    scale = min(size / (hi - lo))
    cx, cy = (lo + hi) / 2
    px = (v[:, 0] - cx) * scale + size / 2 - 0.5
    py = (cy - v[:, 1]) * scale + size / 2 - 0.5
    f = head.triangles.numpy()
    yy, xx = np.mgrid[0:size, 0:size]
    centres = np.c_[xx.ravel(), yy.ravel()].astype(float)
    ref = np.zeros(size * size, bool)
    for tri in f:
        poly = np.c_[px[tri], py[tri]]
        e1, e2 = poly[1] - poly[0], poly[2] - poly[0]
        area = e1[0] * e2[1] - e1[1] * e2[0]
        if area >= 0:  # back-facing in image coordinates (y down)
            continue
        ref |= MplPath(poly).contains_points(centres, radius=1e-9)
    ref = ref.reshape(size, size)
    iou = (mask & ref).sum() / (mask | ref).sum()
    assert iou > 0.985


@pytest.mark.parametrize("near_first", [True, False])
def test_depth_order(near_first):
    near_v, near_f = _quad(10.0, -1.0, 0.5)
    far_v, far_f = _quad(-10.0, -0.5, 1.0)
    parts = [(near_v, near_f, [1.0, 0.0, 0.0]), (far_v, far_f, [0.0, 0.0, 1.0])]
    if not near_first:
        parts = parts[::-1]
    v = torch.cat([parts[0][0], parts[1][0]])
    f = torch.cat([parts[0][1], parts[1][1] + 4])
    col = torch.tensor([parts[0][2]] * 4 + [parts[1][2]] * 4, dtype=torch.float64)
    img = render(v, f, colors=col, size=64, bounds=(-1, 1, -1, 1), ambient=1.0)
    overlap = img[32, 30]  # x ≈ 0: covered by both quads
    assert overlap[0] > 200 and overlap[2] < 50
    assert img[32, 60][2] > 200 and img[32, 60][0] < 50  # only the far quad
    assert img[32, 4][0] > 200  # only the near quad


def test_colors_and_png(head, tmp_path):
    red = render(head.vertices, head.triangles, colors=(1.0, 0.0, 0.0), size=64)
    mask = (red != 255).any(-1)
    assert (red[mask][:, 0] > red[mask][:, 1]).all()
    path = tmp_path / "head.png"
    img = render(head.vertices, head.triangles, path=str(path), size=64)
    back = cv2.imread(str(path))[:, :, ::-1]
    assert np.array_equal(back, img)


def test_scalar_colors_and_colorbar():
    c = scalar_colors(torch.tensor([0.0, 1.0, 2.0]), cmap="viridis")
    import matplotlib

    ref = np.asarray(matplotlib.colormaps["viridis"]([0.0, 0.5, 1.0]))[:, :3]
    np.testing.assert_allclose(c, ref)
    img = np.full((100, 80, 3), 255, np.uint8)
    out = add_colorbar(img, 0.0, 2.0)
    assert out.shape[0] == 100 and out.shape[1] > 80
    assert (out[:, 80:] != 255).any()


def test_mode_grid_shape_and_content(head):
    from torchcranio.models.linear import LinearModel

    v = head.vertices.float()
    comp = torch.zeros(2, v.shape[0], 3)
    comp[0, :, 0] = 1.0 / v.shape[0] ** 0.5  # mode 1: widen along x
    comp[1, :, 1] = 1.0 / v.shape[0] ** 0.5
    model = LinearModel(v, comp, torch.tensor([300.0, 100.0]), triangles=head.triangles)
    grid = mode_grid(model, k=2, size=64, labels=False)
    pad = 4
    assert grid.shape == (2 * 64 + 3 * pad, 3 * 64 + 4 * pad, 3)
    # -3 SD and +3 SD cells differ from the mean cell.
    cells = [
        grid[pad : pad + 64, pad + j * (64 + pad) : pad + j * (64 + pad) + 64] for j in range(3)
    ]
    assert (cells[0] != cells[1]).any() and (cells[2] != cells[1]).any()
    assert image_grid([[cells[0], cells[1]]]).shape == (64 + 2 * pad, 2 * 64 + 3 * pad, 3)


def test_mode_grid_headers_name_the_views(head):
    from torchcranio.models.linear import LinearModel

    v = head.vertices.float()
    comp = torch.zeros(1, v.shape[0], 3)
    comp[0, :, 0] = 1.0 / v.shape[0] ** 0.5
    model = LinearModel(v, comp, torch.tensor([300.0]), triangles=head.triangles)
    plain = mode_grid(model, k=1, size=64, view=["front", "side"], labels=False)
    named = mode_grid(model, k=1, size=64, view=["front", "side"], labels=True)
    pad, group = 4, 3 * (64 + 4)
    top = named.shape[0] - plain.shape[0]
    assert top > 8 and named.shape[1:] == plain.shape[1:]
    strip = named[:top]
    # Each group of three columns has its view's name above it, and the two names differ.
    halves = [strip[:, pad + g * group : pad + (g + 1) * group - pad] for g in range(2)]
    assert all((h < 128).any() for h in halves)
    assert (halves[0] != halves[1]).any()


def test_bad_inputs(head):
    with pytest.raises(ShapeError):
        render(head.vertices[:, :2], head.triangles)
    with pytest.raises(ParameterError, match="view"):
        render(head.vertices, head.triangles, view="sideways")
    with pytest.raises(ShapeError, match="colors"):
        render(head.vertices, head.triangles, colors=np.zeros((3, 3)))
    with pytest.raises(MeshError, match="triangles"):
        render(head.vertices, head.triangles + 10**6)
