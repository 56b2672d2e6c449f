"""Synthetic surgical cohorts: scaphocephaly patients corrected by procedures of two strengths.

Stand-ins for the two groups of thesis §4.8.2 (barrel staving and total calvarial remodelling),
built on :func:`torchcranio.synthetic.population.scaphocephaly`. Not clinical data: the strengths
are chosen to give two clearly different corrections, nothing more.
"""

from __future__ import annotations

import torch

from torchcranio.errors import ParameterError
from torchcranio.synthetic.population import ClinicalPair, scaphocephaly

__all__ = ["SURGICAL_CORRECTIONS", "scaphocephaly_cohorts"]

# Residual severity after correction, as a fraction of the pre-operative severity: two synthetic
# procedures of different strength, standing in for the thesis' barrel staving (BS, the larger
# improvement, 63 %) and total calvarial remodelling (TCR, 37 %) of §4.8.2. Not clinical data.
SURGICAL_CORRECTIONS: dict[str, tuple[float, float]] = {
    "strong": (0.10, 0.35),
    "mild": (0.45, 0.75),
}


def scaphocephaly_cohorts(
    n: int | dict[str, int] = 10,
    seed: int = 0,
    resolution: int = 30,
    age_range: tuple[float, float] = (1.0, 4.0),
    corrections: dict[str, tuple[float, float]] | None = None,
    dtype: torch.dtype = torch.float64,
) -> dict[str, ClinicalPair]:
    """Groups of synthetic scaphocephaly patients, each corrected by its own procedure.

    Every group is an independent :func:`scaphocephaly` cohort (its own patients) whose
    post-operative residual severity is drawn from that group's ``correction`` range.

    Args:
        n: patients per group, or group name → count (e.g. ``{"strong": 10, "mild": 7}``, the
            thesis' 10 BS and 7 TCR patients).
        seed: random seed (group k uses ``seed + 1000 k``).
        resolution: as for :func:`scaphocephaly`.
        age_range: as for :func:`scaphocephaly`.
        dtype: as for :func:`scaphocephaly`.
        corrections: group name → (low, high) residual fraction (default
            :data:`SURGICAL_CORRECTIONS`: "strong" and "mild").

    Returns:
        group name → :class:`ClinicalPair`.
    """
    groups = dict(SURGICAL_CORRECTIONS if corrections is None else corrections)
    if not groups:
        raise ParameterError("corrections: expected at least one group")
    counts = {g: n for g in groups} if not isinstance(n, dict) else dict(n)
    missing = sorted(set(groups) - set(counts))
    if missing:
        raise ParameterError(f"n: no patient count for group(s) {missing}")
    return {
        g: scaphocephaly(
            counts[g],
            seed=seed + 1000 * k,
            resolution=resolution,
            age_range=age_range,
            correction=groups[g],
            dtype=dtype,
        )
        for k, g in enumerate(groups)
    }
