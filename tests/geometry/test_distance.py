"""Point-to-surface distance against trimesh.proximity, libigl and a brute-force reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from tests.geometry._geometry_meshes import MESHES
from torchcranio.errors import MeshError, ParameterError, ShapeError
from torchcranio.geometry import closest_point_on_triangles, point_to_surface

METHODS = ["kdtree"]
try:
    import igl

    METHODS.append("igl")
except ImportError:
    igl = None


def _queries(v: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Points near the surface, a few far outliers, and some beyond the boundary."""
    rng = np.random.default_rng(seed)
    span = v.max(0) - v.min(0)
    near = v[rng.integers(0, len(v), n)] + rng.normal(scale=0.15 * span.mean() / 5, size=(n, 3))
    far = v.mean(0) + rng.normal(scale=3 * span.max(), size=(n // 10, 3))
    return np.concatenate([near, far])


def _brute_force(q: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Distance to every triangle with trimesh.triangles.closest_point, then the minimum."""
    tris = v[f]
    best = np.full(len(q), np.inf)
    for t in range(len(f)):
        cp = trimesh.triangles.closest_point(np.repeat(tris[t : t + 1], len(q), 0), q)
        best = np.minimum(best, np.linalg.norm(cp - q, axis=1))
    return best


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", ["icosphere_perturbed", "grid_perturbed", "capsule"])
def test_matches_trimesh_proximity(name, method):
    pytest.importorskip("rtree")
    v, f = MESHES[name]
    q = _queries(v, 400, seed=3)
    res = point_to_surface(torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f), method)
    cp, d, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), q)
    np.testing.assert_allclose(res.distance.numpy(), d, atol=1e-7)
    np.testing.assert_allclose(res.point.numpy(), cp, atol=1e-6)
    # The triangle and barycentrics reproduce the point and lie in the triangle.
    bc = res.barycentric.numpy()
    assert (bc >= -1e-12).all() and np.allclose(bc.sum(1), 1.0)
    recon = (bc[:, :, None] * v[f[res.triangle.numpy()]]).sum(1)
    np.testing.assert_allclose(recon, res.point.numpy(), atol=1e-12)


def test_matches_brute_force_on_obtuse_open_grid():
    v, f = MESHES["grid_obtuse"]
    v = v.copy()
    v[:, 2] = np.random.default_rng(4).normal(scale=0.5, size=len(v))
    q = _queries(v, 200, seed=5)
    res = point_to_surface(q, v, f, method="kdtree")
    np.testing.assert_allclose(res.distance.numpy(), _brute_force(q, v, f), atol=1e-12)


@pytest.mark.skipif(igl is None, reason="libigl not installed")
def test_kdtree_and_igl_agree_batched():
    v, f = MESHES["icosphere"]
    g = torch.Generator().manual_seed(6)
    vb = (
        torch.from_numpy(v).unsqueeze(0)
        * torch.tensor([1.0, 1.5], dtype=torch.float64)[:, None, None]
    )
    q = torch.randn(2, 300, 3, dtype=torch.float64, generator=g) * 1.2
    a = point_to_surface(q, vb, torch.from_numpy(f), method="kdtree")
    b = point_to_surface(q, vb, torch.from_numpy(f), method="igl")
    assert a.distance.shape == (2, 300) and a.barycentric.shape == (2, 300, 3)
    assert torch.allclose(a.distance, b.distance, atol=1e-12)
    for k in range(2):
        d2, _, _ = igl.point_mesh_squared_distance(q[k].numpy(), vb[k].numpy(), f)
        np.testing.assert_allclose(a.distance[k].numpy(), np.sqrt(d2), atol=1e-12)


def test_gradients():
    v, f = MESHES["icosphere_perturbed"]
    q = torch.from_numpy(_queries(v, 50, seed=7)).requires_grad_(True)
    vt = torch.from_numpy(v).requires_grad_(True)
    res = point_to_surface(q, vt, f)
    gq, gv = torch.autograd.grad(res.distance.sum(), (q, vt))
    unit = (q - res.point) / res.distance.unsqueeze(1)
    assert torch.allclose(gq, unit.detach(), atol=1e-12)
    # Moving the whole mesh by δ changes each distance by −unit·δ: the gradients balance.
    assert torch.allclose(gv.sum(0), -gq.sum(0), atol=1e-10)


def test_closest_point_on_triangle_regions():
    a, b, c = (torch.tensor(x, dtype=torch.float64) for x in ([0, 0, 0], [1, 0, 0], [0, 1, 0]))
    cases = {
        (0.2, 0.2, 1.0): (0.6, 0.2, 0.2),  # above the face
        (-1.0, -1.0, 0.0): (1.0, 0.0, 0.0),  # corner a
        (2.0, -0.5, 0.0): (0.0, 1.0, 0.0),  # corner b
        (0.5, -1.0, 0.3): (0.5, 0.5, 0.0),  # edge ab
        (1.0, 1.0, 0.0): (0.0, 0.5, 0.5),  # edge bc
        (-1.0, 0.5, 0.0): (0.5, 0.0, 0.5),  # edge ca
    }
    p = torch.tensor(list(cases), dtype=torch.float64)
    want = torch.tensor(list(cases.values()), dtype=torch.float64)
    n = len(cases)
    got = closest_point_on_triangles(p, a.expand(n, 3), b.expand(n, 3), c.expand(n, 3))
    assert torch.allclose(got, want, atol=1e-12)


def test_errors():
    v, f = MESHES["grid"]
    with pytest.raises(MeshError, match="at least one triangle"):
        point_to_surface(v[:3], v, np.zeros((0, 3), dtype=np.int64))
    with pytest.raises(ShapeError, match="points"):
        point_to_surface(v[:, :2], v, f)
    with pytest.raises(ParameterError, match="method"):
        point_to_surface(v, v, f, method="bvh")
    with pytest.raises(ShapeError, match="batch sizes"):
        point_to_surface(np.zeros((2, 4, 3)), np.stack([v] * 3), f)
