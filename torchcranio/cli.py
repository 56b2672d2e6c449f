"""The ``torchcranio`` command line: ``demo``, ``info MODEL``, ``export MODEL OUT.onnx``."""

from __future__ import annotations

import argparse
import sys

from torchcranio import __version__
from torchcranio.errors import TorchcranioError


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchcranio",
        description="Statistical modelling of craniofacial shape: morphable head models as "
        "PyTorch layers, registration, fitting and model building.",
    )
    parser.add_argument("--version", action="version", version=f"torchcranio {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser(
        "demo",
        help="build a head model from the embedded synthetic population and report on it",
    )
    demo.add_argument(
        "--out", default="torchcranio-demo", help="output folder (default: %(default)s)"
    )
    demo.add_argument(
        "--n", type=int, default=300, help="number of synthetic heads (default: %(default)s)"
    )
    demo.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    demo.add_argument("--quiet", action="store_true", help="no progress display")

    info = sub.add_parser("info", help="print a summary of a model file (.mat, .h5, .safetensors)")
    info.add_argument("path", help="model file")

    export = sub.add_parser("export", help="export a model file to ONNX")
    export.add_argument("path", help="model file")
    export.add_argument("out", help="output .onnx path")
    export.add_argument("--components", type=int, default=None, help="keep the first K components")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from torchcranio.demo import run_demo

            run_demo(out=args.out, n=args.n, seed=args.seed, progress=not args.quiet)
        elif args.command == "info":
            from torchcranio.io import describe

            print(describe(args.path))
        elif args.command == "export":
            from torchcranio.export.onnx import export_model_file

            path = export_model_file(args.path, args.out, n_components=args.components)
            print(f"wrote {path}")
        else:
            parser.print_help()
        return 0
    except TorchcranioError as exc:
        print(f"torchcranio: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
