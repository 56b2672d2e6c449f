"""Training sets without shape variation.

Rigidly moved copies of one mesh used to give a model of components at 1e-12 mm; they are now
refused, and residue components are dropped.
"""

from __future__ import annotations

import pytest
import torch

from torchcranio import build_model
from torchcranio.building.pca import pca
from torchcranio.camera import axis_angle_to_matrix
from torchcranio.errors import DegenerateInputError
from torchcranio.synthetic import head_template


def _copies(dtype, n=3, seed=0):
    tpl = head_template(8)
    g = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        R = axis_angle_to_matrix(torch.randn(3, generator=g, dtype=torch.float64))
        t = torch.randn(3, generator=g, dtype=torch.float64) * 10
        out.append(tpl.vertices.double() @ R.T + t)
    return torch.stack(out).to(dtype), tpl.triangles


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("weighted", [False, True])
def test_rigid_copies_are_refused(dtype, weighted):
    x, tri = _copies(dtype)
    with pytest.raises(DegenerateInputError, match="meshes: the 3 samples differ only at the"):
        build_model(x, triangles=tri, weighted=weighted)


def test_real_variation_beside_copies_is_kept_and_residue_dropped():
    x, tri = _copies(torch.float64, n=4)
    # One real mode: the last copy is stretched by 1 mm along x.
    x[3, :, 0] *= 1.01
    model = build_model(x, triangles=tri)
    assert model.n_components == 1
    assert float(model.stddev[0]) > 0.1


def test_noise_floor_warns_and_can_be_turned_off():
    # A tiny real mode (per-vertex 1e-3 of a radius-170 shape) and residue below the floor but
    # above the relative cut: the residue is dropped with a warning.
    g = torch.Generator().manual_seed(1)
    mean = torch.randn(50, 3, generator=g, dtype=torch.float64) * 100
    real = torch.randn(6, 1, 1, generator=g, dtype=torch.float64) * 1e-3
    mode = torch.randn(1, 50, 3, generator=g, dtype=torch.float64)
    residue = torch.randn(6, 50, 3, generator=g, dtype=torch.float64) * 1e-7
    data = mean + real * mode + residue
    with pytest.warns(UserWarning, match="noise floor"):
        res = pca(data)
    assert res.stddev.shape == (1,)
    assert pca(data, noise_rtol=0).stddev.shape[0] > 1
