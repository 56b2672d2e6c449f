"""The model-building job: scans with landmarks to a model file and a quality report.

Scans with landmarks → registered template → GPA → (W)PCA → model file and a quality report (thesis
§4.2-§4.4 and §4.7.3, the LYHM pipeline end to end).

Each scan is registered on its own (:func:`torchcranio.pipeline.jobs.register_item`: landmark
similarity, then dense correspondence by :func:`torchcranio.registration.register`) and its
result written to ``<output>/registered/`` at once; a rerun skips the items whose result is there
with the same fingerprint; a scan that fails is recorded in the report and left out. The
registered vertex sets are then aligned by generalised Procrustes and reduced by (weighted) PCA
(:func:`torchcranio.build_model`), the model is saved natively and the report gives
compactness, generalisation and specificity (:mod:`torchcranio.metrics`) and each scan's QC.

Items run in a loop by default, or in a process pool, or on a Dask cluster.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio._checks import as_tensor
from torchcranio._files import atomic_write
from torchcranio.errors import (
    DegenerateInputError,
    FileFormatError,
    OutputError,
    ParameterError,
    TorchcranioError,
)
from torchcranio.pipeline.config import BuildConfig, load_config
from torchcranio.pipeline.executors import (
    EXECUTORS,
    JobCancelled,
    cancel_on_sigterm,
    failed_record,
)
from torchcranio.pipeline.jobs import (
    REGISTERED_FOLDER,
    fingerprint,
    load_template,
    read_registered,
    register_item,
    registered_path,
    remove_stale_temporaries,
)

__all__ = ["BuildResult", "build_from_scans"]

REPORT_JSON = "report.json"
REPORT_MD = "report.md"


@dataclass
class BuildResult:
    """What :func:`build_from_scans` made.

    Attributes:
        model: the :class:`~torchcranio.LinearModel` (None when fewer than two scans passed).
        model_path: the saved model file (None without a model).
        report: the report as a dict (also written as ``report.json`` and ``report.md``).
        report_path: the JSON report.
        items: one record per scan, in input order (``status``: "done", "resumed", "failed"
            or "rejected").
    """

    model: Any
    model_path: Path | None
    report: dict[str, Any]
    report_path: Path
    items: list[dict[str, Any]]

    @property
    def n_failed(self) -> int:
        """Number of scans whose registration failed."""
        return sum(r["status"] == "failed" for r in self.items)


def _plain_landmarks(lms: Any) -> Any:
    """In-memory landmarks as JSON-like values (positions as lists, indices as ints)."""
    if lms is None or isinstance(lms, (str, Path)):
        return None if lms is None else str(lms)
    if not isinstance(lms, Mapping):
        raise ParameterError(
            f"landmarks: expected a file or a name → position mapping, got {type(lms).__name__}"
        )
    out: dict[str, Any] = {}
    for name, value in dict(lms).items():
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            out[str(name)] = int(value)
            continue
        t = as_tensor(value, f"landmarks[{name!r}]")
        if t.dim() == 0 and not t.is_floating_point() and t.dtype != torch.bool:
            out[str(name)] = int(t)
            continue
        if t.numel() != 3:
            raise ParameterError(
                f"landmarks[{name!r}]: expected a vertex index or an (x, y, z) position, got "
                f"shape {tuple(t.shape)}"
            )
        out[str(name)] = [float(c) for c in t.reshape(-1)]
    return out


def _tasks(cfg: BuildConfig) -> list[dict[str, Any]]:
    template = {
        k: (None if v is None else str(v) if isinstance(v, Path) else v)
        for k, v in cfg.template.items()
    }
    tasks = []
    for name, mesh, lms in cfg.scans:
        invalid = None
        colour: dict[str, Any] = {}
        mesh_src: Any = str(mesh) if isinstance(mesh, Path) else None
        try:  # a bad in-memory mesh or landmark set fails its item only
            if mesh_src is None:
                from torchcranio.structures import as_mesh

                m = as_mesh(mesh, f"scans[{name!r}]", dtype=torch.float64)
                mesh_src = {"vertices": m.vertices.numpy(), "triangles": m.triangles.numpy()}
                if cfg.texture["mode"]:
                    from torchcranio.pipeline.texture import scan_colour_payload

                    colour = scan_colour_payload(m)
                if lms is None and getattr(mesh, "landmarks", None):
                    lms = mesh.landmarks
            lms = _plain_landmarks(lms)
        except TorchcranioError as exc:
            mesh_src, lms, invalid = None, None, exc
        task = {
            "name": name,
            "mesh": mesh_src,
            "landmarks": lms,
            "template": template,
            "method": cfg.registration["method"],
            "options": cfg.registration["options"],
            "output": str(cfg.output),
            "require_landmarks": cfg.require_landmarks,
            "save_meshes": cfg.save_meshes,
            "threads": cfg.execution["threads"],
        }
        if cfg.texture["mode"]:
            task["texture"] = dict(cfg.texture)
            task["colour"] = colour
        task["fingerprint"] = fingerprint(task)
        if invalid is not None:
            task["invalid"] = invalid
        tasks.append(task)
    return tasks


def _finished(task: Mapping[str, Any], n_vertices: int) -> tuple[dict[str, Any] | None, str]:
    """The stored record of an item finished by an earlier run with the same fingerprint.

    Or None and the reason it is computed again (no file, other settings, a file failing
    verification).
    """
    path = registered_path(task["output"], task["name"])
    if not path.is_file():
        return None, ""
    try:
        _, record = read_registered(path, n_vertices)
    except FileFormatError as exc:
        return None, f"the stored result failed verification and was recomputed: {exc}"
    if record.get("fingerprint") != task["fingerprint"] or record.get("status") != "done":
        return None, ""
    return {**record, "status": "resumed", "file": str(path)}, ""


def _qc_verdict(record: dict[str, Any], cfg: BuildConfig) -> dict[str, Any]:
    limits = {
        "max_nearest_point_error": "nearest_point_error",
        "max_landmark_error": "landmark_error",
    }
    reasons = []
    for key, qc_name in limits.items():
        limit = cfg.qc[key]
        value = record["qc"].get(qc_name)
        if limit is not None and value is not None and value > limit:
            reasons.append(f"{qc_name} {value:.3g} mm > {key} {limit:g} mm")
    # The registration's own verdict (torchcranio.registration.qc).
    if cfg.qc.get("registration_checks", True) and record["qc"].get("passed") is False:
        reasons += list(record["qc"].get("failures") or ["registration QC failed"])
    if reasons:
        record = {**record, "status": "rejected", "error": "QC: " + "; ".join(reasons)}
    return record


def _curve(values: torch.Tensor) -> list[float]:
    return [float(v) for v in values]


def _metrics(model: Any, x: torch.Tensor, cfg: BuildConfig, tri: torch.Tensor) -> dict[str, Any]:
    from torchcranio.building.build import vertex_mass
    from torchcranio.geometry.gpa import generalized_procrustes
    from torchcranio.metrics import model as qm

    out: dict[str, Any] = {"compactness": _curve(qm.compactness(model))}
    s = x.shape[0]
    k_cap = cfg.metrics["max_components"]
    if s >= 3:
        k = min(s - 2, k_cap or s - 2)
        out["generalisation_mm"] = _curve(
            qm.generalisation(
                x,
                max_components=k,
                triangles=tri,
                weighted=cfg.model["weighted"],
                scale=cfg.model["scale"],
            )
        )
    else:
        out["generalisation_mm"] = None
        out["generalisation_note"] = f"needs at least 3 scans, got {s}"
    # Specificity compares samples with the training shapes in the model's (GPA) frame.
    mass = vertex_mass(x.mean(0), tri) if cfg.model["weighted"] else None
    aligned = generalized_procrustes(x, scale=cfg.model["scale"], weights=mass).aligned
    k = min(model.n_components, k_cap or model.n_components)
    g = torch.Generator().manual_seed(cfg.metrics["seed"])
    out["specificity_mm"] = _curve(
        qm.specificity(
            model,
            aligned.to(model.mean.dtype),
            n_samples=cfg.metrics["n_samples"],
            max_components=k,
            generator=g,
        )
    )
    return out


def _markdown(report: dict[str, Any]) -> str:
    lines = ["# Model-building report", ""]
    s = report["summary"]
    lines += [
        f"- scans: {s['n_scans']} (done {s['done']}, resumed {s['resumed']}, failed "
        f"{s['failed']}, rejected by QC {s['rejected']})",
        f"- registration: {report['config']['registration']['method']}",
        f"- model: {report['model']['file'] or 'not built'}",
    ]
    m = report["model"]
    if m.get("n_components"):
        lines.append(
            f"- components: {m['n_components']}, vertices: {m['n_vertices']}, weighted: "
            f"{m['weighted']}"
        )
    lines += [
        "",
        "## Scans",
        "",
        "| scan | status | NPE mean (mm) | landmark error (mm) | time (s) | note |",
        "|---|---|---|---|---|---|",
    ]
    for r in report["items"]:
        npe = r["qc"].get("nearest_point_error")
        lme = r["qc"].get("landmark_error")
        note = (r.get("error") or "").replace("|", "/").replace("\n", " ")[:160]
        lines.append(
            f"| {r['name']} | {r['status']} | {'' if npe is None else f'{npe:.3f}'} | "
            f"{'' if lme is None else f'{lme:.3f}'} | {r['seconds']:.2f} | {note} |"
        )
    q = report.get("metrics") or {}
    if q.get("compactness"):
        lines += [
            "",
            "## Model quality",
            "",
            "| m | compactness | generalisation (mm) | specificity (mm) |",
            "|---|---|---|---|",
        ]
        gen = q.get("generalisation_mm") or []
        spec = q.get("specificity_mm") or []
        for i, c in enumerate(q["compactness"]):
            gv = f"{gen[i]:.3f}" if i < len(gen) else ""
            sv = f"{spec[i]:.3f}" if i < len(spec) else ""
            lines.append(f"| {i + 1} | {c:.4f} | {gv} | {sv} |")
    t = q.get("texture") or {}
    if t.get("compactness"):
        lines += [
            "",
            "## Texture model quality (RGB in [0, 1])",
            "",
            "| m | compactness | generalisation | specificity |",
            "|---|---|---|---|",
        ]
        gen = t.get("generalisation") or []
        spec = t.get("specificity") or []
        for i, c in enumerate(t["compactness"]):
            gv = f"{gen[i]:.4f}" if i < len(gen) else ""
            sv = f"{spec[i]:.4f}" if i < len(spec) else ""
            lines.append(f"| {i + 1} | {c:.4f} | {gv} | {sv} |")
    if report.get("submodels"):
        from torchcranio.pipeline.submodels import submodels_markdown

        lines += submodels_markdown(report["submodels"])
    return "\n".join(lines) + "\n"


def _write_text(path: Path, text: str) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def build_from_scans(
    config: str | os.PathLike | Mapping[str, Any] | BuildConfig,
    *,
    client: Any = None,
    **overrides: Any,
) -> BuildResult:
    """Build a statistical head model from raw scans (thesis Fig. 4.1: registration, GPA, PCA).

    Args:
        config: a YAML file (keys documented in ``configs/build_model.yaml``), a dict with the
            same keys, or a :class:`~torchcranio.pipeline.config.BuildConfig`.
        client: an existing ``dask.distributed.Client`` for ``executor: dask`` (else one is made
            from ``execution.address`` or a ``LocalCluster``).
        overrides: top-level configuration keys replacing the file's (``output=...``,
            ``execution={"executor": "dask"}``).

    Returns:
        :class:`BuildResult`. Written under ``output``: ``registered/<scan>.safetensors`` (and
        ``.ply``) per finished scan, the model file, ``report.json`` and ``report.md``.

    Raises:
        DegenerateInputError: fewer than two scans were registered and passed QC (the report
            is written first, with each scan's error).

    Example:
        >>> res = build_from_scans({"scans": "scans/", "output": "out/"})   # doctest: +SKIP
        >>> res.model.n_components, res.report["summary"]["failed"]   # doctest: +SKIP
    """
    if isinstance(config, BuildConfig):
        if overrides:
            raise ParameterError(
                f"overrides: a checked BuildConfig takes none, got {sorted(overrides)}; "
                "pass the dict or YAML path instead"
            )
        cfg = config
    else:
        cfg = load_config(config, **overrides)
    start = time.perf_counter()
    _prepare_output(cfg.output, cfg.model["file"])
    template = load_template(
        {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.template.items()}
    )
    tasks = _tasks(cfg)
    records, pending = _resume(tasks, cfg, template.n_vertices)
    try:
        with cancel_on_sigterm():
            _run(pending, cfg, client, records)
    except KeyboardInterrupt:
        # Ctrl-C or SIGTERM: the executor has cancelled what had not started; record what is
        # finished (on disk, resumed by the next run) and what is not, then stop.
        items = [records.get(t["name"]) or _cancelled(t) for t in tasks]
        report = _report(cfg, items, {"file": None, "error": "interrupted"}, None, start)
        with contextlib.suppress(OutputError):
            _write_report(cfg, report)
        # What the command line tells the user: how much a rerun will resume.
        exc = sys.exc_info()[1]
        exc.saved = sum(r["status"] in ("done", "resumed") for r in items)  # type: ignore[union-attr]
        exc.total = len(items)  # type: ignore[union-attr]
        raise
    items = [_qc_verdict(records[t["name"]], cfg) for t in tasks]
    x, items = _read_accepted(items, template.n_vertices)
    _check_coverage(items, cfg, template.n_vertices)
    model, model_path, model_info, metrics = _model_step(x, items, cfg, template)
    report = _report(cfg, items, model_info, metrics, start)
    report_path = _write_report(cfg, report)
    if model is None:
        n = 0 if x is None else int(x.shape[0])
        why = model_info.get("error") or (
            f"{n} scan(s) registered and passed QC, at least 2 are needed for a model"
        )
        raise DegenerateInputError(
            f"build_from_scans: {why}; see {report_path} for each scan's error"
        )
    return BuildResult(model, model_path, report, report_path, items)


def _check_coverage(items: list[dict[str, Any]], cfg: BuildConfig, n_vertices: int) -> None:
    """Without a fill, a vertex that few scans support was pulled onto scans that do not hold it.

    Refuse the model rather than build one from folded heads.
    """
    from torchcranio.errors import CoverageError
    from torchcranio.pipeline.jobs import observed_mask

    options = cfg.registration["options"]
    if options.get("fill", "template") is not None:
        return
    masks = [
        observed_mask(r["observed"], n_vertices)
        for r in items
        if r["status"] in ("done", "resumed") and r.get("observed") is not None
    ]
    if not masks:
        return
    share = torch.stack(masks).double().mean(0)
    least = cfg.qc.get("min_vertex_support", 0.5)
    low = share < least
    if bool(low.any()):
        raise CoverageError(
            f"build_from_scans: {int(low.sum())} of {n_vertices} template vertices are supported "
            f"by fewer than {least:g} of the {len(masks)} accepted scans (least "
            f"{float(share.min()):.2f}) with registration.options.fill: null, so the model "
            "would learn them from vertices pulled onto scans that do not hold them; choose a "
            "fill (registration.options.fill: template or model), restrict the template "
            "(template.regions) or lower qc.min_vertex_support"
        )


def _prepare_output(output: Path, model_file: str) -> None:
    """Create the output folders, prove they take files, and remove what a killed run left."""
    folders = (output, output / REGISTERED_FOLDER)
    try:
        for folder in folders:
            folder.mkdir(parents=True, exist_ok=True)
            probe = folder / f".write-test.{os.getpid()}.tmp"
            probe.write_bytes(b"")
            probe.unlink()
    except OSError as exc:
        raise OutputError(
            f"config.output: cannot write to {exc.filename or output} ({exc.strerror or exc})"
        ) from exc
    # The output folder may hold other files: only the job's own temporaries go there.
    names = (Path(REPORT_JSON).stem, Path(REPORT_MD).stem, Path(model_file).stem, "write-test")
    remove_stale_temporaries(output, names=names)
    remove_stale_temporaries(output / REGISTERED_FOLDER)


def _resume(
    tasks: list[dict[str, Any]], cfg: BuildConfig, n_vertices: int
) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """Records of the items already settled, and the tasks left to run.

    Settled items are invalid input and verified earlier results; a stored result that fails
    verification is run again, with a note.
    """
    records: dict[str, dict[str, Any]] = {}
    pending = []
    for task in tasks:
        done, note = _finished(task, n_vertices) if cfg.resume else (None, "")
        if "invalid" in task:
            records[task["name"]] = failed_record(task, task.pop("invalid"))
        elif done is not None:
            records[task["name"]] = done
        else:
            if note:
                task["note"] = note
            pending.append(task)
    return records, pending


def _run(
    pending: list[dict[str, Any]],
    cfg: BuildConfig,
    client: Any,
    records: dict[str, dict[str, Any]],
) -> None:
    if not pending:
        return
    notes = {t["name"]: t.pop("note") for t in pending if "note" in t}
    run = EXECUTORS[cfg.execution["executor"]]
    # register_item is looked up here, at call time, so that it can be instrumented.
    gen = run(pending, cfg, client, register_item)
    stream: Any = gen
    if cfg.progress:
        from tqdm.auto import tqdm

        stream = tqdm(gen, total=len(pending), desc="registering", unit="scan")
    try:
        for record in stream:
            if record["name"] in notes:
                record = {**record, "note": notes[record["name"]]}
            records[record["name"]] = record
    finally:
        gen.close()  # an interrupted run cancels what is pending and stops its workers


def _cancelled(task: Mapping[str, Any]) -> dict[str, Any]:
    record = failed_record(dict(task), JobCancelled(2))
    return {**record, "status": "cancelled", "error": "cancelled: the job was interrupted"}


def _read_accepted(
    items: list[dict[str, Any]], n_vertices: int
) -> tuple[torch.Tensor | None, list[dict[str, Any]]]:
    """The vertex sets of the accepted items, read back and verified.

    An item whose file fails (damaged, wrong size, NaN) fails alone, named in the report.
    """
    rows: list[torch.Tensor] = []
    out = []
    for r in items:
        if r["status"] in ("done", "resumed"):
            try:
                rows.append(read_registered(r["file"], n_vertices)[0])
            except FileFormatError as exc:
                r = {**r, "status": "failed", "error": f"{type(exc).__name__}: {exc}"}
        out.append(r)
    return (torch.stack(rows) if rows else None), out


def _model_step(
    x: torch.Tensor | None, items: list[dict[str, Any]], cfg: BuildConfig, template: Any
) -> tuple[Any, Path | None, dict[str, Any], dict[str, Any] | None]:
    """Build, save and measure the model; a model that cannot be built is reported, not lost."""
    if x is None or x.shape[0] < 2:
        return None, None, {"file": None}, None
    from torchcranio.building.build import build_model

    accepted = [r for r in items if r["status"] in ("done", "resumed")]
    landmarks = {n: int(i) for n, i in template.landmarks.items() if isinstance(i, int)}
    try:
        model = build_model(
            x,
            triangles=template.triangles,
            weighted=cfg.model["weighted"],
            scale=cfg.model["scale"],
            n_components=cfg.model["n_components"],
            landmarks=landmarks or None,
            metadata={
                "pipeline": "torchcranio.pipeline.build_from_scans",
                "registration": cfg.registration["method"],
                "scans": [r["name"] for r in accepted],
            },
            dtype=torch.float64,
        )
        texture_metrics = None
        if cfg.texture["mode"]:
            from torchcranio.pipeline.texture import texture_model

            model, texture_metrics = texture_model(
                cfg.texture, template, accepted, model, cfg.model["n_components"], cfg.metrics
            )
    except TorchcranioError as exc:
        return None, None, {"file": None, "error": f"{type(exc).__name__}: {exc}"}, None
    model_path = cfg.output / cfg.model["file"]
    _save_model(model, model_path)
    shape_model = model.shape if cfg.texture["mode"] else model
    model_info = {
        "file": str(model_path),
        "n_components": shape_model.n_components,
        "n_vertices": shape_model.n_vertices,
        "n_scans": int(x.shape[0]),
        "weighted": cfg.model["weighted"],
        "scale": cfg.model["scale"],
    }
    if cfg.texture["mode"]:
        model_info["texture"] = {
            "mode": cfg.texture["mode"],
            "n_components": model.texture.n_components,
            "size": cfg.texture["size"] if cfg.texture["mode"] == "uv" else None,
        }
    metrics = None
    model_info["fingerprint"] = _model_fingerprint(x, cfg)
    if cfg.metrics["enabled"]:
        # A rerun over the same registered scans and settings reuses the stored metrics.
        metrics = _stored_metrics(cfg, model_info["fingerprint"])
        try:
            if metrics is None:
                metrics = _metrics(shape_model, x, cfg, template.triangles)
                if texture_metrics is not None:
                    metrics["texture"] = texture_metrics
        except TorchcranioError as exc:  # the model is saved; the report says what failed
            metrics = {"error": f"{type(exc).__name__}: {exc}"}
    if cfg.submodels:
        from torchcranio.pipeline.submodels import build_submodel_outputs

        model_info["submodels"] = build_submodel_outputs(
            cfg, x, [r["name"] for r in accepted], template
        )
    return model, model_path, model_info, metrics


def _model_fingerprint(x: torch.Tensor, cfg: BuildConfig) -> str:
    """A hash of what the model and its metrics depend on.

    The training vertex sets and the model, metrics, texture and sub-model settings.
    """
    h = hashlib.sha256(x.detach().to(torch.float64).contiguous().numpy().tobytes())
    settings = {k: getattr(cfg, k, None) for k in ("model", "metrics", "texture", "submodels")}
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()


def _stored_metrics(cfg: BuildConfig, fp: str) -> dict[str, Any] | None:
    """The metrics of the previous report in the output folder when its model fingerprint is ``fp``.

    None when there is none, it differs, or the report cannot be read.
    """
    try:
        old = json.loads((cfg.output / REPORT_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    metrics = old.get("metrics") if isinstance(old, dict) else None
    model = old.get("model") if isinstance(old, dict) else None
    if not isinstance(model, dict) or model.get("fingerprint") != fp:
        return None
    if not isinstance(metrics, dict) or "error" in metrics or not metrics.get("compactness"):
        return None
    return {**metrics, "reused": True}


def _save_model(model: Any, path: Path) -> None:
    from torchcranio.io.model_files import save

    try:
        with atomic_write(path) as tmp:
            save(model, tmp)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the model ({exc.strerror or exc})") from exc


def _report(
    cfg: BuildConfig,
    items: list[dict[str, Any]],
    model_info: dict[str, Any],
    metrics: dict[str, Any] | None,
    start: float,
) -> dict[str, Any]:
    kinds = ("done", "resumed", "failed", "rejected", "cancelled")
    counts = {k: sum(r["status"] == k for r in items) for k in kinds}
    model_info = dict(model_info)
    submodels = model_info.pop("submodels", None)
    report = {
        "summary": {"n_scans": len(items), **counts, "seconds": time.perf_counter() - start},
        "config": cfg.summary(),
        "model": model_info,
        "metrics": metrics,
        "items": items,
    }
    if submodels is not None:
        report["submodels"] = submodels
    return report


def _write_report(cfg: BuildConfig, report: dict[str, Any]) -> Path:
    report_path = cfg.output / REPORT_JSON
    try:
        _write_text(report_path, json.dumps(report, indent=1, default=str))
        _write_text(cfg.output / REPORT_MD, _markdown(report))
    except OSError as exc:
        raise OutputError(
            f"{report_path}: cannot write the report ({exc.strerror or exc})"
        ) from exc
    return report_path
