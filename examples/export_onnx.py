"""Export a head model to ONNX and check onnxruntime against PyTorch.

The model (coefficients in SD units → vertices) is exported with a dynamic batch axis by
``torchcranio.export.to_onnx`` and run by ``torchcranio.export.OnnxModel`` (onnxruntime); the
export and its check are the demo's step (``torchcranio.demo.export_checked_onnx``).

    python examples/export_onnx.py --quick [--out model.onnx]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch

import torchcranio
from torchcranio.demo import export_checked_onnx
from torchcranio.export import OnnxModel
from torchcranio.synthetic import population

# README (Examples): onnxruntime equals torch within 1e-5 of the vertices' size (the tolerance of
# tests/export/test_onnx.py; 0 mm was measured on the quick model).
README_RELATIVE = 1e-5


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a small model")
    parser.add_argument("--out", default=None, help="where to write the .onnx file")
    args = parser.parse_args()
    res, n = (10, 20) if args.quick else (30, 100)

    pop = population(n, seed=0, resolution=res, dtype=torch.float32)
    model = torchcranio.build_model(pop.vertices, pop.triangles, n_components=10)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(args.out) if args.out else Path(tmp) / "head.onnx"
        parity = export_checked_onnx(model, path, seed=0, tol=1e-3)  # to_onnx, 8 probes compared
        runner = OnnxModel(path)
        coeffs = torch.randn(7, model.n_components, generator=torch.Generator().manual_seed(0))
        ours = model(coeffs)
        theirs = torch.as_tensor(runner(coeffs))
        diff = float((ours - theirs).abs().max())
        print(f"wrote {path.name}: {path.stat().st_size / 1e3:.0f} kB, inputs {runner.input_names}")
    print(f"batch of 7: {tuple(theirs.shape)}, max |torch - onnxruntime| = {diff:.2e} mm")
    limit = README_RELATIVE * float(ours.abs().max())
    print(f"README: within {README_RELATIVE:g} of the vertices' size ({limit:.1e} mm)")
    print(f"export check (8 probes): max |torch - onnxruntime| = {parity:.2e} mm")
    ok = theirs.shape == ours.shape and diff <= limit and parity <= limit
    print(f"check: export_onnx {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
