"""Texture PCA round trips, textured rendering and the synthetic albedo.

The round trips go through native, LYHM .mat and ONNX (two outputs) files.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import torchcranio
from torchcranio.building import build_model, build_texture_model
from torchcranio.rendering import render
from torchcranio.synthetic import population


@pytest.fixture(scope="module")
def models():
    g = torch.Generator().manual_seed(0)
    maps = torch.rand(6, 24, 24, 3, generator=g, dtype=torch.float64)
    mask = torch.zeros(24, 24, dtype=torch.bool)
    mask[3:20, 2:22] = True
    tex = build_texture_model(maps, mask=mask, uv=torch.rand(7, 3, 2, generator=g))
    shape = build_model(torch.randn(6, 9, 3, generator=g), triangles=torch.tensor([[0, 1, 2]]))
    return shape, tex, maps, mask


def test_texture_map_model_views_and_reconstruction(models):
    _, tex, maps, mask = models
    assert tex.component_images().shape == (5, 24, 24, 3)
    # A training map is reproduced on the mask by its projection (5 = S - 1 components).
    coeffs = tex.project(tex.from_image(maps[2].float()))
    back = tex.images(coeffs)
    torch.testing.assert_close(back[mask], maps[2][mask].float(), atol=1e-4, rtol=0)
    assert float(back[~mask].abs().max()) == 0.0


@pytest.mark.parametrize("fmt", ["native", "mat"])
def test_shape_texture_round_trip(models, tmp_path, fmt):
    shape, tex, _, _ = models
    model = torchcranio.ShapeTextureModel(shape, tex)
    path = tmp_path / ("m.safetensors" if fmt == "native" else "m.mat")
    torchcranio.save(model, path, format=fmt)
    back = torchcranio.load(path)
    assert back.is_texture_map and back.texture.image_size == (24, 24)
    b = torch.randn(3, 5)
    torch.testing.assert_close(back(b, b)[1], model(b, b)[1], atol=1e-5, rtol=0)
    assert torch.equal(back.texture.pixels, tex.pixels)


def test_shape_texture_onnx_two_outputs(models, tmp_path):
    pytest.importorskip("onnxruntime")
    from torchcranio.export.onnx import OnnxModel, to_onnx

    shape, tex, _, _ = models
    model = torchcranio.ShapeTextureModel(shape, tex)
    path = to_onnx(model, tmp_path / "st.onnx")
    session = OnnxModel(path)
    s, t = np.random.default_rng(0).standard_normal((2, 4, 5)).astype(np.float32)
    got = session(s, t)
    assert len(got) == 2
    want = model(torch.from_numpy(s), torch.from_numpy(t))
    for a, b in zip(got, want):
        np.testing.assert_allclose(np.asarray(a), b.numpy(), atol=1e-5)


def test_render_texture_matches_vertex_colours():
    pop = population(1, resolution=10)
    v, f = pop.vertices[0], pop.triangles
    # A texture constant per vertex through per-vertex UVs at the centres of a 2-pixel image.
    texture = torch.tensor([[[1.0, 0.2, 0.1], [0.1, 0.8, 0.3]]])
    uv = torch.where(v[:, :1] > 0, 0.75, 0.25).expand(-1, 2).clone()
    uv[:, 1] = 0.5
    colors = torch.where(v[:, :1] > 0, texture[0, 1], texture[0, 0])
    a = render(v, f, texture=texture, uv=uv, size=96).astype(int)
    b = render(v, f, colors=colors, size=96).astype(int)
    # Identical away from the midline, where the texture blends bilinearly between texels.
    far = np.abs(np.linspace(-1, 1, 96))[None, :] > 0.2
    assert np.abs(a - b)[np.broadcast_to(far, a.shape[:2])].max() <= 1


def test_population_albedo():
    pop = population(6, seed=2, resolution=12)
    assert pop.albedo.shape == (6, pop.template.n_vertices, 3)
    assert float(pop.albedo.min()) >= 0 and float(pop.albedo.max()) <= 1
    # Subjects differ in skin tone; lips are redder than the cheeks.
    assert float(pop.albedo.mean(1).std(0).mean()) > 0.02
    t = pop.template
    lip, cheek = t.landmarks["labiale_inferius"], t.landmarks["exocanthion_l"]
    red_ratio = pop.albedo[:, :, 0] / pop.albedo[:, :, 1]
    assert bool((red_ratio[:, lip] > red_ratio[:, cheek]).all())
    # Same seed, same albedo; the shapes do not depend on it.
    torch.testing.assert_close(population(6, seed=2, resolution=12).albedo, pop.albedo)


def test_texture_mode_grids_show_the_modes():
    from torchcranio.rendering import texture_mode_grid
    from torchcranio.texture import template_uv_layout

    pop = population(8, seed=4, resolution=10)
    shape = build_model(pop.vertices, triangles=pop.triangles)
    per_vertex = torchcranio.ShapeTextureModel(shape, build_texture_model(pop.albedo))
    grid = texture_mode_grid(per_vertex, k=2, size=96, labels=False)
    assert grid.shape[0] > 2 * 96 and grid.shape[1] > 3 * 96
    # ±3 SD along the first mode look different from each other.
    cell = lambda r, c: grid[4 + r * 100 : 4 + r * 100 + 96, 4 + c * 100 : 4 + c * 100 + 96]  # noqa: E731
    assert np.abs(cell(0, 0).astype(int) - cell(0, 2).astype(int)).mean() > 1.0
    layout = template_uv_layout(pop.template)
    maps = torch.rand(8, 32, 32, 3, generator=torch.Generator().manual_seed(1))
    uv_model = torchcranio.ShapeTextureModel(shape, build_texture_model(maps, uv=layout.uv))
    uv_grid = texture_mode_grid(uv_model, k=1, size=96, labels=False)
    assert uv_grid.shape[1] == grid.shape[1]
