"""Cotangent Laplacian and mass matrices against libigl; uniform Laplacian by definition."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests.geometry._geometry_meshes import MESHES
from torchcranio.errors import MeshError, ParameterError, ShapeError
from torchcranio.geometry import (
    cotangent_laplacian,
    edges,
    mass_matrix,
    to_scipy_sparse,
    triangle_areas,
    uniform_laplacian,
)

igl = pytest.importorskip("igl")

KINDS = {
    "barycentric": "MASSMATRIX_TYPE_BARYCENTRIC",
    "voronoi": "MASSMATRIX_TYPE_VORONOI",
    "full": "MASSMATRIX_TYPE_FULL",
}


def test_obtuse_fixture_is_obtuse():
    v, f = MESHES["grid_obtuse"]
    p = v[f]
    e = np.stack([p[:, 2] - p[:, 1], p[:, 0] - p[:, 2], p[:, 1] - p[:, 0]], 1)
    sq = (e**2).sum(-1)
    assert ((sq.sum(1, keepdims=True) - 2 * sq) < 0).any(1).all()


def test_cotangent_laplacian_matches_libigl(test_mesh):
    name, v, f = test_mesh
    L = cotangent_laplacian(torch.from_numpy(v), torch.from_numpy(f))
    assert L.is_sparse and L.shape == (len(v), len(v)) and L.dtype == torch.float64
    ref = igl.cotmatrix(v, f)
    assert abs(to_scipy_sparse(L) - ref).max() < 1e-8, name
    # Rows sum to zero and the matrix is symmetric.
    Ld = L.to_dense()
    assert torch.allclose(Ld.sum(1), torch.zeros(len(v), dtype=torch.float64), atol=1e-10)
    assert torch.allclose(Ld, Ld.T, atol=1e-12)


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_mass_matrix_matches_libigl(test_mesh, kind):
    name, v, f = test_mesh
    M = mass_matrix(torch.from_numpy(v), torch.from_numpy(f), kind=kind)
    ref = igl.massmatrix(v, f, getattr(igl, KINDS[kind]))
    assert abs(to_scipy_sparse(M) - ref).max() < 1e-8, (name, kind)
    # Every kind distributes exactly the total surface area.
    area = float(triangle_areas(torch.from_numpy(v), torch.from_numpy(f)).sum())
    assert float(M.to_dense().sum()) == pytest.approx(area, rel=1e-12)


def test_cotangent_laplacian_linear_precision_on_flat_grid():
    # On a planar mesh the cotangent Laplacian annihilates linear functions at interior vertices.
    v, f = MESHES["grid_obtuse"]
    L = cotangent_laplacian(torch.from_numpy(v), torch.from_numpy(f)).to_dense()
    interior = torch.from_numpy(np.setdiff1d(np.arange(len(v)), igl.boundary_loop(f)))
    lin = torch.from_numpy(v[:, :2] @ np.array([0.3, -1.7]))
    assert torch.allclose(
        (L @ lin)[interior], torch.zeros(len(interior), dtype=torch.float64), atol=1e-10
    )


def test_float32_and_gradients():
    v, f = MESHES["icosphere_perturbed"]
    vt = torch.from_numpy(v).float().requires_grad_(True)
    L = cotangent_laplacian(vt, torch.from_numpy(f))
    assert L.dtype == torch.float32
    energy = (torch.sparse.mm(L, vt) * vt).sum()
    energy.backward()
    assert vt.grad is not None and torch.isfinite(vt.grad).all()
    # Dirichlet energy -tr(XᵀLX) = 2 × area gradient... check it against finite differences.
    v64 = torch.from_numpy(v).requires_grad_(True)
    e = (torch.sparse.mm(cotangent_laplacian(v64, torch.from_numpy(f)), v64) * v64).sum()
    (g,) = torch.autograd.grad(e, v64)
    d = torch.zeros_like(v64)
    d[3, 1] = 1e-6
    with torch.no_grad():
        ep = (
            torch.sparse.mm(cotangent_laplacian(v64 + d, torch.from_numpy(f)), v64 + d) * (v64 + d)
        ).sum()
        em = (
            torch.sparse.mm(cotangent_laplacian(v64 - d, torch.from_numpy(f)), v64 - d) * (v64 - d)
        ).sum()
    assert float(g[3, 1]) == pytest.approx(float(ep - em) / 2e-6, rel=1e-5)


def test_degenerate_triangle_contributes_nothing():
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0]], dtype=torch.float64)
    f = torch.tensor([[0, 1, 2], [0, 1, 3]])  # second triangle is collinear
    L = cotangent_laplacian(v, f).to_dense()
    assert torch.isfinite(L).all()
    assert torch.all(L[3] == 0)
    M = mass_matrix(v, f, kind="voronoi").to_dense()
    assert torch.isfinite(M).all() and float(M[3, 3]) == 0.0


def test_uniform_laplacian():
    v, f = MESHES["grid"]
    L = uniform_laplacian(torch.from_numpy(f), len(v)).to_dense()
    e = edges(torch.from_numpy(f))
    A = torch.zeros(len(v), len(v), dtype=torch.float64)
    A[e[:, 0], e[:, 1]] = 1
    A[e[:, 1], e[:, 0]] = 1
    assert torch.equal(L, A - torch.diag(A.sum(1)))
    # igl's adjacency matrix is an independent count of the same edges.
    assert np.array_equal(igl.adjacency_matrix(f).toarray(), A.numpy())
    Ln = uniform_laplacian(f, len(v) + 1, normalized=True).to_dense()
    assert torch.allclose(Ln[:-1].sum(1), torch.zeros(len(v), dtype=torch.float64))
    assert torch.all(Ln[-1] == 0)  # an isolated vertex gets a zero row
    assert torch.allclose(torch.diag(Ln)[:-1], -torch.ones(len(v), dtype=torch.float64))


def test_edges_example():
    assert edges(torch.tensor([[0, 1, 2], [0, 2, 3]])).tolist() == [
        [0, 1],
        [0, 2],
        [0, 3],
        [1, 2],
        [2, 3],
    ]


def test_bad_inputs():
    v, f = MESHES["grid"]
    with pytest.raises(ShapeError, match="vertices"):
        cotangent_laplacian(torch.zeros(4, 2), f)
    with pytest.raises(MeshError, match="triangles"):
        cotangent_laplacian(v, f + 1000)
    with pytest.raises(ShapeError, match="triangles"):
        mass_matrix(v, f.astype(float))
    with pytest.raises(ParameterError, match="kind"):
        mass_matrix(v, f, kind="lumped")
