"""The package's layers, bottom up: the one place that says which part may import which.

A module may import modules of its own layer and of the layers below it, never of a layer above,
at module level or inside a function; two packages of one layer may not import each other in a
cycle. ``tests/test_layering.py`` reads every import of the package (``import``, ``from ...
import``, relative imports, and module names given as strings to lazy loaders) and checks them
against this table.

Where the parts that the project brief does not place sit, and why (each as low as what it
imports allows):

- ``rendering`` (rasterising, colour maps) imports only the checks, so it sits with geometry:
  models, io, texture and synthetic data draw with it.
- ``metrics`` (correspondence errors, model compactness / generalisation / specificity) needs
  geometry only, and registration reports its errors, so it sits with registration.
- ``outlines`` (2D outlines of 3D heads: extraction, landmarks, resampling, alignment, outline
  correspondence by CPD) uses geometry and registration, and the profile models are built on it,
  so it sits with registration, below models.
- ``texture`` (texture layout and transfer from scans) uses geometry, rendering and structures
  only, so it sits with registration; the texture models above it are in ``models``.
- ``profiles`` keeps the clinical tools on profile models (distances, overlays) and the public
  names of the profile pipeline, so it sits with analysis.
- ``synthetic`` (synthetic heads, scans, cohorts and ears with ground truth) sits with the
  consumers of the model layers, so that a generator may sample a model.
- ``demo`` runs the whole chain, so it sits with the pipeline.
- The root package is the facade on top: its lazy names reach every layer. Every import of a
  submodule runs its module-level code first, so that code imports only the bottom layers and
  the model-class table (checked by the test as well).
"""

from __future__ import annotations

__all__ = ["LAYERS", "layer_of"]

LAYERS: tuple[tuple[str, ...], ...] = (
    (
        "torchcranio.errors",
        "torchcranio._checks",
        "torchcranio._files",
        "torchcranio._linalg",
        "torchcranio._layers",
        "torchcranio._deprecation",
        "torchcranio._progress",
    ),
    ("torchcranio.structures",),
    ("torchcranio.geometry", "torchcranio.camera", "torchcranio.rendering"),
    (
        "torchcranio.symmetry",
        "torchcranio.registration",
        "torchcranio.metrics",
        "torchcranio.outlines",
        "torchcranio.texture",
    ),
    ("torchcranio.models",),
    ("torchcranio.building",),
    ("torchcranio.io",),
    (
        "torchcranio.fitting",
        "torchcranio.analysis",
        "torchcranio.export",
        "torchcranio.profiles",
        "torchcranio.synthetic",
    ),
    ("torchcranio.pipeline", "torchcranio.demo"),
    ("torchcranio.cli", "torchcranio"),
)


def layer_of(module: str) -> tuple[int, str] | None:
    """(layer index, the part it belongs to) of a dotted module name, or None when unplaced.

    The longest matching part wins, so that ``torchcranio`` (the root) only takes what no
    subpackage claims.
    """
    best: tuple[int, str] | None = None
    for index, parts in enumerate(LAYERS):
        for part in parts:
            if (module == part or module.startswith(part + ".")) and (
                best is None or len(part) > len(best[1])
            ):
                best = (index, part)
    return best
