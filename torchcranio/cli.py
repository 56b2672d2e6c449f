"""The ``torchcranio`` command line.

``demo``, ``info MODEL``, ``export MODEL OUT.onnx``, ``synth-scans OUT``, ``build CONFIG.yaml``,
``assess MODEL SCAN [SCAN2]``.

Exit status: 0 done; 2 bad input or a failed step (a typed :class:`TorchcranioError`); 3
``build`` made its model but some scans failed or were rejected (``--allow-failures`` gives 0);
130 Ctrl-C and 143 SIGTERM (finished work is kept; the same command resumes).
"""

from __future__ import annotations

import argparse
import sys

from torchcranio import __version__
from torchcranio.errors import TorchcranioError

EXIT_OK = 0
EXIT_ERROR = 2
EXIT_SCANS_FAILED = 3


def _progress(quiet: bool) -> bool:
    """A progress bar by default when stderr is a terminal; never with ``--quiet``."""
    return not quiet and sys.stderr.isatty()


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

    info = sub.add_parser(
        "info", help="print a summary of a model file (.mat, .h5, .safetensors, .onnx)"
    )
    info.add_argument("path", help="model file")

    export = sub.add_parser("export", help="export a model file to ONNX")
    export.add_argument("path", help="model file")
    export.add_argument("out", help="output .onnx path")
    export.add_argument("--components", type=int, default=None, help="keep the first K components")

    build = sub.add_parser(
        "build",
        help="build a model from scans with landmarks (registration, GPA, PCA, report)",
    )
    build.add_argument("config", help="YAML configuration (see configs/build_model.yaml)")
    build.add_argument("--output", default=None, help="output folder (overrides the config)")
    build.add_argument(
        "--executor", choices=("serial", "processes", "dask"), default=None, help="run items here"
    )
    build.add_argument("--workers", type=int, default=None, help="parallel workers")
    build.add_argument(
        "--address",
        default=None,
        help="a running Dask scheduler (tcp://host:8786) to run the scans on; implies "
        "--executor dask",
    )
    build.add_argument("--no-resume", action="store_true", help="recompute finished scans")
    build.add_argument(
        "--progress", action="store_true", help="show a progress bar even when not on a terminal"
    )
    build.add_argument("--quiet", action="store_true", help="no progress bar")
    build.add_argument(
        "--allow-failures",
        action="store_true",
        help=f"exit 0 when some scans failed or were rejected (default: exit {EXIT_SCANS_FAILED})",
    )
    synth = sub.add_parser(
        "synth-scans",
        help="write simulated scans of synthetic heads with landmark files (input for build)",
    )
    synth.add_argument("out", help="output folder (e.g. scans)")
    synth.add_argument("--n", type=int, default=10, help="number of scans (default: %(default)s)")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default: %(default)s)")
    synth.add_argument(
        "--resolution", type=int, default=20, help="head template resolution (default: 20)"
    )
    synth.add_argument("--format", choices=("ply", "obj"), default="ply", help="mesh format")
    synth.add_argument(
        "--landmarks", choices=("json", "pp"), default="json", help="landmark file format"
    )
    synth.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_assess_parser(sub)
    return parser


def _add_assess_parser(sub: argparse._SubParsersAction) -> None:
    assess = sub.add_parser(
        "assess",
        help="distance of a scan (and of a second, post-operative one) from a model's norm",
        description="Register the scan(s) to the model's mean, project, and print the "
        "Mahalanobis distance over the first K components with its percentile and z-scores "
        "(thesis §4.8.2); writes assessment.json, the PC1-PC2 plot and deviation maps.",
    )
    assess.add_argument("model", help="model file (.safetensors, .mat, .h5) with triangles")
    assess.add_argument("scan", help="the scan (mesh file, millimetres)")
    assess.add_argument("scan2", nargs="?", default=None, help="the same patient after treatment")
    assess.add_argument(
        "--landmarks",
        nargs="+",
        default=None,
        metavar="F",
        help="landmark file(s), one per scan (default: <scan>.json, .pp or _landmarks.json "
        "next to it, if present)",
    )
    assess.add_argument(
        "--components", type=int, default=2, help="components of the distance (default: 2)"
    )
    assess.add_argument(
        "--config",
        default=None,
        help="a build configuration whose registration: section is used (default: the build "
        "pipeline's default registration)",
    )
    assess.add_argument("--out", default=None, help="output folder (default: assess-<scan>)")


