"""Fuzzing the file readers from damaged bytes and from random arrays or documents.

Native ``.safetensors``, LYHM ``.mat`` (v5 and v7.3), statismo ``.h5``, mesh files and landmark
files, each from damaged bytes of a valid file and from arrays or documents of random shapes, types
and values. Every outcome must be a model / mesh / landmark set without NaN, or a typed error naming
the file.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io
import torch
from hypothesis import given
from hypothesis import strategies as st

from tests.fuzz._harness import outcome
from torchcranio import LinearModel, load, save
from torchcranio.io import load_landmarks, load_mesh, save_mesh

N, K = 8, 3


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz-readers")


def _arrays():
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(1, 3 * N)) * 50
    vec, _ = np.linalg.qr(rng.normal(size=(3 * N, K)))
    val = np.array([9.0, 4.0, 1.0])
    faces = np.array([[1, 2, 3], [3, 4, 5], [5, 6, 7], [6, 7, 8]], dtype=float)
    return mu, vec, val, faces


def _model(dtype=torch.float32) -> LinearModel:
    mu, vec, val, faces = _arrays()
    return LinearModel(
        mu.reshape(N, 3),
        vec.T.reshape(K, N, 3),
        np.sqrt(val),
        triangles=faces.astype(np.int64) - 1,
        landmarks={"nasion": 2},
        metadata={"source": "fuzz"},
        dtype=dtype,
    )


def _mutate(data: bytes, flips: list[tuple[int, int]], cut: int | None) -> bytes:
    out = bytearray(data)
    for pos, value in flips:
        out[pos % len(out)] = value
    return bytes(out[:cut] if cut is not None else out)


mutations = st.tuples(
    st.lists(st.tuples(st.integers(0, 1 << 20), st.integers(0, 255)), max_size=12),
    st.one_of(st.none(), st.integers(0, 4000)),
)
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**6), 10**6)
    | st.floats(-1e9, 1e9)
    | st.text(max_size=6),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=12,
)


def _load(path: Path):
    return outcome("load", [str(path)], load, path)


# -- native --------------------------------------------------------------------------------------
@given(mutations, st.sampled_from([torch.float32, torch.float64]))
def test_native_damaged_bytes(folder, mutation, dtype):
    base = save(_model(dtype), folder / "base.safetensors").read_bytes()
    path = folder / "native.safetensors"
    path.write_bytes(_mutate(base, *mutation))
    _load(path)


_DTYPES = ["F16", "BF16", "F32", "F64", "I8", "I16", "I32", "I64", "U8", "BOOL"]


@given(
    st.sampled_from(["mean", "components", "stddev", "triangles"]),
    st.sampled_from(_DTYPES),
    st.one_of(st.none(), st.lists(st.integers(0, 30), max_size=4)),
    st.sampled_from(["landmarks", "metadata", "orthonormality", "format_version", "class"]),
    json_values,
)
def test_native_header_edits(folder, tensor, dtype, shape, key, value):
    path = save(_model(), folder / "header.safetensors")
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    header[tensor]["dtype"] = dtype
    if shape is not None:
        header[tensor]["shape"] = shape
    info = json.loads(header["__metadata__"]["torchcranio"])
    if key in ("landmarks", "metadata"):
        info["metadata"][key] = value
    else:
        info[key] = value
    header["__metadata__"]["torchcranio"] = json.dumps(info, separators=(",", ":"))
    text = json.dumps(header, separators=(",", ":")).encode()
    text = text + b" " * ((8 - len(text) % 8) % 8)
    path.write_bytes(struct.pack("<Q", len(text)) + text + raw[8 + n :])
    _load(path)


# -- LYHM .mat v5 / v7.3 and statismo .h5 ----------------------------------------------------
def _array(draw, name: str):
    """One field: the valid array, or a random shape / dtype / value version of it."""
    mu, vec, val, faces = _arrays()
    valid = {"mu": mu, "eigVec": vec, "eigVal": val, "faces": faces}[name]
    kind = draw(st.sampled_from(["valid", "shape", "dtype", "value", "empty"]))
    if kind == "valid":
        return valid
    if kind == "shape":
        dims = draw(st.lists(st.integers(0, 9), min_size=1, max_size=3))
        return np.random.default_rng(draw(st.integers(0, 99))).normal(size=dims)
    if kind == "dtype":
        dt = draw(st.sampled_from([np.int32, np.uint8, np.complex128, np.float16, np.bool_]))
        return valid.astype(dt)
    if kind == "value":
        out = valid.astype(float).copy()
        out.flat[draw(st.integers(0, out.size - 1))] = draw(
            st.sampled_from([np.nan, np.inf, -1.0, 0.5, 1e300, 0.0])
        )
        return out
    return np.zeros((0,))


@st.composite
def lyhm_fields(draw):
    fields = {name: _array(draw, name) for name in ("mu", "eigVec", "eigVal", "faces")}
    drop = draw(st.sets(st.sampled_from(sorted(fields)), max_size=1))
    return {k: v for k, v in fields.items() if k not in drop}


@given(lyhm_fields(), st.booleans())
def test_lyhm_fields(folder, fields, v73):
    path = folder / "lyhm.mat"
    shp = {k: v for k, v in fields.items() if k != "faces"}
    if v73:
        with h5py.File(str(path), "w", userblock_size=512) as fh:
            for name, arr in shp.items():
                fh.create_dataset(f"shp/{name}", data=np.asarray(arr).T)
            if "faces" in fields:
                fh.create_dataset("tri/faces", data=np.asarray(fields["faces"]).T)
        with path.open("r+b") as fh:
            fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64".ljust(128, b" "))
    else:
        data = {"shp": shp}
        if "faces" in fields:
            data["tri"] = {"faces": fields["faces"]}
        scipy.io.savemat(str(path), data)
    _load(path)


@given(lyhm_fields(), st.sampled_from(["none", "empty", "bytes", "array", "negative"]))
def test_statismo_fields(folder, fields, noise):
    path = folder / "model.h5"
    with h5py.File(str(path), "w") as fh:
        names = {"mu": "mean", "eigVec": "pcaBasis", "eigVal": "pcaVariance"}
        for key, name in names.items():
            if key in fields:
                data = np.asarray(fields[key])
                fh.create_dataset(f"shape/model/{name}", data=data.ravel() if key == "mu" else data)
        value = {"empty": np.zeros(0), "bytes": b"0.1", "array": np.ones(3), "negative": -1.0}
        if noise != "none":
            fh.create_dataset("shape/model/noiseVariance", data=value[noise])
        if "faces" in fields:
            fh.create_dataset("shape/representer/cells", data=np.asarray(fields["faces"]).T - 1)
    _load(path)


@given(mutations, st.sampled_from(["mat", "h5"]))
def test_foreign_formats_damaged_bytes(folder, mutation, fmt):
    base = save(
        _model(torch.float64), folder / f"base.{fmt}", format="statismo" if fmt == "h5" else "mat"
    )
    path = folder / f"damaged.{fmt}"
    path.write_bytes(_mutate(base.read_bytes(), *mutation))
    _load(path)


# -- meshes and landmark files --------------------------------------------------------------------
@pytest.fixture(scope="module")
def mesh_files(folder) -> dict[str, bytes]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1)
    out = {}
    for suffix in (".obj", ".ply", ".off", ".stl"):
        p = save_mesh(
            (torch.from_numpy(sphere.vertices), torch.from_numpy(sphere.faces)),
            folder / f"m{suffix}",
        )
        out[suffix] = p.read_bytes()
    return out


@given(st.sampled_from([".obj", ".ply", ".off", ".stl"]), mutations)
def test_meshes_damaged_bytes(folder, mesh_files, suffix, mutation):
    path = folder / f"damaged{suffix}"
    path.write_bytes(_mutate(mesh_files[suffix], *mutation))
    outcome("load_mesh", [str(path)], load_mesh, path)


_OBJ_LINES = st.one_of(
    st.builds(
        lambda xs: "v " + " ".join(xs),
        st.lists(st.sampled_from(["1", "-2.5", "nan", "inf", "x", "1e400"]), max_size=4),
    ),
    st.builds(
        lambda xs: "f " + " ".join(xs),
        st.lists(st.sampled_from(["1", "2", "3", "0", "-1", "99", "1/1", "a"]), max_size=5),
    ),
    st.text(max_size=12),
)


@given(st.lists(_OBJ_LINES, max_size=12))
def test_obj_text(folder, lines):
    path = folder / "random.obj"
    path.write_text("\n".join(lines), encoding="utf-8", errors="replace")
    outcome("load_mesh", [str(path)], load_mesh, path)


@given(json_values)
def test_landmark_json(folder, value):
    path = folder / "lm.json"
    path.write_text(json.dumps(value))
    outcome("load_landmarks", [str(path)], load_landmarks, path)


_PP_POINT = st.builds(
    lambda attrs: "<point " + " ".join(f'{k}="{v}"' for k, v in attrs.items()) + "/>",
    st.dictionaries(
        st.sampled_from(["x", "y", "z", "name", "active"]),
        st.sampled_from(["1.5", "-3", "nan", "abc", "", "0", "1e999"]),
    ),
)


@given(st.sampled_from(["PickedPoints", "Other"]), st.lists(_PP_POINT, max_size=5), st.booleans())
def test_landmark_pp(folder, root, points, close):
    path = folder / "lm.pp"
    text = f"<{root}>" + "".join(points) + (f"</{root}>" if close else "")
    path.write_text(text)
    outcome("load_landmarks", [str(path)], load_landmarks, path)
