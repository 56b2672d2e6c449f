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


def test_demo_steps_check_what_they_claim(tmp_path):
    from torchcranio import NumericalError
    from torchcranio.demo import (
        align_population,
        build_checked_model,
        model_curves,
        save_and_reload,
        scattered_population,
    )

    pop, scattered = scattered_population(12, seed=2, resolution=8)
    assert scattered.shape == pop.vertices.shape
    # The motions are rigid: every head keeps its shape (pairwise distances).
    a, b = pop.vertices[0, :200], scattered[0, :200]
    d0, d1 = (a[:, None] - a[None]).norm(dim=-1), (b[:, None] - b[None]).norm(dim=-1)
    torch.testing.assert_close(d1, d0, atol=1e-9, rtol=0)
    aligned, spread = align_population(scattered, pop.vertices)
    assert spread["after"] < spread["before"]
    with pytest.raises(NumericalError, match="gpa"):  # a "truth" tighter than GPA can reach
        align_population(scattered, 0.5 * pop.vertices)
    model = build_checked_model(aligned, pop.triangles, n_components=11)
    assert model.n_components == 11
    # Every component kept: each training head is reproduced (the step's own check is on one).
    rec = model(model.project(aligned))
    assert float((rec - aligned).norm(dim=-1).max()) < 0.05
    comp, gen, spec = model_curves(model, aligned, 5)
    assert comp.shape == gen.shape == spec.shape == (5,)
    back = save_and_reload(model, tmp_path / "m.safetensors")
    assert torch.equal(back.mean, model.mean)