def _run_assess(args: argparse.Namespace) -> None:
    from pathlib import Path

    from torchcranio.analysis.scan_assessment import assess_scans
    from torchcranio.errors import ParameterError
    from torchcranio.pipeline.config import landmark_file_for, load_config

    scans = [Path(args.scan)] + ([Path(args.scan2)] if args.scan2 else [])
    if args.landmarks is not None and len(args.landmarks) != len(scans):
        raise ParameterError(
            f"--landmarks: expected {len(scans)} file(s), one per scan, got {len(args.landmarks)}"
        )
    marks = args.landmarks or [landmark_file_for(s) for s in scans]
    out = Path(args.out) if args.out else Path(f"assess-{scans[0].stem}")
    # The pipeline's own checks of the registration section (method and register() options).
    section = {}
    if args.config is not None:
        import yaml

        section = (yaml.safe_load(Path(args.config).read_text(encoding="utf-8")) or {}).get(
            "registration"
        ) or {}
    cfg = load_config(
        {"scans": [str(s) for s in scans], "output": str(out), "registration": section}
    )
    res = assess_scans(
        args.model,
        [str(s) for s in scans],
        [None if m is None else str(m) for m in marks],
        n_components=args.components,
        method=cfg.registration["method"],
        options=cfg.registration["options"],
        out=out,
    )
    a = res.assessment
    print(f"model {args.model}: distances over the first {a.n_components} components")
    labels = [s.stem for s in scans]
    for label, result, qc in zip(labels, [a.pre, a.post], res.registration):
        print(f"{label}: {result.describe(0)}")
        lme = qc.get("landmark_error")
        print(
            f"  registration ({cfg.registration['method']}): nearest-point error "
            f"{qc.get('nearest_point_error', float('nan')):.2f} mm"
            + ("" if lme is None else f", landmark error {lme:.2f} mm")
        )
    if a.post is not None:
        s = a.summary()
        print(
            f"change: {s['mean_pre_sd']:.2f} → {s['mean_post_sd']:.2f} SD "
            f"({s['change_percent']:.1f} % closer to the norm)"
        )
    for name, path in res.files.items():
        print(f"wrote {path} ({name})")


def _run_build(args: argparse.Namespace) -> int:
    from torchcranio.pipeline import build_from_scans

    overrides: dict = {}
    if args.output is not None:
        overrides["output"] = args.output
    execution = {
        k: v for k, v in (("executor", args.executor), ("workers", args.workers)) if v is not None
    }
    if args.address is not None:
        execution.update(address=args.address, executor=args.executor or "dask")
    if execution:
        overrides["execution"] = execution
    if args.no_resume:
        overrides["resume"] = False
    if args.progress or _progress(args.quiet):
        overrides["progress"] = True
    try:
        res = build_from_scans(args.config, **overrides)
    except KeyboardInterrupt as exc:
        saved, total = getattr(exc, "saved", None), getattr(exc, "total", None)
        if saved is not None:
            exc.args = (
                f"interrupted: {saved} of {total} scans saved; rerun the same command to resume",
            )
        raise
    except TorchcranioError:
        _print_failed(_read_report_items(args, overrides))
        raise
    s = res.report["summary"]
    print(
        f"scans {s['n_scans']}: done {s['done']}, resumed {s['resumed']}, failed {s['failed']}, "
        f"rejected {s['rejected']}"
    )
    bad = _print_failed(res.items)
    shape = getattr(res.model, "shape", res.model)
    print(f"wrote {res.model_path} ({shape.n_components} components)")
    print(f"wrote {res.report_path}")
    if bad and not args.allow_failures:
        print(
            f"torchcranio: {bad} scan(s) failed or were rejected (listed above); exit "
            f"{EXIT_SCANS_FAILED} (--allow-failures to accept)",
            file=sys.stderr,
        )
        return EXIT_SCANS_FAILED
    return EXIT_OK


