"""Colour transfer against the synthetic truth, and the UV map and LSCM against references.

Eq. 4.13 on a crafted two-view case, the UV map re-rendered against the scan, the LSCM against
libigl.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.rendering import render
from torchcranio.structures import Mesh, TextureAtlas
from torchcranio.synthetic import population, scan
from torchcranio.texture import (
    lscm,
    select_candidates,
    template_uv_layout,
    transfer_uv_map,
    transfer_vertex_colors,
    uv_stretch,
)

RES = 14


@pytest.fixture(scope="module")
def subject():
    pop = population(1, seed=41, resolution=RES)
    s = scan(pop.vertices[0], seed=3, albedo=pop.albedo_fields[0], atlas_size=192)
    registered = pop.vertices[0] @ s.rotation.T + s.translation  # the exact correspondence
    return pop, s, registered


def test_vertex_colours_reproduce_true_albedo(subject):
    pop, s, registered = subject
    truth = pop.albedo[0]
    err = (transfer_vertex_colors(registered, s, source="vertex") - truth).abs()
    # Interpolating the scan's vertex colours blurs only the sub-millimetre spots and edges.
    assert float(err.mean()) < 0.01
    assert float(torch.quantile(err.max(1).values, 0.9)) < 0.03
    # From the atlas the per-view illumination gain (0.94-1.06) adds its share.
    gains = s.atlas.gains
    atlas_err = (transfer_vertex_colors(registered, s, source="atlas") - truth).abs()
    assert float(atlas_err.mean()) < 0.1 * float(truth.mean()) + 0.02
    assert float(atlas_err.mean()) > 0.2 * float((gains - 1).abs().mean()) * float(truth.mean())


def test_vertex_colours_of_a_scan_vertex_are_its_own():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=torch.float64)
    colours = torch.tensor([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    mesh = Mesh(v, torch.tensor([[0, 1, 2]]), colors=colours)
    query = torch.tensor([[0.25, 0.25, 2.0], [1.0, 0.0, 0.0]], dtype=torch.float64)
    got = transfer_vertex_colors(query, mesh)
    torch.testing.assert_close(got[0], torch.tensor([0.5, 0.25, 0.25], dtype=torch.float64))
    torch.testing.assert_close(got[1], colours[1])


def test_eq_4_13_picks_the_least_stretched_candidate():
    # Two views; vertex 2 has a candidate in both, the others only in view 0. The compact
    # triangle lies in view 0; mixing in view 1's candidate spans the atlas.
    uv = np.zeros((3, 2, 2))
    ok = np.zeros((3, 2), bool)
    uv[0, 0], uv[1, 0], uv[2, 0] = (0.40, 0.40), (0.44, 0.40), (0.42, 0.44)
    uv[2, 1] = (0.42, 0.44)
    ok[:, 0] = True
    ok[2, 1] = True
    choice, area = select_candidates(uv, ok, np.array([[0, 1, 2]]))
    assert choice.tolist() == [[0, 0, 0]]
    assert area[0] == pytest.approx(0.5 * 0.04 * 0.04)
    # Every corner seen in both views: view 0 puts corner 2 far off (a stretched triangle),
    # view 1 holds a compact copy: the least area picks view 1 for all three corners.
    uv2 = np.zeros((3, 2, 2))
    uv2[0, 0], uv2[1, 0], uv2[2, 0] = (0.40, 0.40), (0.44, 0.40), (0.42, 0.90)
    uv2[0, 1], uv2[1, 1], uv2[2, 1] = (0.50, 0.50), (0.54, 0.50), (0.52, 0.54)
    choice, area = select_candidates(uv2, np.ones((3, 2), bool), np.array([[0, 1, 2]]))
    assert choice.tolist() == [[1, 1, 1]]
    assert area[0] == pytest.approx(0.5 * 0.04 * 0.04)


def _masked_ssim(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    from kornia.metrics import ssim

    ta = torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255
    tb = torch.from_numpy(b).permute(2, 0, 1)[None].float() / 255
    m = ssim(ta, tb, 11)[0].mean(0).numpy()
    return float(m[mask].mean())


def test_uv_map_rerenders_like_the_scan(subject):
    pop, s, registered = subject
    layout = template_uv_layout(pop.template)
    uv_map = transfer_uv_map(registered, s, layout, size=256)
    assert uv_map.image.shape == (256, 256, 3) and bool(uv_map.mask.any())
    image, uv = s.atlas.tiled()
    kw = {"view": "front", "size": 160, "ambient": 1.0, "background": (0, 0, 0)}
    bounds_scan = render(s.vertices, s.triangles, texture=image, uv=uv, **kw)
    ours = render(registered, pop.triangles, texture=uv_map.image, uv=layout.uv, **kw)
    per_vertex = render(
        registered, pop.triangles, colors=transfer_vertex_colors(registered, s, "atlas"), **kw
    )
    import cv2

    # The scan's silhouette less a 3-pixel band (the two meshes' outlines differ slightly).
    inside = (bounds_scan.max(-1) > 0).astype(np.uint8)
    mask = cv2.erode(inside, np.ones((7, 7), np.uint8)) > 0
    s_uv = _masked_ssim(bounds_scan, ours, mask)
    s_vertex = _masked_ssim(bounds_scan, per_vertex, mask)
    # Within 0.2 of a perfect score (the geometry differs: template vs scan triangulation),
    # and closer to the scan than the per-vertex colours.
    assert s_uv > 0.8
    assert s_uv > s_vertex
    # Both torch and OpenCV lookups give the same map.
    other = transfer_uv_map(registered, s, layout, size=256, backend="torch")
    torch.testing.assert_close(other.image, uv_map.image, atol=2e-3, rtol=0)


def test_layout_has_no_flips_and_low_stretch():
    pop = population(1, resolution=12)
    layout = template_uv_layout(pop.template)
    st = uv_stretch(pop.template.vertices, layout)
    assert layout.uv.min() >= 0 and layout.uv.max() <= 1
    assert int(st["flipped"].sum()) == 0
    assert float(np.median(st["anisotropy"])) < 1.25
    names = layout.chart_names
    assert {"face", "ear_l", "ear_r", "side_l", "side_r"} <= set(names)
    # Face and ears get more texels per square millimetre than the sides.
    density = 1.0 / (st["sigma"][:, 0] * st["sigma"][:, 1])
    chart = layout.chart.numpy()
    face = np.median(density[chart == names.index("face")])
    side = np.median(density[chart == names.index("side_l")])
    assert face > 2.0 * side


def test_lscm_matches_libigl():
    igl = pytest.importorskip("igl")
    pop = population(1, resolution=10)
    t = pop.template
    ids = torch.cat([t.regions[r] for r in ("face", "eyes", "nose", "mouth")]).numpy()
    f = t.triangles.numpy()
    keep = np.isin(f, ids).all(1)
    used, local = np.unique(f[keep], return_inverse=True)
    v = t.vertices.numpy()[used]
    local = local.reshape(-1, 3)
    pins, pin_uv = np.array([0, len(used) // 2]), np.array([[0.0, 0.0], [1.0, 0.0]])
    ref = igl.lscm(v, local, pins, pin_uv)
    ref = ref[0] if isinstance(ref, tuple) else ref
    np.testing.assert_allclose(lscm(v, local, pins, pin_uv), ref, atol=1e-9)


def test_atlas_views_overlap_and_gain(subject):
    _, s, _ = subject
    atlas = s.atlas
    assert isinstance(atlas, TextureAtlas) and atlas.n_views >= 3
    assert atlas.uv.shape == (s.n_triangles, 3, 2)
    # Overlap: a frontal triangle textured from view 0 is also seen (in colour) by view 1.
    seen = (atlas.images.reshape(atlas.n_views, -1, 3).max(-1).values > 0).float().mean(1)
    assert bool((seen > 0.1).all())
    assert atlas.gains.shape == (atlas.n_views, 3)
    assert float((atlas.gains - 1).abs().max()) > 0.01


def test_uv_map_accepts_plain_uvs_and_rejects_bad_input(subject):
    from torchcranio.errors import MeshError, ParameterError

    pop, s, registered = subject
    layout = template_uv_layout(pop.template)
    mesh = Mesh(registered, pop.triangles)
    a = transfer_uv_map(mesh, s, layout.uv, size=64)
    b = transfer_uv_map(registered, s, layout, size=64)
    # One chart instead of five only changes which neighbours may refine a triangle.
    assert float((a.image - b.image).abs().mean()) < 0.01
    with pytest.raises(ParameterError, match="template_uv"):
        transfer_uv_map(registered, s, layout.uv, size=64)
    with pytest.raises(ParameterError, match="size"):
        transfer_uv_map(registered, s, layout, size=4)
    with pytest.raises(MeshError, match="colours"):
        transfer_vertex_colors(registered, Mesh(s.vertices, s.triangles))
