"""ONNX export of model layers and an onnxruntime wrapper with the module's call signature.

:func:`to_onnx` traces a module whose ``forward`` takes one or more ``(B, k)`` coefficient
tensors, with the batch axis dynamic. For a :class:`~torchcranio.models.linear.LinearModel` the
traced computation is the module's own :func:`~torchcranio.models.linear.decode`: one GEMM with
the mean as bias, the same arithmetic as in PyTorch. :class:`OnnxModel` runs the file with
onnxruntime and accepts numpy arrays or torch tensors (and returns the same kind).
"""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from torchcranio.errors import (
    DependencyError,
    FileFormatError,
    NonFiniteError,
    NumericalError,
    ParameterError,
    ShapeError,
)

__all__ = ["to_onnx", "OnnxModel", "export_model_file", "PARITY_RTOL"]

# Largest accepted |onnxruntime - torch| relative to the largest |torch| output.
PARITY_RTOL = 1e-5
_DTYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64}


def _input_spec(model: nn.Module, example_inputs: Sequence[torch.Tensor] | None):
    """(names, example tensors) for the (B, k) inputs of ``model.forward``."""
    if example_inputs is not None:
        tensors = tuple(torch.as_tensor(t) for t in example_inputs)
        for i, t in enumerate(tensors):
            if t.dim() != 2:
                raise ShapeError(f"example_inputs[{i}]: expected (B, k), got {tuple(t.shape)}")
        names = [f"input_{i}" for i in range(len(tensors))]
        if hasattr(model, "onnx_inputs") and len(model.onnx_inputs()) == len(tensors):
            names = list(model.onnx_inputs())
        return names, tensors
    if hasattr(model, "onnx_inputs"):
        widths = dict(model.onnx_inputs())
    elif isinstance(getattr(model, "n_components", None), int):
        widths = {"coeffs": model.n_components}
    else:
        raise ParameterError(
            f"model: {type(model).__name__} does not say its inputs; give example_inputs or "
            "implement onnx_inputs() -> {name: k}"
        )
    param = next(model.parameters(), None)
    dtype = param.dtype if param is not None else torch.get_default_dtype()
    device = param.device if param is not None else torch.device("cpu")
    gen = torch.Generator().manual_seed(0)
    tensors = tuple(
        torch.randn(2, int(k), generator=gen, dtype=dtype).to(device) for k in widths.values()
    )
    return list(widths), tensors


def _output_names(model: nn.Module, n_outputs: int) -> list[str]:
    if hasattr(model, "onnx_outputs"):
        names = list(model.onnx_outputs())
        if len(names) == n_outputs:
            return names
    if n_outputs == 1:
        return ["vertices"]
    if n_outputs == 2 and hasattr(model, "texture"):
        return ["vertices", "colours"]
    return [f"output_{i}" for i in range(n_outputs)]


def to_onnx(
    model: nn.Module,
    path: str | os.PathLike,
    example_inputs: Sequence[torch.Tensor] | None = None,
    opset: int = 17,
    check: bool = True,
) -> Path:
    """Export ``model`` to an ONNX file with a dynamic batch axis.

    Args:
        model: an nn.Module whose forward takes one or more (B, k) tensors and returns a tensor
            or a tuple of tensors with the batch first (LinearModel, ShapeTextureModel, or any
            module exposing ``onnx_inputs() -> {name: k}``, or given ``example_inputs``).
        path: destination ``.onnx`` file.
        example_inputs: (B, k) tensors to trace with (default: random, from onnx_inputs()).
        opset: ONNX opset version.
        check: run the file with onnxruntime on the example inputs and raise
            :class:`NumericalError` if it differs from torch by more than ``PARITY_RTOL``.

    Returns:
        The path written.
    """
    p = Path(path)
    if not p.parent.exists():
        raise FileFormatError(f"{p}: the folder {p.parent} does not exist")
    if p.is_dir():
        raise FileFormatError(f"{p}: is a folder; expected the path of the .onnx file to write")
    if not isinstance(model, nn.Module):
        raise ParameterError(f"model: expected a torch.nn.Module, got {type(model).__name__}")
    names, inputs = _input_spec(model, example_inputs)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            reference = model(*inputs)
        outputs = reference if isinstance(reference, (tuple, list)) else (reference,)
        out_names = _output_names(model, len(outputs))
        axes = {n: {0: "batch"} for n in [*names, *out_names]}
        with warnings.catch_warnings():
            # The TorchScript exporter warns that it is legacy; it needs no onnxscript and
            # gives the same graph for this straight-line arithmetic.
            warnings.simplefilter("ignore")
            torch.onnx.export(
                model,
                tuple(inputs),
                str(p),
                input_names=names,
                output_names=out_names,
                dynamic_axes=axes,
                opset_version=int(opset),
                do_constant_folding=True,
                dynamo=False,
            )
    finally:
        model.train(was_training)
    _annotate(p, model, names, out_names)
    if check:
        got = OnnxModel(p)(*[t.detach().cpu().numpy() for t in inputs])
        got = got if isinstance(got, tuple) else (got,)
        for name, a, b in zip(out_names, got, outputs):
            ref = b.detach().cpu().numpy()
            scale = float(np.abs(ref).max()) or 1.0
            err = float(np.abs(a - ref).max()) / scale
            if err > PARITY_RTOL:
                raise NumericalError(
                    f"{p}: onnxruntime output {name!r} differs from torch by {err:.3g} "
                    f"(relative), above {PARITY_RTOL}"
                )
    return p


