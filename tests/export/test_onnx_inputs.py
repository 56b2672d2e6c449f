"""OnnxModel and to_onnx arguments that used to raise untyped numpy / OS errors."""

from __future__ import annotations

import pytest
import torch

from torchcranio import FileFormatError, LinearModel, ParameterError, ShapeError
from torchcranio.export.onnx import OnnxModel, to_onnx


@pytest.fixture(scope="module")
def onnx_model(tmp_path_factory):
    m = LinearModel(torch.zeros(4, 3), torch.eye(12)[:2].reshape(2, 4, 3), torch.tensor([2.0, 1]))
    return m, OnnxModel(to_onnx(m, tmp_path_factory.mktemp("o") / "m.onnx"))


@pytest.mark.parametrize("bad", ["abc", [[1.0, 2.0], [3.0]], [1j], {"a": 1}, object()])
def test_bad_coefficients_are_shape_errors(onnx_model, bad):
    _, om = onnx_model
    with pytest.raises(ShapeError, match="coeffs"):
        om(bad)


def test_lists_and_tensors_still_work(onnx_model):
    m, om = onnx_model
    torch.testing.assert_close(om(torch.tensor([[1.0, -1.0]])), m(torch.tensor([[1.0, -1.0]])))
    assert om([1.0]).shape == (4, 3)


def test_to_onnx_into_a_folder_or_with_a_non_module(tmp_path, onnx_model):
    m, _ = onnx_model
    with pytest.raises(FileFormatError, match="is a folder"):
        to_onnx(m, tmp_path)
    with pytest.raises(ParameterError, match="model: expected a torch.nn.Module"):
        to_onnx("model", tmp_path / "x.onnx")
