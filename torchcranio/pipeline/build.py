"""The model-building job: scans with landmarks → registered template → GPA → (W)PCA → model file
and a quality report (thesis §4.2-§4.4 and §4.7.3, the LYHM pipeline end to end).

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

import json
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio.errors import (
    DegenerateInputError,
    DependencyError,
    FileFormatError,
    ParameterError,
    TorchcranioError,
)
from torchcranio.pipeline.config import BuildConfig, load_config
from torchcranio.pipeline.jobs import (
    REGISTERED_FOLDER,
    fingerprint,
    load_template,
    read_registered,
    register_item,
    registered_path,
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
        return sum(r["status"] == "failed" for r in self.items)


def _plain_landmarks(lms: Any) -> Any:
    """In-memory landmarks as JSON-like values (positions as lists, indices as ints)."""
    if lms is None or isinstance(lms, (str, Path)):
        return None if lms is None else str(lms)
    out: dict[str, Any] = {}
    for name, value in dict(lms).items():
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            out[str(name)] = int(value)
        else:
            t = torch.as_tensor(value)
            out[str(name)] = int(t) if t.dim() == 0 else [float(c) for c in t.reshape(-1)]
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
        if isinstance(mesh, Path):
            mesh_src: Any = str(mesh)
        else:
            from torchcranio.structures import as_mesh

            try:
                m = as_mesh(mesh, f"scans[{name!r}]", dtype=torch.float64)
                mesh_src = {"vertices": m.vertices.numpy(), "triangles": m.triangles.numpy()}
                if cfg.texture["mode"]:
                    from torchcranio.pipeline.texture import scan_colour_payload

                    colour = scan_colour_payload(m)
                if lms is None and getattr(mesh, "landmarks", None):
                    lms = mesh.landmarks
                lms = _plain_landmarks(lms)
            except TorchcranioError as exc:  # a bad in-memory mesh fails its item only
                mesh_src, lms, invalid = None, None, exc
        task = {
            "name": name,
            "mesh": mesh_src,
            "landmarks": _plain_landmarks(lms),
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


def _finished(task: Mapping[str, Any]) -> dict[str, Any] | None:
    """The stored record of an item finished by an earlier run with the same fingerprint."""
    path = registered_path(task["output"], task["name"])
    if not path.is_file():
        return None
    try:
        _, record = read_registered(path)
    except FileFormatError:
        return None  # unreadable: compute it again
    if record.get("fingerprint") != task["fingerprint"] or record.get("status") != "done":
        return None
    return {**record, "status": "resumed", "file": str(path)}


def _failed(task: Mapping[str, Any], exc: BaseException) -> dict[str, Any]:
    return {
        "name": task["name"],
        "status": "failed",
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": None,
        "qc": {},
        "timings": {},
        "file": None,
        "seconds": 0.0,
        "fingerprint": task["fingerprint"],
    }


def _run_serial(tasks: list[dict[str, Any]], _: BuildConfig, __: Any) -> Iterator[dict[str, Any]]:
    for task in tasks:
        yield register_item(task)


def _run_processes(
    tasks: list[dict[str, Any]], cfg: BuildConfig, _: Any
) -> Iterator[dict[str, Any]]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn: a forked child would inherit the parent's torch thread pools in an unknown state.
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(cfg.execution["workers"], mp_context=ctx) as pool:
        futures = {pool.submit(register_item, t): t for t in tasks}
        for fut in as_completed(futures):
            try:
                yield fut.result()
            except Exception as exc:  # a worker that died (memory, signal) fails its item only
                yield _failed(futures[fut], exc)


def _run_dask(
    tasks: list[dict[str, Any]], cfg: BuildConfig, client: Any
) -> Iterator[dict[str, Any]]:
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise DependencyError(
            "execution.executor='dask' needs dask.distributed: pip install 'torchcranio[cluster]'"
        ) from exc
    own: list[Any] = []
    if client is None:
        if cfg.execution["address"] is not None:
            client = Client(cfg.execution["address"])
        else:
            cluster = LocalCluster(
                n_workers=cfg.execution["workers"],
                threads_per_worker=1,
                processes=cfg.execution["dask_processes"],
                dashboard_address=None,
            )
            own.append(cluster)
            client = Client(cluster)
        own.insert(0, client)
    try:
        futures = {
            client.submit(register_item, t, key=f"register-{t['name']}-{t['fingerprint']}"): t
            for t in tasks
        }
        for fut in as_completed(list(futures)):
            try:
                yield fut.result()
            except Exception as exc:
                yield _failed(futures[fut], exc)
    finally:
        for obj in own:
            obj.close()


_EXECUTORS: dict[str, Callable[..., Iterator[dict[str, Any]]]] = {
    "serial": _run_serial,
    "processes": _run_processes,
    "dask": _run_dask,
}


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
    if reasons:
        record = {**record, "status": "rejected", "error": "QC: " + "; ".join(reasons)}
    return record


def _curve(values: torch.Tensor) -> list[float]:
    return [float(v) for v in values]


def _metrics(model: Any, x: torch.Tensor, cfg: BuildConfig, tri: torch.Tensor) -> dict[str, Any]:
    from torchcranio.building.build import vertex_mass
    from torchcranio.building.gpa import generalized_procrustes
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
        "| scan | status | NPE mean (mm) | landmark error (mm) | s | note |",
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
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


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
        >>> res.model.n_components, res.report["summary"]["failed"]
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
    (cfg.output / REGISTERED_FOLDER).mkdir(parents=True, exist_ok=True)
    template = load_template(
        {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.template.items()}
    )
    tasks = _tasks(cfg)

    records: dict[str, dict[str, Any]] = {}
    pending = []
    for task in tasks:
        done = _finished(task) if cfg.resume else None
        if "invalid" in task:
            records[task["name"]] = _failed(task, task.pop("invalid"))
        elif done is not None:
            records[task["name"]] = done
        else:
            pending.append(task)

    run = _EXECUTORS[cfg.execution["executor"]]
    stream = run(pending, cfg, client) if pending else iter(())
    if cfg.progress and pending:
        from tqdm.auto import tqdm

        stream = tqdm(stream, total=len(pending), desc="registering", unit="scan")
    for record in stream:
        records[record["name"]] = record

    items = [_qc_verdict(records[t["name"]], cfg) for t in tasks]
    accepted = [r for r in items if r["status"] in ("done", "resumed")]

    model = None
    model_path = None
    metrics: dict[str, Any] | None = None
    submodels: dict[str, Any] | None = None
    model_info: dict[str, Any] = {"file": None}
    # The model is built from the files, so a resumed run and a fresh one use identical data.
    x = torch.stack([read_registered(r["file"])[0] for r in accepted]) if accepted else None
    if x is not None and x.shape[0] >= 2:
        from torchcranio.building.build import build_model
        from torchcranio.io.model_files import save

        landmarks = {n: int(i) for n, i in template.landmarks.items() if isinstance(i, int)}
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
        model_path = cfg.output / cfg.model["file"]
        tmp = model_path.with_name(f".{model_path.stem}.{os.getpid()}.tmp.safetensors")
        save(model, tmp)
        os.replace(tmp, model_path)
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
        if cfg.metrics["enabled"]:
            try:
                metrics = _metrics(shape_model, x, cfg, template.triangles)
                if texture_metrics is not None:
                    metrics["texture"] = texture_metrics
            except TorchcranioError as exc:  # the model is saved; the report says what failed
                metrics = {"error": f"{type(exc).__name__}: {exc}"}
        if cfg.submodels:
            from torchcranio.pipeline.submodels import build_submodel_outputs

            submodels = build_submodel_outputs(cfg, x, [r["name"] for r in accepted], template)

    counts = {
        k: sum(r["status"] == k for r in items) for k in ("done", "resumed", "failed", "rejected")
    }
    report = {
        "summary": {"n_scans": len(items), **counts, "seconds": time.perf_counter() - start},
        "config": cfg.summary(),
        "model": model_info,
        "metrics": metrics,
        "items": items,
    }
    if submodels is not None:
        report["submodels"] = submodels
    report_path = cfg.output / REPORT_JSON
    _write_text(report_path, json.dumps(report, indent=1, default=str))
    _write_text(cfg.output / REPORT_MD, _markdown(report))
    if model is None:
        n = 0 if x is None else int(x.shape[0])
        raise DegenerateInputError(
            f"build_from_scans: {n} scan(s) registered and passed QC, at least 2 are needed for a "
            f"model; see {report_path} for each scan's error"
        )
    return BuildResult(model, model_path, report, report_path, items)
