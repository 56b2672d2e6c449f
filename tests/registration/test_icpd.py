"""ICPD (thesis Algorithm 1, steps 4-16) on a synthetic scan with known correspondence."""

from __future__ import annotations

import pytest
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.metrics.correspondence import nearest_point_error, true_correspondence_error
from torchcranio.registration.icpd import icpd


@pytest.fixture(scope="module")
def setting():
    from torchcranio.synthetic import head_template
    from torchcranio.synthetic.scan import scan

    tpl = head_template(8)
    sc = scan(tpl.vertices, seed=2, template=tpl, max_rotation_deg=0.0, max_translation_mm=0.0)
    return tpl, sc


def test_icpd_undoes_an_affine_misalignment(setting):
    tpl, sc = setting
    B = torch.tensor([[1.04, 0.02, 0.0], [0.0, 0.97, 0.03], [0.01, 0.0, 1.02]]).double()
    start = tpl.vertices @ B.T + torch.tensor([2.0, -1.5, 1.0]).double()
    res = icpd(start, sc.vertices, max_loops=6, tol=0.01, low_rank=30)
    before = nearest_point_error(start, sc.vertices, sc.triangles)
    after = nearest_point_error(res.points, sc.vertices, sc.triangles)
    assert float(after) < 0.5 * float(before)
    err = true_correspondence_error(
        res.points, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    err0 = true_correspondence_error(
        start, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    assert float(err.median()) < float(err0.median())
    assert res.loops == len(res.changed) and 1 <= res.loops <= 6
    assert res.changed[-1] < res.changed[0]


def test_icpd_validates_input(setting):
    tpl, sc = setting
    with pytest.raises(ParameterError, match="max_loops"):
        icpd(tpl.vertices, sc.vertices, max_loops=0)
    with pytest.raises(ParameterError, match="trim"):
        icpd(tpl.vertices, sc.vertices, trim=0.5)
    with pytest.raises(ShapeError, match="unbatched"):
        icpd(tpl.vertices[None], sc.vertices)
