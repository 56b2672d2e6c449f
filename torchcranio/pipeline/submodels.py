"""Sub-models of the model-building job: the ``metadata:`` table and the ``submodels:`` section.

``metadata: scans.csv`` names a CSV with one row per scan (a ``scan`` column with the scan names,
then ``sex``, ``age`` or any other column). ``submodels:`` maps a name to a subset expression
(``male: "sex == 'M'"``, ``under_15: "age < 15"``, parsed safely, never evaluated as Python) or
to ``{where: EXPR, region: NAME | [NAMES]}`` for a region of the template (``cranium: {region:
cranium}``; thesis §4.7.2 and the LYHM (<15, cranium) of §4.8.2). After the main model, the job
builds each sub-model from the registered scans it selects, saves it as
``submodels/<name>.safetensors``, computes its quality curves and draws them side by side in
``submodels.png`` (Figs 4.21–4.23). A sub-model that cannot be built is reported, and the others
and the main model are kept.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from torchcranio._files import atomic_write
from torchcranio.errors import ParameterError, TorchcranioError

__all__ = ["check_submodel_config", "build_submodel_outputs", "submodels_markdown"]

SUBMODEL_FOLDER = "submodels"
SUBMODEL_PLOT = "submodels.png"


def check_submodel_config(
    metadata: Any, submodels: Any, base: Path | None
) -> tuple[Path | None, list[Any]]:
    """Check the ``metadata`` path and the ``submodels`` section once, at configuration time.

    Returns ``(metadata path or None, [SubModelSpec, ...])``; raises ParameterError /
    ExpressionError / FileFormatError naming the key.
    """
    if metadata is None and submodels is None:
        return None, []  # the analysis layer is not loaded for a build without sub-models
    from torchcranio.analysis.submodels import parse_submodel_specs
    from torchcranio.analysis.subsets import read_metadata

    path = None
    columns = None
    if metadata is not None:
        if not isinstance(metadata, (str, os.PathLike)):
            raise ParameterError(
                f"config.metadata: expected a CSV file path, got {type(metadata).__name__}"
            )
        path = Path(metadata).expanduser()
        if not path.is_absolute() and base is not None:
            path = base / path
        if not path.is_file():
            raise ParameterError(f"config.metadata: no such file {path}")
        columns = list(read_metadata(path).columns)
    if submodels is None:
        return path, []
    specs = parse_submodel_specs(submodels, columns)
    needing = [s.name for s in specs if s.where is not None]
    if needing and path is None:
        raise ParameterError(
            f"config.submodels: {needing} select scans by metadata; give config.metadata "
            "(a CSV with a 'scan' column)"
        )
    return path, specs


def _save(model: Any, path: Path) -> None:
    from torchcranio.io.model_files import save

    with atomic_write(path) as tmp:
        save(model, tmp)


def build_submodel_outputs(
    cfg: Any, x: torch.Tensor, names: list[str], template: Any
) -> dict[str, Any]:
    """Build, save and evaluate every sub-model; returns the report section.

    Args:
        cfg: the checked BuildConfig (its ``metadata``, ``submodels``, ``model``, ``metrics``).
        x: (S, N, 3) the registered scans the main model was built from.
        names: their S names (rows of the metadata table are matched by name).
        template: the template mesh (its triangles, landmarks and regions).
    """
    from torchcranio.analysis.submodels import (
        build_submodels,
        plot_submodel_metrics,
        submodel_metrics,
    )
    from torchcranio.analysis.subsets import read_metadata

    table, missing = None, []
    if cfg.metadata is not None:
        full = read_metadata(cfg.metadata)
        table = full.reindex(names)
        known = set(full.names)
        missing = [n for n in names if n not in known]
    landmarks = {n: int(i) for n, i in template.landmarks.items() if isinstance(i, int)}
    subs = build_submodels(
        x,
        cfg.submodels,
        metadata=table,
        regions=getattr(template, "regions", None) or None,
        triangles=template.triangles,
        landmarks=landmarks,
        weighted=cfg.model["weighted"],
        scale=cfg.model["scale"],
        n_components=cfg.model["n_components"],
        dtype=torch.float64,
    )
    folder = cfg.output / SUBMODEL_FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Any] = {"models": {}, "plot": None, "scans_without_metadata": missing}
    curves: dict[str, Any] = {}
    for name, sub in subs.items():
        rec: dict[str, Any] = {
            "where": sub.spec.where,
            "region": None if sub.spec.region is None else list(sub.spec.region),
            "scans": [names[i] for i in sub.members],
            "error": sub.error,
            "file": None,
        }
        if sub.model is not None:
            path = folder / f"{name}.safetensors"
            _save(sub.model, path)
            rec.update(
                file=str(path),
                n_components=sub.model.n_components,
                n_vertices=sub.model.n_vertices,
            )
            if cfg.metrics["enabled"]:
                try:
                    curves[name] = submodel_metrics(
                        sub,
                        x,
                        max_components=cfg.metrics["max_components"],
                        n_samples=cfg.metrics["n_samples"],
                        seed=cfg.metrics["seed"],
                    )
                    rec["metrics"] = curves[name]
                except TorchcranioError as exc:
                    rec["metrics"] = {"error": f"{type(exc).__name__}: {exc}"}
        out["models"][name] = rec
    if curves:
        plot = cfg.output / SUBMODEL_PLOT
        plot_submodel_metrics(curves, plot, title="sub-models")
        out["plot"] = str(plot)
    return out


def submodels_markdown(section: dict[str, Any]) -> list[str]:
    """Markdown lines of the report's sub-model section."""
    lines = [
        "",
        "## Sub-models",
        "",
        "| sub-model | selection | region | scans | components | note |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in section["models"].items():
        region = "" if r["region"] is None else ", ".join(r["region"])
        note = (r.get("error") or "").replace("|", "/")[:120]
        comps = r.get("n_components", "")
        lines.append(
            f"| {name} | {r['where'] or 'all'} | {region or 'whole head'} | {len(r['scans'])} | "
            f"{comps} | {note} |"
        )
    if section.get("scans_without_metadata"):
        lines += ["", f"Scans without a metadata row: {section['scans_without_metadata']}"]
    if section.get("plot"):
        lines += ["", f"![sub-model comparison]({Path(section['plot']).name})"]
    return lines
