"""Fixtures for the geometry tests (the meshes themselves live in _geometry_meshes.py)."""

from __future__ import annotations

import pytest

from tests.geometry._geometry_meshes import MESHES


@pytest.fixture(params=sorted(MESHES))
def test_mesh(request):
    """(name, vertices (V, 3) float64 numpy, triangles (F, 3) int64 numpy)."""
    v, f = MESHES[request.param]
    return request.param, v.copy(), f.copy()
