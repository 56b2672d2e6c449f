"""ONNX export: onnxruntime equals torch within 1e-5 relative, dynamic batch, call signature."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from torchcranio import LinearModel, NonFiniteError, ParameterError, ShapeError, ShapeTextureModel
from torchcranio.cli import main as cli_main
from torchcranio.export import OnnxModel, export_model_file, to_onnx
from torchcranio.io import save


def _model(n=50, k=8, seed=0, dtype=torch.float32) -> LinearModel:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, k)))
    return LinearModel(
        rng.normal(size=(n, 3)) * 80,
        q.T.reshape(k, n, 3),
        np.linspace(30, 1, k),
        triangles=[[0, 1, 2]],
        dtype=dtype,
    )


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_linear_model_parity_any_batch(tmp_path, dtype):
    model = _model(dtype=dtype)
    path = to_onnx(model, tmp_path / "m.onnx")
    runner = OnnxModel(path)
    assert runner.input_names == ["coeffs"] and runner.output_names == ["vertices"]
    assert runner.info["n_vertices"] == 50 and runner.info["n_components"] == 8
    for b in (1, 3, 17):
        c = torch.randn(b, 8, dtype=dtype)
        got = runner(c)
        assert isinstance(got, torch.Tensor) and got.shape == (b, 50, 3) and got.dtype == dtype
        assert _rel(got, model(c)) <= 1e-5
        got_np = runner(c.numpy())
        assert isinstance(got_np, np.ndarray)
        assert _rel(got_np, model(c)) <= 1e-5
    # Fewer coefficients are padded with zeros, unbatched input gives unbatched output.
    c = torch.randn(4)
    assert _rel(runner(c), model(c)) <= 1e-5 and runner(c).shape == (50, 3)
    with pytest.raises(ShapeError, match="coefficients"):
        runner(torch.randn(2, 9))
    with pytest.raises(NonFiniteError):
        runner(np.full((1, 8), np.nan))


def test_graph_is_one_gemm(tmp_path):
    import onnx

    path = to_onnx(_model(), tmp_path / "m.onnx")
    ops = [n.op_type for n in onnx.load(str(path)).graph.node]
    assert ops.count("Gemm") + ops.count("MatMul") == 1


def test_shape_texture_and_generic_modules(tmp_path):
    st = ShapeTextureModel(_model(k=6), _model(k=3, seed=1))
    runner = OnnxModel(to_onnx(st, tmp_path / "st.onnx"))
    assert runner.input_names == ["shape_coeffs", "texture_coeffs"]
    s, t = torch.randn(5, 6), torch.randn(5, 3)
    v, c = runner(s, t)
    v_ref, c_ref = st(s, t)
    assert _rel(v, v_ref) <= 1e-5 and _rel(c, c_ref) <= 1e-5
    v, c = runner(shape_coeffs=s)  # texture omitted: mean colours, as in the module
    assert _rel(c, st(s)[1]) <= 1e-5

    class TwoInputs(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.a = nn.Linear(4, 6)

        def forward(self, x, y):
            return self.a(x) * y.sum(-1, keepdim=True)

    mod = TwoInputs()
    with pytest.raises(ParameterError, match="example_inputs"):
        to_onnx(mod, tmp_path / "g.onnx")
    path = to_onnx(mod, tmp_path / "g.onnx", example_inputs=(torch.randn(2, 4), torch.randn(2, 3)))
    x, y = np.random.default_rng(0).normal(size=(2, 9, 4)).astype(np.float32)[0], np.ones((9, 3))
    got = OnnxModel(path)(x, y.astype(np.float32))
    ref = mod(torch.from_numpy(x), torch.from_numpy(y.astype(np.float32))).detach().numpy()
    assert _rel(got, ref) <= 1e-5


def test_export_model_file_and_cli(tmp_path, capsys):
    model = _model(k=8)
    src = save(model, tmp_path / "m.safetensors")
    out = export_model_file(src, tmp_path / "m.onnx", n_components=5)
    runner = OnnxModel(out)
    c = torch.randn(3, 5)
    assert runner.info["n_components"] == 5 and _rel(runner(c), model(c)) <= 1e-5
    assert cli_main(["export", str(src), str(tmp_path / "k.onnx"), "--components", "3"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert OnnxModel(tmp_path / "k.onnx").info["n_components"] == 3


def test_export_folder_command(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "export" / "export_onnx.py"
    spec = importlib.util.spec_from_file_location("export_onnx_script", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    src = save(ShapeTextureModel(_model(k=6), _model(k=3, seed=1)), tmp_path / "st.safetensors")
    assert module.main([str(src), str(tmp_path / "st.onnx"), "--batch", "4"]) == 0
    out = capsys.readouterr().out
    assert "colours: shape (4, 50, 3)" in out
    rel = float(out.split("vertices:")[1].split("difference")[1].split()[0])
    assert rel <= 1e-5
    assert module.main([str(tmp_path / "missing.mat"), str(tmp_path / "x.onnx")]) == 2
