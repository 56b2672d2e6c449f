"""`torchcranio demo` end to end on a small population."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from torchcranio import ParameterError
from torchcranio.cli import main
from torchcranio.demo import run_demo


def test_demo_end_to_end(tmp_path, capsys):
    res = run_demo(
        out=tmp_path / "demo",
        n=24,
        seed=1,
        progress=False,
        resolution=12,
        n_components=10,
        metric_components=6,
    )
    printed = capsys.readouterr().out
    for name, path in res.files.items():
        assert path.is_file() and path.stat().st_size > 0, name
        assert str(path) in printed
    from torchcranio import load
    from torchcranio.export.onnx import OnnxModel

    model = load(res.files["model (native)"])
    assert model.n_components == 10 and model.triangles is not None
    coeffs = torch.randn(3, 10)
    np.testing.assert_allclose(
        OnnxModel(res.files["model (ONNX)"])(coeffs.numpy()), model(coeffs).numpy(), atol=1e-3
    )
    curves = json.loads(res.files["metrics values"].read_text())
    assert len(curves["compactness"]) == 6
    assert curves["generalisation_mm"][-1] < curves["generalisation_mm"][0]
    grid = cv2.imread(str(res.files["mode grid"]))
    assert grid is not None and (grid != 255).any()
    assert res.numbers["GPA spread after (mm)"] < res.numbers["GPA spread before (mm)"]


def test_demo_cli_reports_bad_arguments(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "x"), "--n", "3", "--quiet"]) == 2
    assert "n: expected an integer >= 10" in capsys.readouterr().err
    with pytest.raises(ParameterError):
        run_demo(out=tmp_path / "y", n=5, progress=False)


def test_demo_fails_loudly_when_onnx_parity_breaks(tmp_path, monkeypatch):
    from torchcranio import NumericalError
    from torchcranio.export import onnx as onnx_export

    original = onnx_export.OnnxModel.__call__

    def corrupted(self, *args, **kwargs):
        return original(self, *args, **kwargs) + 1.0  # one millimetre off everywhere

    monkeypatch.setattr(onnx_export.OnnxModel, "__call__", corrupted)
    with pytest.raises(NumericalError, match="onnx"):
        run_demo(
            out=tmp_path / "bad",
            n=12,
            seed=0,
            progress=False,
            resolution=8,
            n_components=4,
            metric_components=3,
            verbose=False,
        )
