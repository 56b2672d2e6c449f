"""Doctest names: small synthetic objects the docstring examples may use.

The docstring examples of ``torchcranio`` run as doctests (``--doctest-modules``, configured
in pyproject); these names are defined for them:

- ``torch``, ``np``, ``torchcranio`` and ``tc`` (the package);
- ``template`` (= ``tpl``): the synthetic head template at resolution 12 (1 423 vertices), with
  ``v``, ``f`` its vertices and triangles;
- ``pop``: 12 synthetic heads on that template; ``meshes`` their (12, V, 3) vertices;
- ``scan``: a simulated scan of ``pop`` member 0 (its own triangulation and landmarks, in the
  head frame); ``scan_points`` its vertices;
- ``model``: :func:`torchcranio.synthetic.head_model` at resolution 12 with 10 components.
"""

from __future__ import annotations

import pytest


def _names() -> dict:
    import numpy as np
    import torch

    import torchcranio
    from torchcranio.synthetic import head_model, head_template, population, scan

    template = head_template(12)
    pop = population(12, seed=0, resolution=12)
    # Scanner frame = head frame, so that template and scan start close, as after placement.
    s = scan(pop.vertices[0], seed=1, max_rotation_deg=0.0, max_translation_mm=0.0)
    return {
        "torch": torch,
        "np": np,
        "torchcranio": torchcranio,
        "tc": torchcranio,
        "template": template,
        "tpl": template,
        "v": template.vertices,
        "f": template.triangles,
        "pop": pop,
        "meshes": pop.vertices,
        "scan": s,
        "scan_points": s.vertices,
        "model": head_model(n=30, resolution=12, n_components=10),
    }


_CACHE: dict = {}


@pytest.fixture(autouse=True)
def _doctest_names(request: pytest.FixtureRequest) -> None:
    # Only doctest items get the names (built once per process); other tests pay nothing.
    if type(request.node).__name__ != "DoctestItem":
        return
    if not _CACHE:
        _CACHE.update(_names())
    # A module's own names win (``scan`` in torchcranio/synthetic/scan.py is the function).
    globs = request.node.dtest.globs
    for name, value in _CACHE.items():
        globs.setdefault(name, value)
