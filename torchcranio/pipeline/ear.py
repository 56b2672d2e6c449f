"""The ear model job (thesis §6.1-6.2).

:func:`build_ear_model` wires the batched SOP landmark fit (fitting layer) into the augmentation
loop of :mod:`torchcranio.building.ear`, and :func:`merge_ear_model` re-exports the merge of
:mod:`torchcranio.building.merge`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from torchcranio.building.ear import EarModelResult, augment_ear_model
from torchcranio.building.merge import merge_ear_model
from torchcranio.fitting.landmarks import fit_landmarks_2d

__all__ = ["build_ear_model", "merge_ear_model"]


def build_ear_model(
    meshes: Any,
    landmarks_2d: Any,
    triangles: Any,
    landmark_ids: Any,
    *,
    max_rounds: int = 3,
    n_components: Sequence[int] | int = (10, 20, 40),
    stiffness: Sequence[float] | float = (1.0, 0.3, 0.1),
    landmark_names: Sequence[str] | None = None,
    **options: Any,
) -> EarModelResult:
    """An ear model from few meshes and many 2D landmark sets (thesis §6.1, Fig. 6.3).

    :func:`torchcranio.building.ear.augment_ear_model` with
    :func:`torchcranio.fitting.fit_landmarks_2d` as step (A); see there for the steps, the
    schedules and ``options``.

    Args:
        meshes: (S, N, 3) ears in correspondence (canonical right ears), millimetres.
        landmarks_2d: (B, M, 2) landmark sets, pixels.
        triangles: (F, 3).
        landmark_ids: (M,) vertex of each landmark.
        max_rounds: bootstrap rounds (1: a single pass).
        n_components: K per round (the last value repeats).
        stiffness: λ of the editing per round (the last value repeats).
        landmark_names: optional names stored in the model's ``landmarks``.
        **options: further keyword options of
            :func:`~torchcranio.building.ear.augment_ear_model`.

    Returns:
        :class:`~torchcranio.building.ear.EarModelResult` with ``.model`` (a
        :class:`~torchcranio.LinearModel`, ``metadata["landmark_ids"]``) and ``.history``.

    Example:
        >>> c = torchcranio.synthetic.ear_collection(0, n_subjects=4, n_train=8, n_test=2,
        ...                                          n_pairs=1, spacing=2.0)
        >>> res = build_ear_model(c.meshes, c.train_landmarks_2d, c.triangles, c.landmark_ids,
        ...                       max_rounds=1, n_components=3)
        >>> res.model.metadata["landmark_ids"][:3], len(res.history)
        ([77, 106, 138], 1)
    """
    return augment_ear_model(
        meshes,
        landmarks_2d,
        triangles,
        landmark_ids,
        fit=fit_landmarks_2d,
        max_rounds=max_rounds,
        n_components=n_components,
        stiffness=stiffness,
        landmark_names=landmark_names,
        **options,
    )
