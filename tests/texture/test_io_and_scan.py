"""Textured mesh files (OBJ + MTL + PNG, PLY vertex colours) and the scan's colour truth."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.io import load_mesh, save_mesh
from torchcranio.synthetic import population, scan


@pytest.fixture(scope="module")
def coloured():
    pop = population(1, seed=17, resolution=10)
    s = scan(pop.vertices[0], seed=4, albedo=pop.albedo_fields[0], atlas_size=64, outliers=0.01)
    return pop, s


def test_textured_obj_round_trip(coloured, tmp_path):
    _, s = coloured
    path = save_mesh(s, tmp_path / "scan.obj")
    assert (tmp_path / "scan.mtl").is_file() and (tmp_path / "scan.png").is_file()
    back = load_mesh(path, dtype=torch.float64)
    assert torch.equal(back.triangles, s.triangles)
    torch.testing.assert_close(back.vertices, s.vertices, atol=1e-5, rtol=0)
    image, uv = s.atlas.tiled()
    assert back.atlas.n_views == 1
    torch.testing.assert_close(back.atlas.uv, uv, atol=1e-8, rtol=0)
    # 8-bit PNG: within half a grey level.
    assert float((back.atlas.images[0] - image).abs().max()) <= 0.5 / 255 + 1e-6


def test_ply_vertex_colours_round_trip(coloured, tmp_path):
    _, s = coloured
    back = load_mesh(save_mesh(s, tmp_path / "scan.ply"), dtype=torch.float64)
    assert float((back.colors - s.colors).abs().max()) <= 0.5 / 255 + 1e-9


def test_scan_colours_are_the_true_albedo(coloured):
    pop, s = coloured
    t = pop.template
    ok = ~s.is_outlier
    # The albedo at each scan vertex's ground-truth source point on the template.
    rest = (t.vertices[t.triangles[s.source_triangle[ok]]] * s.source_barycentric[ok, :, None]).sum(
        1
    )
    truth = pop.albedo_fields[0](rest.numpy())
    np.testing.assert_allclose(s.colors[ok].numpy(), truth, atol=1e-12)
    assert s.colors.shape == (s.n_vertices, 3)
    assert float(s.colors.min()) >= 0 and float(s.colors.max()) <= 1


def test_atlas_pixels_are_gain_times_albedo(coloured):
    _, s = coloured
    atlas = s.atlas
    # Sample each triangle's centroid in its view: the true colour times the view's gain.
    f = s.triangles
    centre_uv = atlas.uv.mean(1)
    from torchcranio.texture import sample_atlas

    got = sample_atlas(atlas, atlas.view.numpy(), centre_uv.numpy(), backend="torch")
    want = (s.colors[f].mean(1) * atlas.gains[atlas.view]).clamp(0, 1).numpy()
    # Nearest-pixel error on a 64-pixel image: the median triangle matches closely.
    assert float(np.median(np.abs(got - want).max(1))) < 0.05
