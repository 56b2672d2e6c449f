"""A ready-made head model from the embedded synthetic population: a model without a download.

:func:`head_model` builds a weighted PCA model (thesis §4.4, eq. 4.5) from
:func:`~torchcranio.synthetic.population` heads, so that tutorials, doctests and notebooks have a
model to work with; load a published model (LYHM, BFM) with :func:`torchcranio.load` instead.
"""

from __future__ import annotations

import copy
import functools
from typing import Any

import numpy as np

from torchcranio.errors import ParameterError

__all__ = ["head_model"]


def _check_int(value: Any, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ParameterError(f"{name}: expected an integer, got {value!r}")
    if not lo <= int(value) <= hi:
        raise ParameterError(f"{name}: expected an integer in [{lo}, {hi}], got {value}")
    return int(value)


@functools.lru_cache(maxsize=4)
def _built(n: int, resolution: int, seed: int, n_components: int | None) -> Any:
    # Imported here: synthetic data sits beside the library's layers, and a plain
    # ``import torchcranio.synthetic`` must not pull in model building.
    from torchcranio.building.build import build_model
    from torchcranio.synthetic.population import population

    pop = population(n, seed=seed, resolution=resolution)
    return build_model(
        pop.vertices,
        triangles=pop.triangles,
        weighted=True,
        n_components=n_components,
        landmarks=pop.landmarks,
        metadata={
            "source": "torchcranio.synthetic.head_model",
            "n": n,
            "resolution": resolution,
            "seed": seed,
        },
    )


def head_model(
    n: int = 100,
    resolution: int = 16,
    seed: int = 0,
    n_components: int | None = 50,
) -> Any:
    """A :class:`~torchcranio.LinearModel` built from ``n`` synthetic heads (GPA + weighted PCA).

    Deterministic (the same arguments give the same model) and cached in the process: the first
    call at the defaults takes about a second, later calls return a fresh copy at once.

    Args:
        n: number of synthetic heads (2 to 2000).
        resolution: template resolution (:func:`~torchcranio.synthetic.head_template`); the
            default 16 gives 2 528 vertices.
        seed: population seed.
        n_components: keep at most this many components (None: all, at most ``n - 1``).

    Returns:
        The model, with the template's triangles and landmarks (name → vertex index); a copy,
        so changing it (``requires_grad_``, ``.to``) leaves later calls unaffected.

    Example:
        >>> import torch
        >>> from torchcranio.synthetic import head_model
        >>> model = head_model()
        >>> model.n_components, model.n_vertices, len(model.landmarks)
        (50, 2528, 26)
        >>> model(torch.zeros(1, 50)).shape
        torch.Size([1, 2528, 3])
    """
    n = _check_int(n, "n", 2, 2000)
    resolution = _check_int(resolution, "resolution", 6, 80)
    seed = _check_int(seed, "seed", 0, 2**63 - 1)
    if n_components is not None:
        n_components = _check_int(n_components, "n_components", 1, n - 1)
    return copy.deepcopy(_built(n, resolution, seed, n_components))