def _annotate(path: Path, model: nn.Module, inputs: list[str], outputs: list[str]) -> None:
    """Record the model class and sizes in the ONNX metadata (read back by OnnxModel)."""
    import onnx

    proto = onnx.load(str(path))
    info: dict[str, Any] = {"class": type(model).__name__, "inputs": inputs, "outputs": outputs}
    for attr in ("n_vertices", "n_components", "dim"):
        value = getattr(model, attr, None)
        if isinstance(value, int):
            info[attr] = value
    tri = getattr(model, "triangles", None)
    if isinstance(tri, torch.Tensor):
        info["n_triangles"] = int(tri.shape[0])
    entry = proto.metadata_props.add()
    entry.key, entry.value = "torchcranio", json.dumps(info)
    proto.producer_name = "torchcranio"
    onnx.save(proto, str(path))


class OnnxModel:
    """An onnxruntime session called like the exported module.

    ``OnnxModel(path)(coeffs)`` → vertices, with numpy arrays or torch tensors in and the same
    type out (torch outputs go to the input's device). Coefficient sets with fewer than k
    columns are padded with zeros and omitted trailing inputs are zeros, as in the module.

    Args:
        path: an ONNX file written by :func:`to_onnx`.
        providers: onnxruntime execution providers (default: CPU).
        threads: intra-op threads for onnxruntime (default: its own choice).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        providers: Sequence[str] | None = None,
        threads: int | None = None,
    ) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover - a declared dependency
            raise DependencyError("OnnxModel needs onnxruntime (pip install onnxruntime)") from exc
        p = Path(path)
        if not p.is_file():
            raise FileFormatError(f"{p}: no such file")
        opts = ort.SessionOptions()
        if threads is not None:
            opts.intra_op_num_threads = int(threads)
        try:
            self.session = ort.InferenceSession(
                str(p), sess_options=opts, providers=list(providers or ["CPUExecutionProvider"])
            )
        except Exception as exc:  # onnxruntime raises its own exception types
            raise FileFormatError(f"{p}: not a loadable ONNX model ({exc})") from exc
        self.path = p
        self.inputs = self.session.get_inputs()
        self.output_names = [o.name for o in self.session.get_outputs()]
        meta = self.session.get_modelmeta().custom_metadata_map.get("torchcranio")
        self.info: dict[str, Any] = json.loads(meta) if meta else {}

    @property
    def input_names(self) -> list[str]:
        """Names of the graph's inputs, in order."""
        return [i.name for i in self.inputs]

    def __repr__(self) -> str:
        """Return the file name and the input and output signature."""
        sig = ", ".join(f"{i.name}{tuple(i.shape)}" for i in self.inputs)
        return f"OnnxModel({self.path.name}: {sig} -> {', '.join(self.output_names)})"

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        """Run the session on coefficients given positionally or by input name."""
        given = self._given(args, kwargs)
        use_torch = any(isinstance(v, torch.Tensor) for v in given.values())
        device = next((v.device for v in given.values() if isinstance(v, torch.Tensor)), None)
        types = {spec.name: _DTYPES.get(spec.type, np.float32) for spec in self.inputs}
        given = {k: _as_array(v, k, types[k]) for k, v in given.items()}
        unbatched = all(v.ndim == 1 for v in given.values())
        outs = self.session.run(self.output_names, self._feeds(given))
        if unbatched:
            outs = [o[0] for o in outs]
        if use_torch:
            outs = [torch.from_numpy(o).to(device) for o in outs]
        return outs[0] if len(outs) == 1 else tuple(outs)

    def _given(self, args: tuple[Any, ...], kwargs: dict[str, Any]) -> dict[str, Any]:
        """Input name → value for the inputs given (positionally or by name, not None)."""
        if len(args) > len(self.inputs):
            raise ShapeError(f"expected at most {len(self.inputs)} inputs, got {len(args)}")
        given: dict[str, Any] = dict(zip(self.input_names, args))
        for key, value in kwargs.items():
            if key not in self.input_names or key in given:
                raise ParameterError(
                    f"{key}: unknown or repeated input (inputs: {self.input_names})"
                )
            given[key] = value
        given = {k: v for k, v in given.items() if v is not None}
        if not given:
            raise ShapeError("expected at least one input")
        return given

    def _feeds(self, given: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The session's feeds: given inputs as (B, width) arrays, the others zeros."""
        feeds: dict[str, np.ndarray | None] = {}
        batch = None
        for spec in self.inputs:
            if spec.name not in given:
                feeds[spec.name] = None  # filled once the batch size is known
                continue
            arr = _input_rows(given[spec.name], spec)
            if batch is not None and arr.shape[0] != batch:
                raise ShapeError(f"{spec.name}: batch {arr.shape[0]} differs from {batch}")
            batch = arr.shape[0]
            feeds[spec.name] = arr
        for spec in self.inputs:
            if feeds[spec.name] is None:
                if not isinstance(spec.shape[1], int):
                    raise ShapeError(f"{spec.name}: required (its width is not fixed)")
                feeds[spec.name] = np.zeros(
                    (batch, spec.shape[1]), dtype=_DTYPES.get(spec.type, np.float32)
                )
        return feeds  # type: ignore[return-value]


def _input_rows(arr: np.ndarray, spec: Any) -> np.ndarray:
    """One input as checked (B, width) contiguous rows, zero-padded to the graph's width."""
    width = spec.shape[1] if isinstance(spec.shape[1], int) else None
    arr = arr[None] if arr.ndim == 1 else arr
    if arr.ndim != 2:
        raise ShapeError(f"{spec.name}: expected (B, k) or (k,), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise NonFiniteError(f"{spec.name}: holds NaN or infinite values")
    if width is not None and arr.shape[1] > width:
        raise ShapeError(
            f"{spec.name}: {arr.shape[1]} coefficients given but the model has {width}"
        )
    if width is not None and arr.shape[1] < width:
        arr = np.pad(arr, ((0, 0), (0, width - arr.shape[1])))
    return np.ascontiguousarray(arr)


def _as_array(value: Any, name: str, dtype: Any) -> np.ndarray:
    """A real numeric array of ``dtype`` from a tensor / array / nested list, or ShapeError."""
    from torchcranio._checks import as_tensor

    t = as_tensor(value, name)  # refuses strings, objects, complex and ragged input
    return t.detach().cpu().numpy().astype(dtype, copy=False)


def export_model_file(
    path: str | os.PathLike, out: str | os.PathLike, n_components: int | None = None
) -> Path:
    """Load a model file (any format :func:`torchcranio.load` reads) and export it to ONNX.

    Args:
        path: model file (.safetensors, .mat, .h5).
        out: destination ``.onnx`` path.
        n_components: keep the first this many components of each linear part (default all).

    Returns:
        The path written (parity with torch checked).
    """
    from torchcranio.io.model_files import load

    model = load(path)
    if n_components is not None:
        k = int(n_components)
        if k < 1:
            raise ParameterError(f"n_components: expected ≥ 1, got {k}")
        parts = [getattr(model, "shape", None), getattr(model, "texture", None)]
        counts = [int(p.n_components) for p in parts if hasattr(p, "n_components")]
        if not counts and hasattr(model, "n_components"):
            counts = [int(model.n_components)]
        if counts and k > max(counts):
            raise ParameterError(
                f"n_components: {path} has {max(counts)} component(s), cannot keep {k}"
            )
        if hasattr(model, "texture") and hasattr(model, "shape"):
            from torchcranio.models.shape_texture import ShapeTextureModel

            model = ShapeTextureModel(
                model.shape.truncate(min(k, model.shape.n_components)),
                model.texture.truncate(min(k, model.texture.n_components)),
            )
        elif hasattr(model, "truncate"):
            model = model.truncate(min(k, model.n_components))
        else:
            raise ParameterError(f"n_components: {type(model).__name__} cannot be truncated")
    return to_onnx(model, out)
