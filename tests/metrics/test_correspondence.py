"""Correspondence metrics against closed forms on planes, spheres and the synthetic template."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.metrics.correspondence import (
    landmark_error,
    nearest_point_error,
    surface_points,
    symmetry_contour,
    symmetry_contour_error,
    tangential_error,
    true_correspondence_error,
)


def _grid(n: int = 12, spacing: float = 2.0):
    """A flat triangulated grid in z = 0, millimetres."""
    xs, ys = torch.meshgrid(torch.arange(n) * spacing, torch.arange(n) * spacing, indexing="ij")
    v = torch.stack([xs.reshape(-1), ys.reshape(-1), torch.zeros(n * n)], 1).double()
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            f += [[a, b, c], [a, c, d]]
    return v, torch.tensor(f)


def _samples(f: torch.Tensor, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    tri = torch.randint(0, f.shape[0], (n,), generator=g)
    b = torch.rand(n, 3, generator=g, dtype=torch.float64)
    return tri, b / b.sum(1, keepdim=True)


def test_nearest_point_error_of_an_offset_plane():
    v, f = _grid()
    lifted = v + torch.tensor([0.0, 0.0, 1.5], dtype=torch.float64)
    # To the surface: exactly the offset; to the vertices alone: the same here (on top of them).
    torch.testing.assert_close(nearest_point_error(lifted, v, f), torch.tensor(1.5).double())
    torch.testing.assert_close(nearest_point_error(lifted, v), torch.tensor(1.5).double())
    # Half a cell sideways: zero to the surface, half the spacing (and more) to the vertices.
    slid = v[:10] + torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    assert float(nearest_point_error(slid, v, f)) < 1e-12
    assert float(nearest_point_error(slid, v, reduction="median")) == pytest.approx(1.0)
    per = nearest_point_error(torch.stack([lifted, v]), v, f, reduction="none")
    assert per.shape == (2, v.shape[0])
    torch.testing.assert_close(per.mean(1), torch.tensor([1.5, 0.0]).double())


def test_landmark_error_closed_form():
    v = torch.zeros(5, 3, dtype=torch.float64)
    lm = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0]], dtype=torch.float64)
    err = landmark_error(v, torch.tensor([1, 3]), lm)
    torch.testing.assert_close(err, torch.tensor([5.0, 2.0]).double())
    assert float(landmark_error(v, torch.tensor([1, 3]), lm, reduction="mean")) == 3.5
    with pytest.raises(ShapeError, match="landmarks"):
        landmark_error(v, torch.tensor([1, 3, 4]), lm)


def test_surface_points_reproduce_vertices_and_centroids():
    v, f = _grid(4)
    tri = torch.tensor([0, 3, -1])
    bary = torch.tensor([[1.0, 0.0, 0.0], [1 / 3, 1 / 3, 1 / 3], [1.0, 0.0, 0.0]]).double()
    p = surface_points(v, f, tri, bary)
    torch.testing.assert_close(p[0], v[f[0, 0]])
    torch.testing.assert_close(p[1], v[f[3]].mean(0))
    assert bool(torch.isnan(p[2]).all())


def test_true_and_tangential_error_split_a_known_displacement():
    v, f = _grid()
    tri, bary = _samples(f, 300)
    scan = surface_points(v, f, tri, bary)
    zero = true_correspondence_error(v, f, scan, tri, bary)
    assert float(zero.abs().max()) < 1e-12
    # A shift along the normal is all shape error, no sliding; a shift in the plane is all sliding.
    normal = torch.tensor([0.0, 0.0, 0.8], dtype=torch.float64)
    tangent = torch.tensor([0.6, -0.8, 0.0], dtype=torch.float64)
    e_n = true_correspondence_error(v + normal, f, scan, tri, bary)
    torch.testing.assert_close(e_n, torch.full_like(e_n, 0.8))
    assert float(tangential_error(v + normal, f, scan, tri, bary).abs().max()) < 1e-12
    slid = v + tangent + normal
    torch.testing.assert_close(
        tangential_error(slid, f, scan, tri, bary, reduction="mean"), torch.tensor(1.0).double()
    )
    torch.testing.assert_close(
        true_correspondence_error(slid, f, scan, tri, bary, reduction="median"),
        torch.tensor(math.hypot(1.0, 0.8)).double(),
    )
    # Given normals give the same split.
    normals = torch.tensor([0.0, 0.0, 1.0]).double().expand(scan.shape[0], 3)
    torch.testing.assert_close(
        tangential_error(slid, f, scan, tri, bary, normals=normals),
        tangential_error(slid, f, scan, tri, bary),
    )


def test_points_without_a_source_are_left_out():
    v, f = _grid()
    tri, bary = _samples(f, 50)
    scan = surface_points(v, f, tri, bary)
    scan = torch.cat([scan, torch.full((5, 3), 999.0, dtype=torch.float64)])
    tri = torch.cat([tri, torch.full((5,), -1)])
    bary = torch.cat([bary, torch.zeros(5, 3, dtype=torch.float64)])
    err = true_correspondence_error(v, f, scan, tri, bary)
    assert err.shape == (50,)
    assert float(err.max()) < 1e-12


def test_symmetry_contour_error_measures_sideways_slide_only():
    from torchcranio.synthetic import head_template

    tpl = head_template(8)
    contour = symmetry_contour(tpl.vertices, tpl.triangles, samples_per_segment=16)
    assert float(contour[:, 0].abs().max()) < 1e-12
    ids = (tpl.sym == torch.arange(tpl.n_vertices)).nonzero()[:, 0]
    assert float(symmetry_contour_error(tpl.vertices, ids, contour)) < 1e-12
    sideways = tpl.vertices + torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
    sce = symmetry_contour_error(sideways, ids, contour, reduction="none")
    torch.testing.assert_close(sce, torch.full_like(sce, 2.0))


def test_metric_arguments_are_checked():
    v, f = _grid(4)
    with pytest.raises(ParameterError, match="reduction"):
        nearest_point_error(v, v, reduction="sum")
    with pytest.raises(ShapeError, match="source_triangle"):
        true_correspondence_error(v, f, v[:3], torch.tensor([0, 1]), torch.zeros(2, 3))
    with pytest.raises(ParameterError, match="source_triangle"):
        true_correspondence_error(v, f, v[:1], torch.tensor([999]), torch.ones(1, 3) / 3)


def test_nearest_point_error_matches_trimesh():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    v = torch.tensor(sphere.vertices)
    f = torch.tensor(sphere.faces)
    g = torch.Generator().manual_seed(2)
    q = 85.0 * torch.nn.functional.normalize(torch.randn(200, 3, generator=g).double(), dim=1)
    _, ref, _ = trimesh.proximity.closest_point(sphere, q.numpy())
    ours = nearest_point_error(q, v, f, reduction="none")
    torch.testing.assert_close(ours, torch.tensor(ref), atol=1e-9, rtol=0)
