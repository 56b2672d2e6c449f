"""The shared input checks."""

from __future__ import annotations

import pytest
import torch

from torchcranio._checks import check_point_set
from torchcranio.errors import NonFiniteError, ShapeError
from torchcranio.metrics import symmetry_contour
from torchcranio.outlines import outline_normals


def test_one_point_set_comes_back_as_n_by_d():
    pts = check_point_set([[0, 0], [1, 0], [0, 1]], "outline", dims=(2,))
    assert pts.shape == (3, 2) and pts.is_floating_point()


@pytest.mark.parametrize("call", [outline_normals, lambda x: symmetry_contour(x, [[0, 1, 2]])])
def test_a_batch_where_one_set_is_expected_is_a_shape_error(call):
    batch = torch.rand(2, 8, 2 if call is outline_normals else 3)
    with pytest.raises(ShapeError, match="expected one"):
        call(batch)


def test_the_point_checks_still_apply():
    with pytest.raises(ShapeError, match="at least 3"):
        check_point_set(torch.zeros(2, 2), "outline", dims=(2,), min_points=3)
    with pytest.raises(NonFiniteError):
        check_point_set(torch.tensor([[0.0, float("nan")]]), "outline", dims=(2,))
