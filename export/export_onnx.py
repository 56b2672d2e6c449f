"""Export a model file to ONNX and check it against PyTorch.

Usage::

    python export/export_onnx.py MODEL_FILE OUT.onnx [--components K] [--batch B]

MODEL_FILE is anything ``torchcranio.load`` reads (native ``.safetensors``, LYHM ``.mat``,
statismo ``.h5``). The ONNX graph has a dynamic batch axis; after writing it, the script decodes
a random batch with both onnxruntime and PyTorch and prints the largest relative difference.
The same export is available as ``torchcranio export MODEL_FILE OUT.onnx``.
"""

from __future__ import annotations

import argparse
import sys

import torch

from torchcranio.errors import TorchcranioError
from torchcranio.export.onnx import OnnxModel, export_model_file
from torchcranio.io.model_files import load


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", help="model file (.safetensors, .mat, .h5)")
    parser.add_argument("out", help="output .onnx path")
    parser.add_argument("--components", type=int, default=None, help="keep the first K")
    parser.add_argument("--batch", type=int, default=64, help="batch size of the check")
    args = parser.parse_args(argv)
    try:
        path = export_model_file(args.model, args.out, n_components=args.components)
        runner = OnnxModel(path)
        model = load(args.model)
        gen = torch.Generator().manual_seed(0)
        dtype = next(model.parameters()).dtype
        inputs = []
        for spec in runner.inputs:
            inputs.append(torch.randn(args.batch, spec.shape[1], generator=gen, dtype=dtype))
        got = runner(*inputs)
        with torch.no_grad():
            ref = model(*inputs)
        got = got if isinstance(got, tuple) else (got,)
        ref = ref if isinstance(ref, tuple) else (ref,)
        print(f"wrote {path}")
        for name, a, b in zip(runner.output_names, got, ref):
            rel = float((a - b).abs().max() / b.abs().max())
            print(f"  {name}: shape {tuple(a.shape)}, max relative difference {rel:.2e}")
        print(f"  inputs: {', '.join(f'{s.name} (batch, {s.shape[1]})' for s in runner.inputs)}")
        return 0
    except TorchcranioError as exc:
        print(f"export_onnx: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
