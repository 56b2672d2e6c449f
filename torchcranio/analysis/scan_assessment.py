"""Assess raw scans against a model: register, project, distances, JSON and pictures.

What ``torchcranio assess MODEL SCAN [SCAN2]`` runs (thesis §4.8.2 end to end): each scan is
registered to the model's mean (:func:`~torchcranio.analysis.assessment.register_to_model`),
aligned and projected; its Mahalanobis distance over the leading components comes with the
χ percentile and per-component z-scores; a second scan is read as the same patient after an
intervention. Written: ``assessment.json``, the PC1–PC2 plot ``pc12.png`` and a deviation map
per scan (``deviation_<label>.png``, normal displacement from the mean in per-vertex SDs).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio.analysis.assessment import Assessment, assess, register_to_model
from torchcranio.analysis.distance import DEFAULT_COMPONENTS, as_linear_model
from torchcranio.errors import ModelError, ParameterError

__all__ = ["ScanAssessment", "assess_scans"]


@dataclass
class ScanAssessment:
    """What :func:`assess_scans` found and wrote.

    Attributes:
        assessment: the :class:`Assessment` (pre = the first scan, post = the second if given).
        registration: per scan, the registration's QC numbers.
        files: name → path of every file written.
        seconds: stage → seconds.
    """

    assessment: Assessment
    registration: list[dict[str, float]]
    files: dict[str, Path] = field(default_factory=dict)
    seconds: dict[str, float] = field(default_factory=dict)

    def describe(self) -> str:
        """The distances as text (one line per scan, and the change when there are two)."""
        return self.assessment.describe()


def _read(scan: Any, landmarks: Any) -> tuple[Any, Mapping[str, Any] | None]:
    from torchcranio.io import load_landmarks, load_mesh

    mesh = load_mesh(scan, dtype=torch.float64) if isinstance(scan, (str, os.PathLike)) else scan
    if isinstance(landmarks, (str, os.PathLike)):
        landmarks = load_landmarks(landmarks)
    if landmarks is not None:
        landmarks = {
            k: (mesh.vertices[int(v)] if isinstance(v, (int, np.integer)) else v)
            for k, v in dict(landmarks).items()
        }
    return mesh, landmarks


def _deviation_picture(model: Any, vertices: torch.Tensor, path: Path, views: Sequence[Any]):
    from torchcranio.analysis.deviation import render_deviation
    from torchcranio.rendering import image_grid, save_png

    panels = [
        render_deviation(model, vertices, view=v, size=260, colorbar=i == len(views) - 1)
        for i, v in enumerate(views)
    ]
    h = max(p.shape[0] for p in panels)
    width = sum(p.shape[1] for p in panels)
    row = np.full((h, width, 3), 255, np.uint8)
    x = 0
    for p in panels:
        row[: p.shape[0], x : x + p.shape[1]] = p
        x += p.shape[1]
    save_png(image_grid([[row]]), str(path))


def _write_record(
    folder: Path, result: ScanAssessment, source: str | None, lin: Any, labels, scans
) -> Path:
    """``assessment.json``: the model, each scan's registration QC, the distances, the files."""
    record = {
        "model": {"file": source, "n_components": lin.n_components, "n_vertices": lin.n_vertices},
        "scans": [
            {
                "label": lab,
                "file": str(s) if isinstance(s, (str, os.PathLike)) else None,
                "registration_qc": qc,
            }
            for lab, s, qc in zip(labels, scans, result.registration)
        ],
        "assessment": result.assessment.to_dict(),
        "post_labels": list(labels[1:]),
        "seconds": result.seconds,
        "files": {k: str(v) for k, v in result.files.items()},
    }
    path = folder / "assessment.json"
    path.write_text(json.dumps(record, indent=1))
    return path


def assess_scans(
    model: Any,
    scans: Sequence[Any],
    landmarks: Sequence[Any] | None = None,
    *,
    n_components: int = DEFAULT_COMPONENTS,
    method: str = "cpd_lb",
    options: Mapping[str, Any] | None = None,
    out: str | os.PathLike | None = None,
    labels: Sequence[str] | None = None,
    views: Sequence[Any] = ("front", "side"),
) -> ScanAssessment:
    """Register one or two scans (pre, post) to a model and assess them.

    Args:
        model: a LinearModel with triangles and landmarks, or a model file path.
        scans: one scan, or two (the same patient before and after), as mesh file paths or
            meshes, in millimetres, any frame.
        landmarks: per scan, a landmark file, a name → (3,) mapping or None (then the
            registration starts without landmarks, unless the mesh carries ``.landmarks``).
        n_components: components of the distance (default 2, as in the thesis' clinical use).
        method: registration method (the pipeline's ``registration:`` section).
        options: keyword options of the registration (the same section).
        out: folder for ``assessment.json``, ``pc12.png`` and the deviation maps (None: write
            nothing).
        labels: names of the scans (default: file stems, or "pre" / "post").
        views: views of the deviation maps.

    Returns:
        :class:`ScanAssessment`.
    """
    t0 = time.perf_counter()
    source = None
    if isinstance(model, (str, os.PathLike)):
        from torchcranio.io import load

        source = str(model)
        model = load(model)
    lin = as_linear_model(model)
    if lin.triangles is None:
        raise ModelError("model: assessing scans needs a model with triangles")
    scans = list(scans)
    if not 1 <= len(scans) <= 2:
        raise ParameterError(f"scans: expected one scan or two (pre, post), got {len(scans)}")
    marks = [None] * len(scans) if landmarks is None else list(landmarks)
    if len(marks) != len(scans):
        raise ParameterError(f"landmarks: expected {len(scans)} entries (one per scan)")
    if labels is None:
        default = ["pre", "post"]
        labels = [
            Path(s).stem if isinstance(s, (str, os.PathLike)) else default[i]
            for i, s in enumerate(scans)
        ]
    if len(set(labels)) != len(labels):
        labels = [f"{lab}_{i + 1}" for i, lab in enumerate(labels)]
    seconds: dict[str, float] = {"load": time.perf_counter() - t0}
    registered, qcs = [], []
    for scan, lm, label in zip(scans, marks, labels):
        t = time.perf_counter()
        mesh, lms = _read(scan, lm)
        vertices, qc = register_to_model(lin, mesh, lms, method=method, options=options)
        registered.append(vertices.to(lin.dtype))
        qcs.append(qc)
        seconds[f"register {label}"] = time.perf_counter() - t
    t = time.perf_counter()
    folder = None if out is None else Path(out)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    post = registered[1] if len(registered) == 2 else None
    plot = None if folder is None else folder / "pc12.png"
    a = assess(
        lin,
        registered[0][None],
        None if post is None else post[None],
        n_components=n_components,
        labels=[labels[0]],
        path=plot,
        title=None if post is None else f"{labels[0]} → {labels[1]}",
    )
    result = ScanAssessment(a, qcs, seconds=seconds)
    if folder is not None:
        result.files["PC1-PC2 plot"] = plot
        for label, vertices in zip(labels, registered):
            path = folder / f"deviation_{label}.png"
            _deviation_picture(lin, vertices, path, views)
            result.files[f"deviation map ({label})"] = path
    seconds["assess"] = time.perf_counter() - t
    if folder is not None:
        result.files["JSON"] = _write_record(folder, result, source, lin, labels, scans)
    return result
