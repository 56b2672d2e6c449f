"""Regression tests for files that used to load wrongly or fail with untyped errors.

Each is now a typed error that names the file and the field.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io
import torch

from tests.io.test_model_files import _arrays, _native_model, _write_statismo
from torchcranio import (
    FileFormatError,
    ModelError,
    NotOrthonormalError,
    TorchcranioError,
    load,
    save,
)
from torchcranio.io import load_mesh


def _expect(exc_type, path: Path, match: str, **kwargs):
    with pytest.raises(exc_type, match=match) as info:
        load(path, **kwargs)
    assert str(path) in str(info.value)
    assert isinstance(info.value, TorchcranioError)
    return info.value


def _edit_header(path: Path, edit) -> None:
    """Rewrite a safetensors header (JSON after an 8-byte length) with ``edit(dict)``.

    The header keeps its length so the tensor bytes stay where they are.
    """
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    edit(header)
    text = json.dumps(header, separators=(",", ":")).encode()
    assert len(text) <= n, "the edit must not lengthen the header"
    path.write_bytes(raw[:8] + text.ljust(n, b" ") + raw[8 + n :])


def _edit_meta(path: Path, key: str, value) -> None:
    def edit(header):
        info = json.loads(header["__metadata__"]["torchcranio"])
        info["metadata"][key] = value
        header["__metadata__"]["torchcranio"] = json.dumps(info)

    _edit_header(path, edit)


def test_native_dtype_edited_to_int32_is_refused(tmp_path):
    path = save(_native_model(torch.float32), tmp_path / "m.safetensors")
    _edit_header(path, lambda h: h["components"].update(dtype="I32"))
    _expect(ModelError, path, "'components'.*floating dtype")


def test_native_basis_damaged_after_saving_is_refused(tmp_path):
    model = _native_model(torch.float64)
    model.weights = None  # orthonormal in the plain metric when written
    path = save(model, tmp_path / "m.safetensors")
    raw = bytearray(path.read_bytes())
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    start = 8 + n + header["components"]["data_offsets"][0]
    raw[start : start + 8] = struct.pack("<d", 7.5)  # one basis entry overwritten
    path.write_bytes(bytes(raw))
    _expect(NotOrthonormalError, path, "not orthonormal")
    fixed = load(path, reorthonormalise=True)
    assert fixed.n_components == model.n_components


def test_native_model_saved_with_a_skewed_basis_still_loads(tmp_path):
    # _native_model's basis is Euclidean-orthonormal but carries non-uniform weights: not
    # orthonormal in its own metric; written so, it loads so.
    model = _native_model()
    back = load(save(model, tmp_path / "m.safetensors"))
    torch.testing.assert_close(back.components, model.components, rtol=0, atol=0)


@pytest.mark.parametrize("value", [[1, 2], "text"])
def test_native_metadata_that_is_not_an_object(tmp_path, value):
    path = save(_native_model(), tmp_path / "m.safetensors")

    def edit(header):
        info = json.loads(header["__metadata__"]["torchcranio"])
        info["metadata"] = value
        header["__metadata__"]["torchcranio"] = json.dumps(info)

    _edit_header(path, edit)
    _expect(FileFormatError, path, "metadata must be a JSON object")

    def top(header):
        header["__metadata__"]["torchcranio"] = json.dumps(value)

    path = save(_native_model(), tmp_path / "n.safetensors")
    _edit_header(path, top)
    _expect(FileFormatError, path, "must be a JSON object")


@pytest.mark.parametrize("landmarks", [{"a": "x"}, [1, 2], {"a": 2.5}, {"a": 99}])
def test_native_landmarks_malformed(tmp_path, landmarks):
    path = save(_native_model(), tmp_path / "m.safetensors")
    _edit_meta(path, "landmarks", landmarks)
    _expect(ModelError, path, "landmarks")


def test_mat_with_an_empty_basis(tmp_path):
    mu, vec, val, ccw = _arrays()
    path = tmp_path / "empty.mat"
    scipy.io.savemat(
        str(path),
        {"shp": {"mu": mu, "eigVec": np.zeros((mu.size, 0)), "eigVal": np.zeros((0, 1))}},
    )
    _expect(ModelError, path, "no component")


def test_h5_with_an_empty_noise_variance_or_a_byte_basis(tmp_path):
    mu, vec, val, ccw = _arrays()
    path = tmp_path / "noise.h5"
    _write_statismo(path, mu, vec, val, ccw, color=False)
    with h5py.File(str(path), "r+") as fh:
        del fh["shape/model/noiseVariance"]
        fh.create_dataset("shape/model/noiseVariance", data=np.zeros(0))
    _expect(ModelError, path, "noiseVariance")
    path = tmp_path / "bytes.h5"
    _write_statismo(path, mu, np.full(vec.shape, b"0.5"), val, ccw, color=False)
    _expect(FileFormatError, path, "pcaBasis.*real numbers")


def test_statismo_fractional_cells_are_not_truncated(tmp_path):
    mu, vec, val, ccw = _arrays()
    path = tmp_path / "half.h5"
    _write_statismo(path, mu, vec, val, ccw, color=False, cells=np.full((3, 4), 0.5))
    _expect(ModelError, path, "representer/cells.*integer")


@pytest.mark.parametrize("shape", ["transposed", "2x6"])
def test_lyhm_faces_in_the_wrong_layout(tmp_path, shape):
    mu, vec, val, ccw = _arrays()
    path = tmp_path / "faces.mat"
    faces = (ccw[:, [0, 2, 1]] + 1).astype(float)
    faces = faces.T if shape == "transposed" else faces.reshape(2, 6)
    scipy.io.savemat(
        str(path),
        {"shp": {"mu": mu, "eigVec": vec, "eigVal": val}, "tri": {"faces": faces}},
    )
    err = _expect(ModelError, path, r"tri.faces: expected shape \(F, 3\)")
    if shape == "transposed":
        assert "transposed" in str(err)


def test_lyhm_fractional_faces(tmp_path):
    mu, vec, val, ccw = _arrays()
    path = tmp_path / "frac.mat"
    faces = (ccw + 1).astype(float) + 0.5
    scipy.io.savemat(
        str(path), {"shp": {"mu": mu, "eigVec": vec, "eigVal": val}, "tri": {"faces": faces}}
    )
    _expect(ModelError, path, "whole-number")


@pytest.mark.parametrize("suffix", [".obj", ".off", ".stl"])
def test_binary_junk_mesh_names_the_file_not_a_module(tmp_path, suffix):
    path = tmp_path / f"junk{suffix}"
    path.write_bytes(np.random.default_rng(0).bytes(3000))
    with pytest.raises(FileFormatError) as info:
        load_mesh(path)
    text = str(info.value)
    assert str(path) in text and "charset" not in text and "module" not in text
    assert os.path.getsize(path) == 3000


def test_lyhm_single_triangle_squeezed_by_matlab_still_loads(tmp_path):
    mu, vec, val, _ = _arrays()
    path = tmp_path / "one.mat"
    scipy.io.savemat(
        str(path),
        {"shp": {"mu": mu, "eigVec": vec, "eigVal": val}, "tri": {"faces": [[1.0, 3.0, 2.0]]}},
    )
    assert load(path).triangles.tolist() == [[0, 1, 2]]