def _print_failed(items: list[dict]) -> int:
    """Name each failed or rejected scan with its reason; the count."""
    bad = [r for r in items if r.get("status") in ("failed", "rejected")]
    for r in bad:
        reason = (r.get("error") or "").strip().splitlines()
        print(
            f"  {r['status']}: {r['name']}: {reason[0] if reason else 'no reason recorded'}",
            file=sys.stderr,
        )
    return len(bad)


def _read_report_items(args: argparse.Namespace, overrides: dict) -> list[dict]:
    """The items of the report a failed build left behind (none when it stopped before)."""
    import json
    from pathlib import Path

    try:
        from torchcranio.pipeline.config import load_config

        out = load_config(args.config, **overrides).output
        return json.loads((Path(out) / "report.json").read_text(encoding="utf-8"))["items"]
    except (TorchcranioError, OSError, ValueError, KeyError, TypeError):
        return []


def _describe_onnx(path: str) -> str:
    """Inputs, outputs and metadata of an exported ONNX graph."""
    from pathlib import Path

    import onnx

    from torchcranio.errors import FileFormatError

    if not Path(path).is_file():
        raise FileFormatError(f"{path}: no such file")
    try:
        graph = onnx.load(path, load_external_data=False)
    except Exception as exc:  # onnx raises DecodeError and friends for damaged files
        raise FileFormatError(f"{path}: not an ONNX model ({exc})") from exc

    def dims(value) -> str:
        shape = value.type.tensor_type.shape.dim
        return "(" + ", ".join(d.dim_param or str(d.dim_value) for d in shape) + ")"

    opsets = ", ".join(f"{o.domain or 'ai.onnx'} {o.version}" for o in graph.opset_import)
    lines = [path, "  format: onnx", f"  opset: {opsets}"]
    lines += [f"  input {v.name}: {dims(v)}" for v in graph.graph.input]
    lines += [f"  output {v.name}: {dims(v)}" for v in graph.graph.output]
    for prop in graph.metadata_props:
        lines.append(f"  {prop.key}: {prop.value[:120]}")
    return "\n".join(lines)


def _run_synth_scans(args: argparse.Namespace) -> None:
    from torchcranio.pipeline.synth_scans import write_synthetic_scans

    paths = write_synthetic_scans(
        args.out,
        args.n,
        seed=args.seed,
        resolution=args.resolution,
        mesh_format=args.format,
        landmark_format=args.landmarks,
        progress=_progress(args.quiet),
    )
    print(
        f"wrote {len(paths)} scans with .{args.landmarks} landmarks and metadata.csv to {args.out}"
    )


def main(argv: list[str] | None = None) -> int:
    """Run the ``torchcranio`` command line; returns the process exit status."""
    parser = _build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "demo":
            from torchcranio.demo import run_demo

            run_demo(out=args.out, n=args.n, seed=args.seed, progress=_progress(args.quiet))
        elif args.command == "info":
            if str(args.path).lower().endswith(".onnx"):
                print(_describe_onnx(args.path))
            else:
                from torchcranio.io import describe

                print(describe(args.path))
        elif args.command == "export":
            from torchcranio.export.onnx import export_model_file

            path = export_model_file(args.path, args.out, n_components=args.components)
            print(f"wrote {path}")
        elif args.command == "build":
            return _run_build(args)
        elif args.command == "synth-scans":
            _run_synth_scans(args)
        elif args.command == "assess":
            _run_assess(args)
        else:
            parser.print_help()
        return EXIT_OK
    except TorchcranioError as exc:
        print(f"torchcranio: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt as exc:
        # Ctrl-C or SIGTERM: finished scans are kept; a rerun resumes from them.
        signum = getattr(exc, "signum", 2)
        text = str(exc)
        if text.startswith("interrupted:"):
            print(f"torchcranio: {text}", file=sys.stderr)
        else:
            print(
                f"torchcranio: interrupted ({text or 'SIGINT'}); finished results are kept, "
                "rerun the same command to resume",
                file=sys.stderr,
            )
        return 128 + int(signum)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
