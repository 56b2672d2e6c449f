"""Arguments of LinearModel that used to be accepted with a warning, or raised untyped errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio import LinearModel, ModelError, ShapeError


def _model() -> LinearModel:
    return LinearModel(torch.ones(4, 3), torch.eye(12)[:2].reshape(2, 4, 3), torch.tensor([2.0, 1]))


@pytest.mark.parametrize(
    "coeffs", [torch.tensor([[1.0 + 2.0j, 0.0]]), np.array([1.0 + 0.5j]), [[1j, 0]]]
)
def test_complex_coefficients_are_refused(coeffs):
    with pytest.raises(ShapeError, match="coeffs: expected real numbers, got complex"):
        _model()(coeffs)


def test_no_coefficients_give_the_mean():
    m = _model()
    out = m(torch.zeros(2, 0))
    assert out.shape == (2, 4, 3)
    torch.testing.assert_close(out, m.mean.expand(2, 4, 3))
    torch.testing.assert_close(m(torch.zeros(0)), m.mean)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"landmarks": {"a": "x"}}, r"landmarks\['a'\]: expected a vertex index"),
        ({"landmarks": [1, 2]}, "landmarks: expected a mapping"),
        ({"landmarks": {"a": 1.5}}, r"landmarks\['a'\]"),
        ({"metadata": [1, 2]}, "metadata: expected a mapping"),
        ({"triangles": [[0, 1, 2.5]]}, "triangles: expected integer"),
        ({"triangles": [[0, 1, 2, 3]]}, r"triangles: expected shape \(F, 3\)"),
    ],
)
def test_bad_model_arguments_are_model_errors(kwargs, match):
    with pytest.raises(ModelError, match=match):
        LinearModel(torch.ones(4, 3), torch.eye(12)[:2].reshape(2, 4, 3), [2.0, 1.0], **kwargs)


def test_whole_number_landmarks_are_accepted():
    m = LinearModel(
        torch.ones(4, 3),
        torch.eye(12)[:2].reshape(2, 4, 3),
        [2.0, 1.0],
        landmarks={"a": np.int32(1), "b": torch.tensor(2), "c": 3.0},
    )
    assert m.landmarks == {"a": 1, "b": 2, "c": 3}
