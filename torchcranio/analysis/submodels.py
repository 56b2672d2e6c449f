"""Demographic and regional sub-models and their comparison (thesis §4.7, Figs 4.18, 4.21–4.23).

A sub-model is a model built from a subset of the training shapes (``"sex == 'M'"``,
``"age < 15"``, :mod:`torchcranio.analysis.subsets`), from a region of the template (cranium only,
face only), or both (the thesis' LYHM (<15, cranium) of §4.8.2). A spec is either an expression
string, or a mapping with ``where`` (an expression, optional) and ``region`` (one template region
name or a list of them, optional). A region sub-model is built from scratch on the region's
vertices (its own Procrustes alignment and PCA), not cut out of the whole-head model.
:func:`submodel_metrics` gives compactness, generalisation and specificity for each, and
:func:`plot_submodel_metrics` draws them side by side.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_indices
from torchcranio.analysis.subsets import MetadataTable, parse_expression
from torchcranio.errors import DegenerateInputError, ParameterError, TorchcranioError

__all__ = [
    "SubModelSpec",
    "SubModel",
    "parse_submodel_specs",
    "build_submodel",
    "build_submodels",
    "submodel_metrics",
    "plot_submodel_metrics",
]


@dataclass(frozen=True)
class SubModelSpec:
    """What one sub-model is built from.

    Attributes:
        name: the sub-model's name (a plain file name).
        where: subset expression over the metadata columns, or None (every shape).
        region: template region names whose union is modelled, or None (whole head).
    """

    name: str
    where: str | None = None
    region: tuple[str, ...] | None = None


@dataclass
class SubModel:
    """A built (or failed) sub-model.

    Attributes:
        spec: its :class:`SubModelSpec`.
        members: (S_sub,) indices of the training shapes it was built from.
        vertex_ids: (N_sub,) template vertices it models (all when the spec has no region).
        model: the LinearModel, or None when it could not be built.
        error: why it could not be built ("Type: message"), else None.
        metrics: compactness / generalisation_mm / specificity_mm curves, once computed.
    """

    spec: SubModelSpec
    members: np.ndarray
    vertex_ids: torch.Tensor
    model: Any = None
    error: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)


def parse_submodel_specs(
    specs: Mapping[str, Any], columns: Sequence[str] | None = None
) -> list[SubModelSpec]:
    """Check a ``submodels:`` mapping (name → expression, or → {where, region}).

    Expressions are parsed (and, with ``columns``, their names checked) now, so a bad one fails
    before any work starts. Raises ParameterError / ExpressionError naming the entry.
    """
    if not isinstance(specs, Mapping):
        raise ParameterError(
            f"submodels: expected a mapping name → spec, got {type(specs).__name__}"
        )
    out = []
    for name, spec in specs.items():
        where = f"submodels.{name}"
        if not isinstance(name, str) or not name or any(c in name for c in '/\\:*?"<>|'):
            raise ParameterError(f"submodels: names must be plain file names, got {name!r}")
        if isinstance(spec, str):
            expr, region = spec, None
        elif isinstance(spec, Mapping):
            extra = sorted(set(spec) - {"where", "region"})
            if extra:
                raise ParameterError(f"{where}: unknown key(s) {extra}; known: where, region")
            expr, region = spec.get("where"), spec.get("region")
            if expr is None and region is None:
                raise ParameterError(f"{where}: give a 'where' expression, a 'region' or both")
        else:
            raise ParameterError(
                f"{where}: expected an expression string or a {{where, region}} mapping, got "
                f"{type(spec).__name__}"
            )
        if expr is not None:
            parse_expression(expr, columns)
        if region is not None:
            region = (region,) if isinstance(region, str) else tuple(region)
            if not region or not all(isinstance(r, str) for r in region):
                raise ParameterError(f"{where}.region: expected region name(s), got {region!r}")
        out.append(SubModelSpec(str(name), expr, region))
    return out


def _region_ids(
    spec: SubModelSpec, regions: Mapping[str, Any] | None, n_vertices: int
) -> torch.Tensor:
    if spec.region is None:
        return torch.arange(n_vertices)
    if not regions:
        raise ParameterError(
            f"submodels.{spec.name}.region: the template has no regions to choose from"
        )
    missing = [r for r in spec.region if r not in regions]
    if missing:
        raise ParameterError(
            f"submodels.{spec.name}.region: unknown region(s) {missing}; the template has "
            f"{sorted(regions)}"
        )
    ids = [check_indices(regions[r], n_vertices, f"regions[{r!r}]") for r in spec.region]
    return torch.cat(ids).unique()


def _restrict_topology(
    vertex_ids: torch.Tensor, n_vertices: int, triangles: Any, landmarks: Mapping[str, int] | None
) -> tuple[torch.Tensor | None, dict[str, int]]:
    new_index = torch.full((n_vertices,), -1, dtype=torch.long)
    new_index[vertex_ids] = torch.arange(vertex_ids.numel())
    tri = None
    if triangles is not None:
        mapped = new_index[as_tensor(triangles, "triangles").long()]
        tri = mapped[(mapped >= 0).all(1)]
    marks = {
        k: int(new_index[int(i)])
        for k, i in dict(landmarks or {}).items()
        if isinstance(i, (int, np.integer)) and int(new_index[int(i)]) >= 0
    }
    return tri, marks


def build_submodel(
    vertices: Any,
    spec: SubModelSpec,
    *,
    metadata: MetadataTable | None = None,
    regions: Mapping[str, Any] | None = None,
    triangles: Any = None,
    landmarks: Mapping[str, int] | None = None,
    weighted: bool = False,
    scale: bool = False,
    n_components: int | None = None,
    dtype: torch.dtype | None = None,
) -> SubModel:
    """Build one sub-model (raises when it cannot be built).

    Args:
        vertices: (S, N, 3) training shapes in correspondence, millimetres.
        spec: the :class:`SubModelSpec`.
        metadata: a table whose rows are the S shapes, in order (needed for ``where``).
        regions: template region name → vertex indices (needed for ``region``).
        triangles: the template's triangles; restricted to the region.
        landmarks: the template's landmarks; restricted to the region.
        weighted: as for :func:`torchcranio.build_model`.
        scale: as for :func:`torchcranio.build_model`.
        n_components: as for :func:`torchcranio.build_model`.
        dtype: as for :func:`torchcranio.build_model`.

    Returns:
        :class:`SubModel` with its model; the model's metadata records the spec and members.
    """
    from torchcranio.building.build import build_model

    x = as_tensor(vertices, "vertices")
    s, n = x.shape[0], x.shape[1]
    members = np.arange(s)
    if spec.where is not None:
        if metadata is None:
            raise ParameterError(f"submodels.{spec.name}: 'where' needs a metadata table")
        if len(metadata) != s:
            raise ParameterError(
                f"metadata: expected {s} rows (one per shape), got {len(metadata)}"
            )
        members = np.flatnonzero(metadata.select(spec.where))
    ids = _region_ids(spec, regions, n)
    if members.size < 2:
        raise DegenerateInputError(
            f"submodels.{spec.name}: {members.size} shape(s) match {spec.where!r}; a model "
            "needs at least 2"
        )
    tri, marks = _restrict_topology(ids, n, triangles, landmarks)
    if weighted and (tri is None or tri.numel() == 0):
        raise ParameterError(f"submodels.{spec.name}: weighted needs triangles on the region")
    sub = x[torch.as_tensor(members)][:, ids]
    model = build_model(
        sub,
        triangles=tri,
        weighted=weighted,
        scale=scale,
        n_components=n_components,
        landmarks=marks or None,
        metadata={
            "submodel": spec.name,
            "where": spec.where,
            "region": None if spec.region is None else list(spec.region),
            "n_members": int(members.size),
        },
        dtype=dtype,
    )
    return SubModel(spec, members, ids, model)


def build_submodels(
    vertices: Any, specs: Sequence[SubModelSpec] | Mapping[str, Any], **kwargs: Any
) -> dict[str, SubModel]:
    """Build every sub-model; one that cannot be built is returned with its ``error`` instead.

    Args:
        vertices: (S, N, 3) training shapes in correspondence, millimetres.
        specs: a list of :class:`SubModelSpec` or a ``submodels:`` mapping.
        **kwargs: those of :func:`build_submodel`.

    Returns:
        Name → :class:`SubModel`.
    """
    if isinstance(specs, Mapping):
        meta = kwargs.get("metadata")
        specs = parse_submodel_specs(specs, None if meta is None else list(meta.columns))
    out: dict[str, SubModel] = {}
    for spec in specs:
        try:
            out[spec.name] = build_submodel(vertices, spec, **kwargs)
        except TorchcranioError as exc:
            empty = np.zeros(0, dtype=np.int64)
            out[spec.name] = SubModel(
                spec, empty, torch.zeros(0, dtype=torch.long), error=f"{type(exc).__name__}: {exc}"
            )
    return out


def submodel_metrics(
    sub: SubModel,
    vertices: Any,
    *,
    max_components: int | None = None,
    n_samples: int = 200,
    seed: int = 0,
) -> dict[str, Any]:
    """Compactness, leave-one-out generalisation and specificity of one sub-model (§4.7.2).

    Args:
        sub: a built :class:`SubModel`.
        vertices: (S, N, 3) the training shapes it was built from (all S; its members and
            region are taken here).
        max_components: cap on the number of components of the curves.
        n_samples: samples for the specificity.
        seed: random seed of the specificity samples.

    Returns:
        ``{"compactness", "generalisation_mm", "specificity_mm"}`` lists (generalisation is None
        with fewer than 3 members); also stored on ``sub.metrics``.
    """
    from torchcranio.geometry.gpa import generalized_procrustes
    from torchcranio.metrics import model as qm

    if sub.model is None:
        raise ParameterError(f"sub: {sub.spec.name} was not built ({sub.error})")
    model = sub.model
    x = as_tensor(vertices, "vertices")[torch.as_tensor(sub.members)][:, sub.vertex_ids]
    x = x.to(model.dtype)
    s = x.shape[0]
    weighted = model.weights is not None
    scale = bool(model.metadata.get("scale", False))
    out: dict[str, Any] = {"compactness": qm.compactness(model).tolist()}
    cap = max_components or model.n_components
    if s >= 3:
        k = min(s - 2, cap)
        out["generalisation_mm"] = qm.generalisation(
            x, max_components=k, triangles=model.triangles, weighted=weighted, scale=scale
        ).tolist()
    else:
        out["generalisation_mm"] = None
    from torchcranio.building.build import vertex_mass

    mass = vertex_mass(x.mean(0), model.triangles) if weighted else None
    aligned = generalized_procrustes(x, scale=scale, weights=mass).aligned.to(model.dtype)
    g = torch.Generator().manual_seed(int(seed))
    out["specificity_mm"] = qm.specificity(
        model,
        aligned,
        n_samples=n_samples,
        max_components=min(cap, model.n_components),
        generator=g,
    ).tolist()
    sub.metrics = out
    return out


def plot_submodel_metrics(
    metrics: Mapping[str, Mapping[str, Any]],
    path: Any = None,
    *,
    max_components: int | None = None,
    title: str | None = None,
) -> Any:
    """Compactness, generalisation and specificity of several sub-models on three panels.

    Args:
        metrics: name → ``{"compactness", "generalisation_mm", "specificity_mm"}`` curves
            (lists; a missing or None curve is left out of its panel).
        path: write the figure there (PNG by suffix).
        max_components: draw at most this many components.
        title: figure title.

    Returns:
        The matplotlib Figure (made without pyplot).
    """
    from matplotlib.figure import Figure

    if not metrics:
        raise ParameterError("metrics: expected at least one sub-model's curves")
    panels = [
        ("compactness", "compactness", "cumulative variance (higher is better)"),
        ("generalisation_mm", "generalisation", "mean error, mm (lower is better)"),
        ("specificity_mm", "specificity", "mean distance, mm (lower is better)"),
    ]
    fig = Figure(figsize=(12.6, 3.6))
    axes = fig.subplots(1, 3)
    for ax, (key, name, ylabel) in zip(axes, panels):
        for label, curves in metrics.items():
            values = curves.get(key)
            if values is None:
                continue
            v = np.asarray(values, float)[: max_components or None]
            ax.plot(np.arange(1, v.size + 1), v, label=label, lw=1.4)
        ax.set_title(name)
        ax.set_xlabel("number of components")
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    if path is not None:
        fig.savefig(str(path), dpi=90)
    return fig
