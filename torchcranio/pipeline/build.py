"""The model-building job: scans with landmarks to a model file and a quality report.

Scans with landmarks → registered template → GPA → (W)PCA → model file and a quality report (thesis
§4.2-§4.4 and §4.7.3, the LYHM pipeline end to end).

Each scan is registered on its own (:func:`torchcranio.pipeline.jobs.register_item`: landmark
similarity, then dense correspondence by :func:`torchcranio.registration.register`) and its
result written to ``<output>/registered/`` at once; a rerun skips the items whose result is there
with the same fingerprint; a scan that fails is recorded in the report and left out. The
registered vertex sets are then aligned by generalised Procrustes and reduced by (weighted) PCA
(:func:`torchcranio.build_model`), the model is saved natively and the report gives
compactness, generalisation and specificity (:mod:`torchcranio.metrics`) and each scan's QC
(:mod:`~torchcranio.pipeline.modelling`, :mod:`~torchcranio.pipeline.report`). A fully resumed
run reads the template, the model file and the metrics back from the output folder
(:mod:`~torchcranio.pipeline.template_cache`).

Items run in a loop by default, or in a process pool, or on a Dask cluster.
"""

from __future__ import annotations

import contextlib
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
    read_registered,
    register_item,
    registered_path,
    remove_stale_temporaries,
)
from torchcranio.pipeline.modelling import model_step
from torchcranio.pipeline.report import REPORT_JSON, REPORT_MD, build_report, report_markdown
from torchcranio.pipeline.template_cache import CACHE_FOLDER, cached_template, template_key

__all__ = ["BuildResult", "build_from_scans"]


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
        ``.ply``) per finished scan, the model file, ``report.json`` and ``report.md``, and
        ``cache/`` (the template). A rerun reuses what is there and still matches its inputs:
        the registered scans, the template, the model file and its metrics
        (:mod:`torchcranio.pipeline.modelling`).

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
    spec = {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.template.items()}
    template = cached_template(spec, cfg.output, reuse=cfg.resume)
    tasks = _tasks(cfg)
    records, pending = _resume(tasks, cfg, template.n_vertices)
    second: dict[str, Any] | None = None
    try:
        with cancel_on_sigterm():
            _run(pending, cfg, client, records)
            items = [_qc_verdict(records[t["name"]], cfg) for t in tasks]
            x, items = _read_accepted(items, template.n_vertices)
            if cfg.registration["passes"] == 2:
                x, items, second = _second_pass(cfg, client, tasks, items, x, template)
    except KeyboardInterrupt:
        # Ctrl-C or SIGTERM: the executor has cancelled what had not started; record what is
        # finished (on disk, resumed by the next run) and what is not, then stop.
        items = [records.get(t["name"]) or _cancelled(t) for t in tasks]
        report = build_report(cfg, items, {"file": None, "error": "interrupted"}, None, start)
        with contextlib.suppress(OutputError):
            _write_report(cfg, report)
        # What the command line tells the user: how much a rerun will resume.
        exc = sys.exc_info()[1]
        exc.saved = sum(r["status"] in ("done", "resumed") for r in items)  # type: ignore[union-attr]
        exc.total = len(items)  # type: ignore[union-attr]
        raise
    _check_coverage(items, cfg, template.n_vertices)
    model, model_path, model_info, metrics = model_step(x, items, cfg, template, template_key(spec))
    report = build_report(cfg, items, model_info, metrics, start)
    if second is not None:
        report["second_pass"] = second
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


def _second_pass(
    cfg: BuildConfig,
    client: Any,
    tasks: list[dict[str, Any]],
    items: list[dict[str, Any]],
    x: torch.Tensor | None,
    template: Any,
) -> tuple[torch.Tensor | None, list[dict[str, Any]], dict[str, Any]]:
    """Register every scan again from a model of the first pass (``registration.passes: 2``).

    Returns the accepted vertex sets and the records of the merged passes
    (:func:`~torchcranio.pipeline.second_pass.merge_passes`), and the report's section.
    """
    from torchcranio.pipeline import second_pass as sp

    n_first = 0 if x is None else int(x.shape[0])
    if n_first < sp.MIN_SCANS:
        why = f"{n_first} scan(s) accepted in the first pass, {sp.MIN_SCANS} needed for its model"
        return x, items, {"run": False, "reason": why}
    names = [r["name"] for r in items if r["status"] in ("done", "resumed")]
    path, digest = sp.first_pass_shapes(x, names, cfg.output / CACHE_FOLDER)
    again = sp.second_pass_tasks(tasks, cfg.output, path, digest)
    folder = cfg.output / sp.SECOND_PASS_FOLDER / REGISTERED_FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(folder)
    records, pending = _resume(again, cfg, template.n_vertices)
    _run(pending, cfg, client, records)
    verdicts = {t["name"]: _qc_verdict(records[t["name"]], cfg) for t in again}
    x2, merged = _read_accepted(sp.merge_passes(items, verdicts), template.n_vertices)
    kept = sum(r.get("first_pass") is None and r["name"] in verdicts for r in merged)
    return (
        x2,
        merged,
        {
            "run": True,
            "shapes": str(path),
            "first_pass_accepted": n_first,
            "first_pass_kept": kept,
        },
    )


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
    folders = (output, output / REGISTERED_FOLDER, output / CACHE_FOLDER)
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
    remove_stale_temporaries(output / CACHE_FOLDER)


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


def _write_report(cfg: BuildConfig, report: dict[str, Any]) -> Path:
    report_path = cfg.output / REPORT_JSON
    try:
        _write_text(report_path, json.dumps(report, indent=1, default=str))
        _write_text(cfg.output / REPORT_MD, report_markdown(report))
    except OSError as exc:
        raise OutputError(
            f"{report_path}: cannot write the report ({exc.strerror or exc})"
        ) from exc
    return report_path
