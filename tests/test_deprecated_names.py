"""Renamed public arguments.

The old names still work for one release, warn, and give the same results as the new ones.
"""

from __future__ import annotations

import inspect

import pytest
import torch

from torchcranio._deprecation import renamed_arguments
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.registration import icpd
from torchcranio.symmetry.sagpa import sa_gpa


def test_the_decorator_maps_warns_and_refuses_both():
    @renamed_arguments(n_iter="max_iter")
    def f(x: int, max_iter: int = 3) -> int:
        return x + max_iter

    assert f(1, max_iter=2) == 3
    with pytest.warns(DeprecationWarning, match=r"f\(n_iter=\.\.\.\) is deprecated; use max_iter"):
        assert f(1, n_iter=2) == 3
    with pytest.raises(TypeError, match="both 'n_iter'"):
        f(1, n_iter=2, max_iter=2)
    assert list(inspect.signature(f).parameters) == ["x", "max_iter"]


def test_icpd_target_and_max_iter():
    g = torch.Generator().manual_seed(0)
    y = torch.randn(60, 3, generator=g, dtype=torch.float64)
    x = y + 0.05 * torch.randn(60, 3, generator=g, dtype=torch.float64)
    new = icpd(y, target=x, max_iter=2, low_rank=10)
    with pytest.warns(DeprecationWarning) as caught:
        old = icpd(y, scan=x, max_loops=2, low_rank=10)
    assert {str(w.message).split(";")[1].strip() for w in caught} == {
        "use target=...",
        "use max_iter=...",
    }
    assert torch.equal(old.points, new.points) and old.loops == new.loops


def test_procrustes_meshes():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(4, 30, 3, generator=g, dtype=torch.float64)
    x[..., 0] -= x[..., 0].mean(-1, keepdim=True)
    with pytest.warns(DeprecationWarning, match="use meshes"):
        old = generalized_procrustes(shapes=x)
    assert torch.equal(old.aligned, generalized_procrustes(meshes=x).aligned)
    with pytest.warns(DeprecationWarning, match="use meshes"):
        old_sa = sa_gpa(shapes=x)
    assert torch.equal(old_sa.aligned, sa_gpa(x).aligned)
