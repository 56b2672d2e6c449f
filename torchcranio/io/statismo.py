"""statismo / Scalismo HDF5 model files (the Basel Face Model 2017 layout).

Lüthi et al., "Statismo - A framework for PCA based statistical models", Insight Journal 2012.
Each model group (``/shape``, optional ``/color`` and ``/expression``; or a single model at the
file's root) holds ``model/mean`` (3N,), ``model/pcaBasis`` (3N, K) with orthonormal columns,
``model/pcaVariance`` (K,) and ``model/noiseVariance``, and ``representer/points`` (3, N) with
``representer/cells`` (3, F), 0-based. Landmarks stored as BFM-style JSON
(``/metadata/landmarks/json``: ``[{"id": name, "coordinates": [x, y, z]}, ...]``) are attached to
the nearest mean vertex.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio._checks import ORTHONORMAL_TOL, check_triangles
from torchcranio.errors import FileFormatError, ModelError
from torchcranio.io._pca_arrays import check_pca_arrays, corrupt_content, pca_components

__all__ = ["load_statismo", "save_statismo"]

_PARTS = {
    "shape": "shape",
    "texture": "color",
    "color": "color",
    "colour": "color",
    "expression": "expression",
}


def _dataset(fh: Any, name: str, path: Path) -> np.ndarray:
    import h5py

    if name not in fh or not isinstance(fh[name], h5py.Dataset):
        raise FileFormatError(f"{path}: missing dataset /{name}")
    try:
        arr = np.asarray(fh[name][()])
    except (OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: cannot read /{name} (truncated file?): {exc}") from exc
    if arr.dtype.kind not in "biuf":
        raise FileFormatError(f"{path}: /{name} must hold real numbers, got dtype {arr.dtype}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise FileFormatError(f"{path}: /{name} holds NaN or infinite values")
    return arr


def _read_part(
    fh: Any, prefix: str, path: Path, reorthonormalise: bool, dtype: torch.dtype | None
) -> Any:
    from torchcranio.models.linear import LinearModel

    g = f"{prefix}/" if prefix else ""
    mean = _dataset(fh, f"{g}model/mean", path).astype(np.float64).ravel()
    basis = _dataset(fh, f"{g}model/pcaBasis", path).astype(np.float64)
    var = _dataset(fh, f"{g}model/pcaVariance", path).astype(np.float64).ravel()
    names = (f"/{g}model/mean", f"/{g}model/pcaBasis", f"/{g}model/pcaVariance")
    n, basis = check_pca_arrays(mean, basis, var, path, names)
    noise = 0.0
    if f"{g}model/noiseVariance" in fh:
        raw = np.asarray(_dataset(fh, f"{g}model/noiseVariance", path)).ravel()
        if raw.size != 1 or not raw[0] >= 0:
            raise ModelError(
                f"{path}: /{g}model/noiseVariance must be one value ≥ 0, got {raw.tolist()[:4]}"
            )
        noise = float(raw[0])

    tri = None
    if f"{g}representer/cells" in fh:
        cells = _dataset(fh, f"{g}representer/cells", path)
        if cells.ndim != 2 or 3 not in cells.shape:
            raise ModelError(f"{path}: /{g}representer/cells must be (3, F), got {cells.shape}")
        where = f"{path}: /{g}representer/cells"
        try:
            tri = check_triangles(
                cells.T if cells.shape[0] == 3 else cells, n, where, error=ModelError
            ).numpy()
        except ModelError as exc:
            raise ModelError(f"{exc} (statismo cells are 0-based)") from exc
    if f"{g}representer/points" in fh:
        pts = _dataset(fh, f"{g}representer/points", path)
        if pts.size != mean.size:
            raise ModelError(
                f"{path}: /{g}representer/points has {pts.size // 3} points but the mean has {n}"
            )

    comps, sd = pca_components(basis, var, n, path, names[1], reorthonormalise, ORTHONORMAL_TOL)
    meta = {
        "source": path.name,
        "format": "statismo",
        "part": prefix or "model",
        "noise_variance": noise,
    }
    return LinearModel(mean.reshape(n, 3), comps, sd, triangles=tri, metadata=meta, dtype=dtype)


def _landmarks(fh: Any, mean: torch.Tensor) -> dict[str, int]:
    if "metadata/landmarks/json" not in fh:
        return {}
    raw = fh["metadata/landmarks/json"][()]
    text = raw.decode() if isinstance(raw, bytes) else str(np.asarray(raw).ravel()[0])
    try:
        items = json.loads(text)
        out = {}
        for item in items:
            pos = torch.tensor(item["coordinates"], dtype=mean.dtype)
            out[str(item["id"])] = int((mean - pos).norm(dim=1).argmin())
        return out
    except (ValueError, KeyError, TypeError):
        return {}  # landmarks are optional decoration; a malformed block is not fatal


def load_statismo(
    path: str | Path,
    part: str | None = None,
    reorthonormalise: bool = False,
    dtype: torch.dtype | None = None,
) -> Any:
    """Read a statismo ``.h5`` model.

    Returns the shape LinearModel, or a ShapeTextureModel when the file has ``/color``;
    ``part`` in ``"shape"``, ``"texture"`` / ``"color"``, ``"expression"`` selects one model.
    """
    import h5py

    p = Path(path)
    if part is not None and part not in _PARTS:
        raise FileFormatError(f"{p}: part must be 'shape', 'texture' or 'expression', got {part!r}")
    try:
        fh = h5py.File(str(p), "r")
    except OSError as exc:
        raise FileFormatError(f"{p}: corrupt or truncated HDF5 file ({exc})") from exc
    with fh, corrupt_content(p, "HDF5 file"):
        if "shape/model" in fh:
            root = "shape"
        elif "model" in fh:
            root = ""
        else:
            raise FileFormatError(f"{p}: missing group /shape/model (is this a statismo model?)")
        if part is not None:
            key = root if _PARTS[part] == "shape" else _PARTS[part]
            if key and f"{key}/model" not in fh:
                raise FileFormatError(f"{p}: missing group /{key}/model")
            model = _read_part(fh, key, p, reorthonormalise, dtype)
            if _PARTS[part] == "shape":
                model.landmarks = _landmarks(fh, model.mean.detach())
            return model
        shape = _read_part(fh, root, p, reorthonormalise, dtype)
        shape.landmarks = _landmarks(fh, shape.mean.detach())
        if "color/model" not in fh:
            return shape
        from torchcranio.models.shape_texture import ShapeTextureModel

        colour = _read_part(fh, "color", p, reorthonormalise, dtype)
        if colour.triangles is None and shape.triangles is not None:
            colour.triangles = shape.triangles.clone()
        return ShapeTextureModel(shape, colour)


def save_statismo(model: Any, path: str | Path) -> None:
    """Write a LinearModel (as ``/shape``) or ShapeTextureModel (``/shape`` + ``/color``)."""
    import h5py

    parts = (
        [("shape", model.shape), ("color", model.texture)]
        if hasattr(model, "texture")
        else [("shape", model)]
    )
    for _, sub in parts:
        if not hasattr(sub, "components") or sub.dim != 3:
            raise ModelError(f"{path}: the statismo layout stores 3D LinearModels only")
    with h5py.File(str(path), "w") as fh:
        fh.create_dataset("version/majorVersion", data=0)
        fh.create_dataset("version/minorVersion", data=9)
        for key, sub in parts:
            k = sub.n_components
            noise = float(sub.metadata.get("noise_variance", 0.0))
            fh.create_dataset(f"{key}/model/mean", data=sub.mean.detach().cpu().numpy().ravel())
            basis = sub.components.detach().cpu().numpy().reshape(k, -1).T
            fh.create_dataset(f"{key}/model/pcaBasis", data=basis)
            var = sub.stddev.detach().cpu().double().numpy() ** 2
            fh.create_dataset(f"{key}/model/pcaVariance", data=var)
            fh.create_dataset(f"{key}/model/noiseVariance", data=noise)
            fh.create_dataset(f"{key}/representer/points", data=sub.mean.detach().cpu().numpy().T)
            if sub.triangles is not None:
                cells = sub.triangles.cpu().numpy().T.astype(np.uint32)
                fh.create_dataset(f"{key}/representer/cells", data=cells)
        shape = parts[0][1]
        if shape.landmarks:
            mean = shape.mean.detach().cpu().double()
            items = [{"id": n, "coordinates": mean[i].tolist()} for n, i in shape.landmarks.items()]
            fh.create_dataset("metadata/landmarks/json", data=json.dumps(items))
