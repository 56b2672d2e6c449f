"""The Liverpool-York Head Model MATLAB files (thesis §4.7, the published LYHM models).

Layout, as published: structs ``shp`` (shape, millimetres) and ``tex`` (per-vertex colour in
[0, 1]), each with ``mu`` (1, 3N) the mean (x, y, z interleaved per vertex), ``eigVec`` (3N, K) an
orthonormal basis in columns and ``eigVal`` (K,) the variances; ``tri.faces`` (F, 3) the
triangles, 1-based and wound clockwise seen from outside. A texture-map colour model
(:class:`~torchcranio.models.texture.TextureMapModel`) is written with ``tex.pixels`` (1-based
flat pixel ids), ``tex.image_size`` and ``tex.uv`` (F, 6) beside its PCA arrays and read back
as one. On load the faces become 0-based and
counter-clockwise (the library's convention). MAT v5 files are read with scipy.io, v7.3 files
(HDF5 underneath, arrays stored transposed) with h5py.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio._checks import ORTHONORMAL_TOL, check_triangles
from torchcranio.errors import FileFormatError, ModelError
from torchcranio.io._formats import detect_format
from torchcranio.io._pca_arrays import check_pca_arrays, pca_components

__all__ = ["load_lyhm", "save_lyhm", "ORTHONORMAL_TOL"]

_PARTS = {"shape": "shp", "texture": "tex", "color": "tex", "colour": "tex"}


def _read_v5(path: Path) -> dict[str, Any]:
    import scipy.io

    try:
        data = scipy.io.loadmat(str(path), simplify_cells=True)
    except Exception as exc:  # scipy raises many kinds (ValueError, struct.error, zlib.error...)
        raise FileFormatError(f"{path}: corrupt or truncated MAT file ({exc})") from exc
    return {k: v for k, v in data.items() if not k.startswith("__")}


def _read_v73(path: Path) -> dict[str, Any]:
    import h5py

    def read(node: Any) -> Any:
        if isinstance(node, h5py.Group):
            return {k: read(node[k]) for k in node.keys()}  # noqa: SIM118 - h5py group
        arr = np.asarray(node[()])
        # MATLAB writes column-major arrays: h5py sees them transposed.
        return arr.T if arr.ndim >= 2 else arr

    try:
        with h5py.File(str(path), "r") as fh:
            return {k: read(fh[k]) for k in fh.keys() if not k.startswith("#")}  # noqa: SIM118
    except (OSError, RuntimeError, KeyError, ValueError, TypeError) as exc:
        raise FileFormatError(f"{path}: corrupt or truncated MAT v7.3 file ({exc})") from exc


def _field(struct: Any, name: str, where: str, path: Path) -> np.ndarray:
    if not isinstance(struct, dict) or name not in struct:
        raise FileFormatError(f"{path}: missing field {where}.{name}")
    value = struct[name]
    try:
        raw = np.asarray(value)
        if raw.dtype.kind not in "biuf":
            raise TypeError(f"dtype {raw.dtype}")
        arr = raw.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise FileFormatError(
            f"{path}: field {where}.{name} is not a real numeric array ({exc})"
        ) from exc
    if not np.isfinite(arr).all():
        raise FileFormatError(f"{path}: field {where}.{name} holds NaN or infinite values")
    return arr


def _faces(data: dict[str, Any], n: int, path: Path) -> np.ndarray | None:
    tri = data.get("tri")
    if tri is None:
        return None
    raw = tri.get("faces") if isinstance(tri, dict) else tri
    if raw is None:
        raise FileFormatError(f"{path}: missing field tri.faces")
    f = np.asarray(raw)
    if f.dtype.kind not in "biuf":
        raise FileFormatError(f"{path}: tri.faces must be a numeric (F, 3) array, got {f.dtype}")
    if f.ndim == 1 and f.size == 3:  # one triangle: scipy squeezes MATLAB's 1 x 3 to (3,)
        f = f.reshape(1, 3)
    # The published layout only: a (3, F) or (F·3/2, 2) array reshaped would scramble triangles.
    tri = check_triangles(
        f, None, f"{path}: tri.faces", integral_floats=True, error=ModelError
    ).numpy()
    if tri.size and tri.min() == 0:
        raise ModelError(
            f"{path}: tri.faces holds index 0; LYHM faces are 1-based (was the file written "
            "with 0-based indices?)"
        )
    if tri.size and tri.max() > n:
        raise ModelError(
            f"{path}: tri.faces indices must lie in [1, {n}] (1-based), got range "
            f"[{tri.min()}, {tri.max()}]"
        )
    # 1-based clockwise → 0-based counter-clockwise.
    f = tri - 1
    return f[:, [0, 2, 1]]


def _part_model(
    data: dict[str, Any],
    key: str,
    tri: np.ndarray | None,
    path: Path,
    reorthonormalise: bool,
    dtype: torch.dtype | None,
) -> Any:
    from torchcranio.models.linear import LinearModel

    struct = data[key]
    mu = _field(struct, "mu", key, path).ravel()
    vec = _field(struct, "eigVec", key, path)
    val = _field(struct, "eigVal", key, path).ravel()
    n, vec = check_pca_arrays(mu, vec, val, path, (f"{key}.mu", f"{key}.eigVec", f"{key}.eigVal"))
    comps, sd = pca_components(
        vec, val, n, path, f"{key}.eigVec", reorthonormalise, ORTHONORMAL_TOL
    )
    meta = {"source": str(path.name), "format": "lyhm", "part": key}
    if key == "tex" and isinstance(struct, dict) and "pixels" in struct:
        # A texture-map model (written by save_lyhm): pixels are 1-based flat ids.
        from torchcranio.models.texture import TextureMapModel

        size = _field(struct, "image_size", key, path).ravel().astype(np.int64)
        pixels = _field(struct, "pixels", key, path).ravel().astype(np.int64) - 1
        uv = _field(struct, "uv", key, path).reshape(-1, 3, 2) if "uv" in struct else None
        return TextureMapModel(
            mu.reshape(n, 3), comps, sd, (int(size[0]), int(size[1])), pixels, uv, meta, dtype=dtype
        )
    return LinearModel(mu.reshape(n, 3), comps, sd, triangles=tri, metadata=meta, dtype=dtype)


def load_lyhm(
    path: str | Path,
    part: str | None = None,
    reorthonormalise: bool = False,
    dtype: torch.dtype | None = None,
) -> Any:
    """Read an LYHM ``.mat`` file (v5 or v7.3).

    Returns a ShapeTextureModel when the file has ``tex``, else the shape LinearModel;
    ``part="shape"`` / ``"texture"`` returns that LinearModel alone.
    """
    p = Path(path)
    data = _read_v73(p) if detect_format(p) == "mat73" else _read_v5(p)
    if part is not None and part not in _PARTS:
        raise FileFormatError(f"{p}: part must be 'shape' or 'texture' in LYHM files, not {part!r}")
    if "shp" not in data:
        raise FileFormatError(f"{p}: missing struct 'shp' (is this an LYHM model file?)")
    n = _field(data["shp"], "mu", "shp", p).size // 3
    tri = _faces(data, n, p)
    if part is not None:
        key = _PARTS[part]
        if key not in data:
            raise FileFormatError(f"{p}: missing struct {key!r}")
        return _part_model(data, key, tri, p, reorthonormalise, dtype)
    shape = _part_model(data, "shp", tri, p, reorthonormalise, dtype)
    if "tex" not in data:
        return shape
    from torchcranio.models.shape_texture import ShapeTextureModel

    texture = _part_model(data, "tex", tri, p, reorthonormalise, dtype)
    return ShapeTextureModel(shape, texture)


def _struct(model: Any) -> dict[str, np.ndarray]:
    k = model.n_components
    return {
        "mu": model.mean.detach().double().cpu().numpy().reshape(1, -1),
        "eigVec": model.components.detach().double().cpu().numpy().reshape(k, -1).T,
        "eigVal": (model.stddev.detach().double().cpu().numpy() ** 2).reshape(-1, 1),
    }


def save_lyhm(model: Any, path: str | Path) -> None:
    """Write a LinearModel (as ``shp``) or ShapeTextureModel in the LYHM MAT v5 layout."""
    import scipy.io

    shape = getattr(model, "shape", model) if hasattr(model, "texture") else model
    if not hasattr(shape, "components") or shape.dim != 3:
        raise ModelError(f"{path}: the LYHM layout stores 3D LinearModels only")
    data: dict[str, Any] = {"shp": _struct(shape)}
    if hasattr(model, "texture"):
        data["tex"] = _struct(model.texture)
        if hasattr(model.texture, "image_size"):
            # A texture map: the pixel ids (1-based), the map size and the UV layout go along.
            tex = model.texture
            data["tex"]["pixels"] = (tex.pixels.cpu().numpy() + 1).astype(float).reshape(-1, 1)
            data["tex"]["image_size"] = np.asarray(tex.image_size, float).reshape(1, 2)
            if tex.uv is not None:
                data["tex"]["uv"] = tex.uv.detach().double().cpu().numpy().reshape(-1, 6)
    if shape.triangles is not None:
        # 0-based counter-clockwise → 1-based clockwise, as published.
        data["tri"] = {"faces": (shape.triangles.cpu().numpy()[:, [0, 2, 1]] + 1).astype(float)}
    scipy.io.savemat(str(path), data, do_compression=False)
