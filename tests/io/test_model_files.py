"""Model files: exact round trips from known arrays, decoding against numpy, typed failures."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io
import torch

from torchcranio import (
    FileFormatError,
    LinearModel,
    ModelError,
    NonFiniteError,
    NotOrthonormalError,
    ShapeTextureModel,
    TorchcranioError,
    load,
    save,
)
from torchcranio.cli import main as cli_main
from torchcranio.io import describe, detect_format
from torchcranio.io.model_files import register_model_class

N, K = 10, 4


def _arrays(seed: int = 0, k: int = K):
    """LYHM-style arrays: mu (1, 3N), eigVec (3N, K) orthonormal, eigVal (K,), CW 1-based faces."""
    rng = np.random.default_rng(seed)
    mu = rng.normal(size=(1, 3 * N)) * 50
    vec, _ = np.linalg.qr(rng.normal(size=(3 * N, k)))
    val = np.sort(rng.uniform(1, 20, size=k))[::-1].copy()
    ccw = np.array([[0, 1, 2], [2, 3, 4], [5, 6, 9], [7, 8, 9]])
    return mu, vec, val, ccw


def _check_decoding(model: LinearModel, mu, vec, val, ccw) -> None:
    b = np.array([[1.0, -0.5, 2.0, 0.0], [0.0, 0.0, 0.0, 3.0]])
    ref = mu.ravel() + (b * np.sqrt(val)) @ vec.T
    np.testing.assert_allclose(model(torch.from_numpy(b)).numpy().reshape(2, -1), ref, rtol=1e-12)
    np.testing.assert_array_equal(model.triangles.numpy(), ccw)


def _write_lyhm_v5(path: Path, mu, vec, val, ccw, tex: bool = True, **overrides) -> None:
    shp = {"mu": mu, "eigVec": vec, "eigVal": val.reshape(-1, 1)}
    shp.update(overrides)
    data = {"shp": shp, "tri": {"faces": (ccw[:, [0, 2, 1]] + 1).astype(float)}}
    if tex:
        data["tex"] = {
            "mu": np.clip(mu / 200 + 0.5, 0, 1),
            "eigVec": vec[:, ::-1].copy(),
            "eigVal": val * 1e-3,
        }
    scipy.io.savemat(str(path), data)


def _write_lyhm_v73(path: Path, mu, vec, val, ccw) -> None:
    """MATLAB -v7.3 layout: HDF5 after a 512-byte text header, arrays transposed."""
    with h5py.File(str(path), "w", userblock_size=512) as fh:
        for name, arr in (("mu", mu), ("eigVec", vec), ("eigVal", val.reshape(-1, 1))):
            fh.create_dataset(f"shp/{name}", data=np.asarray(arr).T)
        fh["shp"].attrs["MATLAB_class"] = np.bytes_("struct")
        fh.create_dataset("tri/faces", data=(ccw[:, [0, 2, 1]] + 1).astype(float).T)
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: test HDF5 schema 1.00 ."
    with path.open("r+b") as fh:
        fh.write(header.ljust(128, b" "))


def _write_statismo(path: Path, mu, vec, val, ccw, color: bool = True, **overrides) -> None:
    with h5py.File(str(path), "w") as fh:
        groups = ["shape", "color", "expression"] if color else ["shape"]
        for i, g in enumerate(groups):
            fh.create_dataset(f"{g}/model/mean", data=(mu.ravel() * (0.01 if i else 1)))
            fh.create_dataset(f"{g}/model/pcaBasis", data=overrides.get("basis", vec))
            fh.create_dataset(f"{g}/model/pcaVariance", data=val / (i + 1))
            fh.create_dataset(f"{g}/model/noiseVariance", data=0.25)
            fh.create_dataset(f"{g}/representer/points", data=mu.reshape(N, 3).T)
            fh.create_dataset(f"{g}/representer/cells", data=overrides.get("cells", ccw.T))
        pts = mu.reshape(N, 3)
        lms = [{"id": "nasion", "coordinates": pts[3].tolist()}]
        fh.create_dataset("metadata/landmarks/json", data=json.dumps(lms))


def _native_model(dtype=torch.float64) -> LinearModel:
    mu, vec, val, ccw = _arrays()
    sym = torch.tensor([1, 0, 2, 4, 3, 5, 6, 8, 7, 9])
    return LinearModel(
        mu.reshape(N, 3),
        vec.T.reshape(K, N, 3),
        np.sqrt(val),
        triangles=ccw,
        landmarks={"nasion": 3, "pronasale": 5},
        weights=np.linspace(0.5, 1.5, N),
        metadata={"provenance": {"dataset": "synthetic", "n": 4}},
        sym=sym,
        dtype=dtype,
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_round_trip_is_exact(tmp_path, dtype):
    model = _native_model(dtype)
    path = save(model, tmp_path / "m.safetensors")
    assert detect_format(path) == "native"
    back = load(path)
    assert type(back) is LinearModel and back.dtype == dtype
    for name in ("mean", "components", "stddev", "triangles", "weights", "sym"):
        torch.testing.assert_close(getattr(back, name), getattr(model, name), rtol=0, atol=0)
    assert back.landmarks == model.landmarks and back.metadata == model.metadata

    st = ShapeTextureModel(model, model.truncate(2))
    back = load(save(st, tmp_path / "st.safetensors"))
    assert isinstance(back, ShapeTextureModel)
    torch.testing.assert_close(back.texture.components, st.texture.components, rtol=0, atol=0)


def test_lyhm_v5_and_v73_decode_like_numpy(tmp_path):
    mu, vec, val, ccw = _arrays()
    _write_lyhm_v5(tmp_path / "a.mat", mu, vec, val, ccw)
    _write_lyhm_v73(tmp_path / "b.mat", mu, vec, val, ccw)
    assert detect_format(tmp_path / "a.mat") == "mat5"
    assert detect_format(tmp_path / "b.mat") == "mat73"
    st = load(tmp_path / "a.mat", dtype=torch.float64)
    assert isinstance(st, ShapeTextureModel)
    _check_decoding(st.shape, mu, vec, val, ccw)
    np.testing.assert_allclose(st.texture.stddev.numpy() ** 2, val * 1e-3, rtol=1e-12)
    tex = load(tmp_path / "a.mat", part="texture", dtype=torch.float64)
    torch.testing.assert_close(tex.mean, st.texture.mean)
    shape73 = load(tmp_path / "b.mat", dtype=torch.float64)
    assert isinstance(shape73, LinearModel)
    _check_decoding(shape73, mu, vec, val, ccw)
    assert load(tmp_path / "b.mat").dtype == torch.float32  # float32 by default


def test_statismo_layout_decodes_like_numpy(tmp_path):
    mu, vec, val, ccw = _arrays()
    path = tmp_path / "bfm.h5"
    _write_statismo(path, mu, vec, val, ccw)
    assert detect_format(path) == "statismo"
    st = load(path, dtype=torch.float64)
    assert isinstance(st, ShapeTextureModel)
    _check_decoding(st.shape, mu, vec, val, ccw)
    assert st.shape.landmarks == {"nasion": 3}
    assert st.shape.metadata["noise_variance"] == 0.25
    expr = load(path, part="expression", dtype=torch.float64)
    np.testing.assert_allclose(expr.stddev.numpy() ** 2, val / 3, rtol=1e-12)


@pytest.mark.parametrize("fmt,suffix", [("statismo", ".h5"), ("mat", ".mat")])
def test_save_in_foreign_formats_round_trips(tmp_path, fmt, suffix):
    model = _native_model()
    model.weights = None
    model.landmarks = {"nasion": 3} if fmt == "statismo" else {}
    st = ShapeTextureModel(model, model.truncate(2))
    back = load(save(st, tmp_path / f"m{suffix}", format=fmt), dtype=torch.float64)
    for a, b in ((back.shape, model), (back.texture, st.texture)):
        torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=1e-12)
        torch.testing.assert_close(a.components, b.components, rtol=0, atol=1e-12)
        torch.testing.assert_close(a.stddev, b.stddev, rtol=1e-12, atol=0)
    torch.testing.assert_close(back.shape.triangles, model.triangles)
    assert back.shape.landmarks == model.landmarks


def _expect(exc_type, path: Path, match: str, **kwargs):
    with pytest.raises(exc_type, match=match) as info:
        load(path, **kwargs)
    assert str(path) in str(info.value)
    assert isinstance(info.value, TorchcranioError)


def test_failures_are_typed_and_name_the_file(tmp_path):
    mu, vec, val, ccw = _arrays()
    _expect(FileFormatError, tmp_path / "none.mat", "no such file")
    (tmp_path / "empty.h5").write_bytes(b"")
    _expect(FileFormatError, tmp_path / "empty.h5", "empty")
    (tmp_path / "junk.bin").write_bytes(b"not a model file at all" * 10)
    _expect(FileFormatError, tmp_path / "junk.bin", "unknown model format")

    # Truncated files in each format.
    native = save(_native_model(), tmp_path / "m.safetensors")
    (tmp_path / "cut.safetensors").write_bytes(native.read_bytes()[:-200])
    _expect(FileFormatError, tmp_path / "cut.safetensors", "corrupt or truncated")
    _write_lyhm_v5(tmp_path / "full.mat", mu, vec, val, ccw)
    data = (tmp_path / "full.mat").read_bytes()
    (tmp_path / "cut.mat").write_bytes(data[: len(data) // 2])
    _expect(FileFormatError, tmp_path / "cut.mat", "corrupt or truncated")
    _write_statismo(tmp_path / "full.h5", mu, vec, val, ccw)
    data = (tmp_path / "full.h5").read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 2])
    _expect(FileFormatError, tmp_path / "cut.h5", "corrupt or truncated|cannot read")

    # Missing field, inconsistent shapes, NaN, index mistakes, a non-orthonormal basis.
    scipy.io.savemat(str(tmp_path / "nofield.mat"), {"shp": {"mu": mu, "eigVal": val}})
    _expect(FileFormatError, tmp_path / "nofield.mat", "shp.eigVec")
    _write_lyhm_v5(tmp_path / "shape.mat", mu, vec, val, ccw, tex=False, eigVec=vec[:-3])
    _expect(ModelError, tmp_path / "shape.mat", "eigVec has shape")
    bad = mu.copy()
    bad[0, 4] = np.nan
    _write_lyhm_v5(tmp_path / "nan.mat", bad, vec, val, ccw, tex=False)
    _expect(FileFormatError, tmp_path / "nan.mat", "NaN")
    scipy.io.savemat(
        str(tmp_path / "zero.mat"),
        {"shp": {"mu": mu, "eigVec": vec, "eigVal": val}, "tri": {"faces": ccw.astype(float)}},
    )
    _expect(ModelError, tmp_path / "zero.mat", "1-based")
    _write_statismo(tmp_path / "cells.h5", mu, vec, val, ccw + 1, color=False)
    _expect(ModelError, tmp_path / "cells.h5", "0-based")
    skew = vec * np.linspace(1, 2, K)
    _write_statismo(tmp_path / "skew.h5", mu, skew, val, ccw, color=False)
    _expect(NotOrthonormalError, tmp_path / "skew.h5", "not orthonormal")
    fixed = load(tmp_path / "skew.h5", reorthonormalise=True, dtype=torch.float64)
    cov = (skew * np.sqrt(val)) @ (skew * np.sqrt(val)).T
    phi = fixed.components.numpy().reshape(K, -1).T * fixed.stddev.numpy()
    np.testing.assert_allclose(phi @ phi.T, cov, atol=1e-9)
    # A non-finite value in a native file.
    m = _native_model()
    with torch.no_grad():
        m.mean[0, 0] = float("inf")
    path = tmp_path / "inf.safetensors"
    save(m, path)
    _expect(FileFormatError, path, "NaN or infinite")
    with pytest.raises(NonFiniteError):
        LinearModel(m.mean, m.components, m.stddev)


class _Scaled(torch.nn.Module):
    """A model class from elsewhere that joins the native format through the registry."""

    def __init__(self, base: LinearModel, factor: float) -> None:
        super().__init__()
        self.base, self.factor = base, factor

    def to_native(self):
        t, m = self.base.to_native()
        return t, {"base": m, "factor": self.factor}

    @classmethod
    def from_native(cls, tensors, metadata):
        return cls(LinearModel.from_native(tensors, metadata["base"]), metadata["factor"])


def test_registry_round_trip_and_unregistered_classes(tmp_path):
    with pytest.raises(ModelError, match="not registered"):
        save(_Scaled(_native_model(), 2.0), tmp_path / "x.safetensors")
    register_model_class("TestScaled", _Scaled)
    back = load(save(_Scaled(_native_model(), 2.0), tmp_path / "x.safetensors"))
    assert isinstance(back, _Scaled) and back.factor == 2.0
    with pytest.raises(ModelError):
        register_model_class("Nope", int)


def test_describe_and_cli_info(tmp_path, capsys):
    mu, vec, val, ccw = _arrays()
    _write_lyhm_v5(tmp_path / "a.mat", mu, vec, val, ccw)
    text = describe(tmp_path / "a.mat")
    assert "mat5" in text and "ShapeTextureModel" in text and f"{N} vertices" in text
    assert cli_main(["info", str(tmp_path / "a.mat")]) == 0
    assert "4 components" in capsys.readouterr().out
    assert cli_main(["info", str(tmp_path / "missing.mat")]) == 2
