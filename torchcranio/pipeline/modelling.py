"""The model step of the model-building job: build, save and measure the model, or reuse it.

After registration the accepted vertex sets are aligned and reduced (:func:`torchcranio.
build_model`: GPA, then weighted PCA, thesis §4.4), the model is saved natively and measured
(compactness, generalisation, specificity: :mod:`torchcranio.metrics`, thesis §4.7.3).

A rerun over the same registered scans and settings does none of that again. The report of the
previous run (``report.json``) records the model's fingerprint (:func:`model_fingerprint`: the
training vertex sets, the scan names, the template, the settings and the source of the code
that builds models) and the SHA-256 of the model file; when both match, the model is read back
from its file (it is the file a full run writes, byte for byte) and the stored metrics are
reused. ``resume: false`` builds and measures everything again.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from torchcranio._files import atomic_write
from torchcranio.errors import OutputError, TorchcranioError
from torchcranio.pipeline.config import BuildConfig
from torchcranio.pipeline.report import REPORT_JSON
from torchcranio.pipeline.template_cache import source_digest

__all__ = ["model_fingerprint", "model_step", "previous_report", "save_model"]

# The code a model file and its metrics are made by (an edit there builds the model again).
_SOURCES = (
    "building",
    "geometry",
    "io",
    "metrics",
    "models",
    "pipeline/modelling.py",
    "pipeline/texture.py",
)


def model_fingerprint(
    x: torch.Tensor, names: list[str], cfg: BuildConfig, template_key: str
) -> str:
    """A hash of what the model and its metrics depend on.

    Args:
        x: (S, V, 3) training vertex sets.
        names: the S scan names (the model's metadata lists them).
        cfg: the checked configuration (its model, metrics, texture, sub-model and registration
            sections count).
        template_key: :func:`~torchcranio.pipeline.template_cache.template_key` of the template
            (its triangles weight the PCA). The source of the code that builds, saves and
            measures models counts too.

    Returns:
        A hex SHA-256 digest.
    """
    h = hashlib.sha256(x.detach().to(torch.float64).contiguous().numpy().tobytes())
    settings = {k: getattr(cfg, k, None) for k in ("model", "metrics", "texture", "submodels")}
    settings.update(
        method=cfg.registration["method"],
        names=list(names),
        template=template_key,
        code=source_digest(_SOURCES),
    )
    h.update(json.dumps(settings, sort_keys=True, default=str).encode())
    return h.hexdigest()


def previous_report(cfg: BuildConfig) -> dict[str, Any] | None:
    """The report an earlier run left in the output folder (None: none, or unreadable)."""
    try:
        old = json.loads((cfg.output / REPORT_JSON).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return old if isinstance(old, dict) else None


def _file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _reused_model(previous: dict[str, Any] | None, fp: str, path: Path) -> tuple[Any, str]:
    """The model file of the previous run when it was built from the same inputs and is intact.

    Returns ``(model, its file's SHA-256)``, or ``(None, "")``.
    """
    info = (previous or {}).get("model")
    if not isinstance(info, dict) or info.get("fingerprint") != fp or not info.get("sha256"):
        return None, ""
    try:
        if _file_sha256(path) != info["sha256"]:
            return None, ""  # replaced or edited since: built again
        from torchcranio.io.model_files import load

        return load(path), info["sha256"]
    except (OSError, TorchcranioError):
        return None, ""


def _stored_metrics(previous: dict[str, Any] | None, fp: str) -> dict[str, Any] | None:
    """The previous report's metrics when its model fingerprint is ``fp`` and they are whole."""
    model = (previous or {}).get("model")
    metrics = (previous or {}).get("metrics")
    if not isinstance(model, dict) or model.get("fingerprint") != fp:
        return None
    if not isinstance(metrics, dict) or "error" in metrics or not metrics.get("compactness"):
        return None
    return {**metrics, "reused": True}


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


def _built_model(
    x: torch.Tensor, accepted: list[dict[str, Any]], cfg: BuildConfig, template: Any
) -> tuple[Any, dict[str, Any] | None]:
    """GPA + (weighted) PCA of the accepted scans, and the texture model when configured."""
    from torchcranio.building.build import build_model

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
    if not cfg.texture["mode"]:
        return model, None
    from torchcranio.pipeline.texture import texture_model

    return texture_model(
        cfg.texture, template, accepted, model, cfg.model["n_components"], cfg.metrics
    )


def save_model(model: Any, path: Path) -> None:
    """Write the model natively, atomically; an unwritable file is an OutputError."""
    from torchcranio.io.model_files import save

    try:
        with atomic_write(path) as tmp:
            save(model, tmp)
    except OSError as exc:
        raise OutputError(f"{path}: cannot write the model ({exc.strerror or exc})") from exc


def _model_info(model: Any, x: torch.Tensor, cfg: BuildConfig, path: Path) -> dict[str, Any]:
    shape_model = model.shape if cfg.texture["mode"] else model
    info: dict[str, Any] = {
        "file": str(path),
        "n_components": shape_model.n_components,
        "n_vertices": shape_model.n_vertices,
        "n_scans": int(x.shape[0]),
        "weighted": cfg.model["weighted"],
        "scale": cfg.model["scale"],
    }
    if cfg.texture["mode"]:
        info["texture"] = {
            "mode": cfg.texture["mode"],
            "n_components": model.texture.n_components,
            "size": cfg.texture["size"] if cfg.texture["mode"] == "uv" else None,
        }
    return info


def model_step(
    x: torch.Tensor | None,
    items: list[dict[str, Any]],
    cfg: BuildConfig,
    template: Any,
    template_key: str,
) -> tuple[Any, Path | None, dict[str, Any], dict[str, Any] | None]:
    """Build (or reuse), save and measure the model of the accepted scans.

    Args:
        x: (S, V, 3) vertex sets of the accepted scans, or None.
        items: every scan's record; those with status "done" or "resumed" are the S accepted.
        cfg: the checked configuration.
        template: the template mesh (triangles, landmarks).
        template_key: the template's cache key (part of the model fingerprint).

    Returns:
        ``(model, model path, model info, metrics)``; a model that cannot be built is reported
        in the info's ``error``, not raised (the report names it).
    """
    if x is None or x.shape[0] < 2:
        return None, None, {"file": None}, None
    accepted = [r for r in items if r["status"] in ("done", "resumed")]
    fp = model_fingerprint(x, [r["name"] for r in accepted], cfg, template_key)
    model_path = cfg.output / cfg.model["file"]
    previous = previous_report(cfg) if cfg.resume else None
    # The colour model reads each scan's texture files, which the fingerprint does not cover.
    model, sha = (None, "") if cfg.texture["mode"] else _reused_model(previous, fp, model_path)
    texture_metrics = None
    if model is None:
        try:
            model, texture_metrics = _built_model(x, accepted, cfg, template)
        except TorchcranioError as exc:
            return None, None, {"file": None, "error": f"{type(exc).__name__}: {exc}"}, None
        save_model(model, model_path)
        sha = _file_sha256(model_path)
    model_info = _model_info(model, x, cfg, model_path)
    model_info.update(fingerprint=fp, sha256=sha)
    metrics = None
    if cfg.metrics["enabled"]:
        metrics = _stored_metrics(previous, fp)
        try:
            if metrics is None:
                shape_model = model.shape if cfg.texture["mode"] else model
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
