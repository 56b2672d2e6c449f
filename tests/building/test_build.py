"""build_model end to end on synthetic populations with known structure."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchcranio import LinearModel, ParameterError, build_model
from torchcranio.building.build import vertex_mass
from torchcranio.building.pca import pca


def _grid_mesh(n: int = 6):
    u, v = np.meshgrid(np.linspace(0, 50, n), np.linspace(0, 40, n))
    verts = np.stack([u.ravel(), v.ravel(), 0.01 * (u.ravel() - 25) ** 2], 1)
    tri = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            tri += [[a, a + 1, a + n], [a + 1, a + n + 1, a + n]]
    return verts, np.array(tri)


def test_vertex_mass_matches_libigl():
    igl = pytest.importorskip("igl")
    v, f = _grid_mesh()
    ref = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal()
    np.testing.assert_allclose(vertex_mass(torch.from_numpy(v), torch.from_numpy(f)), ref)


def test_gpa_build_recovers_the_population():
    rng = np.random.default_rng(0)
    v, f = _grid_mesh()
    n = v.shape[0]
    modes = rng.normal(size=(3, n, 3))
    coeffs = rng.normal(size=(20, 3)) * [5, 3, 1]
    shapes = v + np.einsum("sk,knd->snd", coeffs, modes)
    moved = np.stack(
        [
            s @ Rotation.random(random_state=i).as_matrix().T + rng.normal(size=3) * 30
            for i, s in enumerate(shapes)
        ]
    )
    model = build_model(torch.from_numpy(moved), triangles=f, dtype=torch.float64)
    assert isinstance(model, LinearModel) and model.triangles.shape == f.shape
    # Three modes of variation plus small rotation effects: three components dominate.
    var = model.stddev.numpy() ** 2
    assert var[:3].sum() / var.sum() > 0.99
    # With all components the training shapes (as aligned) are reproduced up to the variance
    # below the rank threshold.
    aligned = build_model(torch.from_numpy(moved), align="gpa", dtype=torch.float64)
    from torchcranio.geometry.gpa import generalized_procrustes

    ref = generalized_procrustes(torch.from_numpy(moved)).aligned
    recon = aligned(aligned.project(ref))
    torch.testing.assert_close(recon, ref, atol=1e-3, rtol=0)
    assert model.metadata["n_samples"] == 20


def test_align_none_weighted_equals_pca_with_area_mass():
    rng = np.random.default_rng(1)
    v, f = _grid_mesh(5)
    x = v + rng.normal(size=(10, v.shape[0], 3))
    model = build_model(
        torch.from_numpy(x),
        triangles=f,
        weighted=True,
        align=None,
        n_components=4,
        dtype=torch.float64,
    )
    mass = vertex_mass(torch.from_numpy(x).mean(0), torch.from_numpy(f))
    ref = pca(torch.from_numpy(x), weights=mass, n_components=4)
    torch.testing.assert_close(model.components, ref.components)
    torch.testing.assert_close(model.stddev, ref.stddev)
    torch.testing.assert_close(model.weights, mass / mass.mean())
    # Weighted projection of a training shape equals its weighted-PCA coordinates.
    b = model.project(torch.from_numpy(x[:1]))
    y = (x[0] - x.mean(0)).ravel()
    w = np.repeat(model.weights.numpy(), 3)
    c = model.components.numpy().reshape(4, -1)
    np.testing.assert_allclose(b.numpy()[0] * model.stddev.numpy(), (c * w) @ y, atol=1e-9)


def test_errors():
    with pytest.raises(ParameterError, match="weighted"):
        build_model(torch.randn(5, 10, 3), weighted=True)
    with pytest.raises(ParameterError, match="align"):
        build_model(torch.randn(5, 10, 3), align="icp")


def test_meshes_from_trimesh_use_their_faces():
    # A trimesh's .triangles holds corner coordinates; the model must take its .faces.
    import trimesh

    rng = np.random.default_rng(3)
    base = trimesh.creation.icosphere(subdivisions=1, radius=50.0)
    meshes = [
        trimesh.Trimesh(base.vertices + rng.normal(0, 1.0, base.vertices.shape), base.faces)
        for _ in range(4)
    ]
    model = build_model(meshes, n_components=2)
    np.testing.assert_array_equal(model.triangles.numpy(), base.faces)
    assert model.mean.shape == (len(base.vertices), 3)
