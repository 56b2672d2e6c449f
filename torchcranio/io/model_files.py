"""Model files: ``load`` / ``save`` with the format read from the file's content.

Formats:

- **native** (``.safetensors``): the tensors of a model plus JSON metadata in the safetensors
  header (format version, model class, landmarks, symmetry map, provenance). Any model class that
  implements ``to_native() -> (tensors, metadata)`` and ``from_native(tensors, metadata)`` can be
  registered with :func:`register_model_class` and then round-trips through this format; the
  built-in classes are listed once, in :mod:`torchcranio.models.registry`.
- **LYHM MATLAB** ``.mat`` (v5 through scipy.io, v7.3 through h5py), see
  :mod:`torchcranio.io.lyhm`.
- **statismo / Scalismo HDF5** ``.h5`` (e.g. the Basel Face Model 2017), see
  :mod:`torchcranio.io.statismo`.

Every failure (missing or truncated file, missing field, inconsistent shapes, NaN, bad indices,
a basis that is not orthonormal) raises a :class:`~torchcranio.errors.TorchcranioError` subclass
whose message starts with the file name. No pickle is involved anywhere.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

from torchcranio._checks import ORTHONORMAL_TOL, check_finite
from torchcranio.errors import FileFormatError, ModelError, NotOrthonormalError, TorchcranioError
from torchcranio.io._formats import _check_file, detect_format
from torchcranio.models.registry import (
    model_class,
    model_class_name,
    register_model_class,
    registered_model_classes,
)

__all__ = [
    "FORMAT_VERSION",
    "load",
    "save",
    "describe",
    "detect_format",
    "register_model_class",
    "registered_model_classes",
]

FORMAT_VERSION = 1
_HEADER_KEY = "torchcranio"


def _name_for_model(model: Any) -> str:
    name = model_class_name(model)
    if name is None:
        raise ModelError(
            f"save: {type(model).__name__} is not registered for the native format; call "
            "torchcranio.io.model_files.register_model_class(name, cls) first"
        )
    return name


@contextmanager
def _about(path: Path) -> Iterator[None]:
    """Re-raise library errors with the file name in front; wrap foreign errors."""
    try:
        yield
    except TorchcranioError as exc:
        msg = str(exc)
        if msg.startswith(f"{path}:"):
            raise
        raise type(exc)(f"{path}: {msg}") from exc


# -- native ------------------------------------------------------------------------------------
def _save_native(model: Any, path: Path) -> None:
    from safetensors.torch import save_file

    name = _name_for_model(model)
    tensors, meta = model.to_native()
    header = {
        "format_version": FORMAT_VERSION,
        "class": name,
        "module": type(model).__module__,
        "metadata": meta,
        # How far from orthonormal each linear part was when written: a model built with a
        # skewed basis on purpose still loads, a basis damaged later does not.
        "orthonormality": {where: err for where, err, _ in _linear_parts(model)},
    }
    try:
        text = json.dumps(header)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{path}: model metadata is not JSON-serialisable: {exc}") from exc
    clean = {k: v.detach().cpu().contiguous() for k, v in tensors.items()}
    save_file(clean, str(path), metadata={_HEADER_KEY: text})
    # safetensors writes its files 0600; a model file is shared like any other output.
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(path, 0o666 & ~mask)


def _load_native(path: Path, reorthonormalise: bool = False) -> Any:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            header = fh.metadata() or {}
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - not a dict
    except (SafetensorError, OSError, ValueError) as exc:
        raise FileFormatError(f"{path}: corrupt or truncated safetensors file ({exc})") from exc
    if _HEADER_KEY not in header:
        raise FileFormatError(f"{path}: safetensors file without torchcranio metadata")
    try:
        info = json.loads(header[_HEADER_KEY])
    except json.JSONDecodeError as exc:
        raise FileFormatError(f"{path}: the torchcranio metadata is not valid JSON") from exc
    if not isinstance(info, dict):
        raise FileFormatError(
            f"{path}: the torchcranio metadata must be a JSON object, got {type(info).__name__}"
        )
    version = info.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise FileFormatError(
            f"{path}: native format version {version!r} is not supported (this library reads "
            f"versions up to {FORMAT_VERSION})"
        )
    name = info.get("class")
    cls = model_class(str(name), info.get("module"))
    if cls is None:
        raise FileFormatError(f"{path}: unknown model class {name!r} (not registered)")
    for key, value in tensors.items():
        check_finite(value, f"{path}: tensor {key!r}", FileFormatError)
    meta = info.get("metadata") or {}
    if not isinstance(meta, dict):
        raise FileFormatError(
            f"{path}: the model metadata must be a JSON object, got {type(meta).__name__}"
        )
    with _about(path):
        try:
            model = cls.from_native(tensors, meta)
        except TorchcranioError:
            raise
        except (TypeError, ValueError, KeyError, AttributeError, IndexError, RuntimeError) as exc:
            # A class's reader meeting content it did not expect: still the file's fault.
            raise FileFormatError(
                f"inconsistent {name} content ({type(exc).__name__}: {exc})"
            ) from exc
        _check_bases(model, info.get("orthonormality"), reorthonormalise)
        return model


def _linear_parts(model: Any) -> Iterator[tuple[str, float, Any]]:
    """(name, orthonormality error in its mass metric, module) of each linear part."""
    if not isinstance(model, torch.nn.Module):
        return
    from torchcranio.models.linear import orthonormality_error

    for name, part in model.named_modules():
        comps = getattr(part, "components", None)
        if not isinstance(comps, torch.Tensor) or comps.dim() != 3 or comps.shape[0] == 0:
            continue
        weights = getattr(part, "weights", None)
        weights = weights if isinstance(weights, torch.Tensor) else None
        where = f"{name + '.' if name else ''}components"
        yield where, orthonormality_error(comps, weights), part


def _check_bases(model: Any, recorded: Any, reorthonormalise: bool) -> None:
    """Check that every linear part of a loaded model is as orthonormal as when written.

    Orthonormal in its mass metric (files without that record: within ORTHONORMAL_TOL), so that a
    tampered or mis-typed file shows up here rather than as wrong shapes later.
    """
    recorded = recorded if isinstance(recorded, dict) else {}
    for where, err, part in _linear_parts(model):
        before = recorded.get(where)
        tol = ORTHONORMAL_TOL
        if isinstance(before, (int, float)) and not isinstance(before, bool):
            tol = max(tol, 1.01 * float(before) + 1e-9)
        if err <= tol:
            continue
        if not reorthonormalise or not hasattr(part, "stddev"):
            raise NotOrthonormalError(
                f"{where}: the basis is not orthonormal (max |VᵀWV - I| = {err:.3g} > {tol:.3g}); "
                "the file is damaged or was edited (load(..., reorthonormalise=True) "
                "re-diagonalises the covariance)"
            )
        from torchcranio.models.linear import orthonormalise

        weights = getattr(part, "weights", None)
        new_c, new_sd = orthonormalise(part.components.detach(), part.stddev.detach(), weights)
        part.components = torch.nn.Parameter(new_c.contiguous(), requires_grad=False)
        part.stddev = torch.nn.Parameter(new_sd.contiguous(), requires_grad=False)


# -- public ------------------------------------------------------------------------------------
def load(
    path: str | os.PathLike,
    part: str | None = None,
    reorthonormalise: bool = False,
    dtype: torch.dtype | None = None,
) -> Any:
    """Load a model file, its format read from the content.

    Args:
        path: a native ``.safetensors``, LYHM ``.mat`` (v5 or v7.3) or statismo ``.h5`` file.
        part: for LYHM / statismo files, ``"shape"``, ``"texture"`` (alias ``"color"``) or
            ``"expression"`` to get that LinearModel alone; default: the shape model, or a
            :class:`~torchcranio.models.linear.ShapeTextureModel` when the file has colours.
        reorthonormalise: re-diagonalise a basis that is not orthonormal instead of raising
            :class:`~torchcranio.errors.NotOrthonormalError` (every format; native files are
            checked in the metric of their stored mass).
        dtype: parameter dtype (default: float32 for LYHM / statismo files, the stored dtype
            for native files).

    Returns:
        The model (``LinearModel``, ``ShapeTextureModel`` or a registered class).
    """
    p = _check_file(path)
    fmt = detect_format(p)
    if fmt == "native":
        if part is not None:
            raise FileFormatError(f"{p}: part={part!r} applies to LYHM / statismo files only")
        model = _load_native(p, reorthonormalise)
        if dtype is not None and isinstance(model, torch.nn.Module):
            model = model.to(dtype)
        return model
    loader: Callable[..., Any]
    if fmt in ("mat5", "mat73"):
        from torchcranio.io.lyhm import load_lyhm as loader
    else:
        from torchcranio.io.statismo import load_statismo as loader
    with _about(p):
        return loader(p, part=part, reorthonormalise=reorthonormalise, dtype=dtype)


def save(model: Any, path: str | os.PathLike, format: str = "native") -> Path:
    """Write ``model`` to ``path``; returns the path.

    Args:
        model: a LinearModel, ShapeTextureModel or any registered class.
        path: destination file.
        format: ``"native"`` (safetensors + JSON, any registered class), ``"statismo"``
            (HDF5; LinearModel / ShapeTextureModel) or ``"mat"`` (LYHM layout, MAT v5).
    """
    p = Path(path)
    if not p.parent.exists():
        raise FileFormatError(f"{p}: the folder {p.parent} does not exist")
    if format == "native":
        _save_native(model, p)
    elif format == "statismo":
        from torchcranio.io.statismo import save_statismo

        save_statismo(model, p)
    elif format == "mat":
        from torchcranio.io.lyhm import save_lyhm

        save_lyhm(model, p)
    else:
        raise FileFormatError(f"{p}: format must be 'native', 'statismo' or 'mat', got {format!r}")
    return p


def describe(path: str | os.PathLike) -> str:
    """A short human-readable summary of a model file (used by ``torchcranio info``)."""
    p = _check_file(path)
    fmt = detect_format(p)
    model = load(p)
    lines = [f"{p}", f"  format: {fmt}", f"  class: {type(model).__name__}"]
    parts = (
        [("shape", model.shape), ("texture", model.texture)]
        if hasattr(model, "texture")
        else [("model", model)]
    )
    for label, sub in parts:
        if not hasattr(sub, "n_components"):
            continue
        var = sub.stddev.detach().double() ** 2
        total = float(sub.metadata.get("total_variance", 0.0)) if hasattr(sub, "metadata") else 0
        total = total if total > 0 else float(var.sum())
        frac = (var.cumsum(0) / total).tolist()
        counts = sorted(m for m in {1, 5, 10, 50, len(frac)} if m <= len(frac))
        marks = ", ".join(f"{m}: {frac[m - 1]:.1%}" for m in counts)
        lines.append(
            f"  {label}: {sub.n_vertices} vertices x {sub.dim}, {sub.n_components} components, "
            f"dtype {str(sub.dtype).replace('torch.', '')}"
            + (", weighted" if getattr(sub, "weights", None) is not None else "")
        )
        sd = sub.stddev.detach()
        # Coefficients are in SDs; an SD is the length of the mode's displacement over all
        # vertices (mm for shape, RGB in [0, 1] for texture; area-weighted when weighted).
        unit = "RGB units" if label == "texture" else "mm"
        lines.append(
            f"    stddev ({unit}, over all vertices): first {float(sd[0]):.4g}, "
            f"last {float(sd[-1]):.4g}"
        )
        lines.append(f"    cumulative variance: {marks}")
        tri = getattr(sub, "triangles", None)
        if tri is not None:
            lines.append(f"    triangles: {tri.shape[0]}")
        if getattr(sub, "landmarks", None):
            names = ", ".join(list(sub.landmarks)[:6]) + (", ..." if len(sub.landmarks) > 6 else "")
            lines.append(f"    landmarks: {len(sub.landmarks)} ({names})")
    if hasattr(model, "metadata") and model.metadata:
        keys = ", ".join(sorted(model.metadata)[:8])
        lines.append(f"  metadata: {keys}")
    return "\n".join(lines)
