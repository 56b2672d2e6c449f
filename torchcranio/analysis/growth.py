"""Growth between two ages from an age regression, in the form of thesis §4.8.3 (eq. 4.14).

The regression's heads at the start and end ages (e.g. 0 and 20 years) are measured with
:func:`~torchcranio.analysis.anthropometry.measurements` and each measure's growth rate
``Gr = (M_e − M_s) / M_s`` is listed next to the thesis' Headspace figures where it gives one
(maximum cranial length 18.75 %, upper / middle / lower facial depth 33.33 / 33.33 / 40.00 %).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from torchcranio.analysis.age import AgeRegression
from torchcranio.analysis.anthropometry import MEASUREMENTS, growth_ratio, measurements
from torchcranio.analysis.distance import as_linear_model
from torchcranio.errors import ParameterError

__all__ = ["THESIS_GROWTH_0_20", "GrowthRow", "growth_table", "format_growth_table"]

# Thesis §4.8.3: growth rates from 0 to 20 years over the Headspace subjects.
THESIS_GROWTH_0_20: dict[str, float] = {
    "cranial_length": 0.1875,
    "upper_facial_depth": 0.3333,
    "middle_facial_depth": 0.3333,
    "lower_facial_depth": 0.4000,
}


@dataclass
class GrowthRow:
    """One measure's growth: values in mm at the two ages and the ratio of eq. 4.14.

    Attributes:
        measure: the measurement's name.
        start, end: its value at the start and end ages (mm; the cephalic index in %).
        ratio: ``(end − start) / start``.
        reference: a reference ratio (the thesis' or a known truth), or None.
    """

    measure: str
    start: float
    end: float
    ratio: float
    reference: float | None = None


def growth_table(
    regression: AgeRegression,
    start: float = 0.0,
    end: float = 20.0,
    *,
    sex: float | str | None = None,
    reference: Mapping[str, float] | None = None,
) -> list[GrowthRow]:
    """Growth of each measurement between two ages of a fitted age regression.

    Args:
        regression: a fitted :class:`AgeRegression` whose model has triangles and the landmarks
            :func:`measurements` needs.
        start: first age, years.
        end: last age, years.
        sex: the sex of the predicted heads (None: the training mix).
        reference: measure → reference ratio for the last column (default the thesis' 0 → 20
            figures when the ages are 0 and 20).

    Returns:
        One :class:`GrowthRow` per measurement, in :data:`MEASUREMENTS` order.
    """
    lin = as_linear_model(regression.model)
    if lin.triangles is None:
        raise ParameterError("regression: its model needs triangles for the head circumference")
    if not end > start >= 0:
        raise ParameterError(f"start, end: expected 0 <= start < end, got {start}, {end}")
    if reference is None and (start, end) == (0.0, 20.0):
        reference = THESIS_GROWTH_0_20
    heads = regression.heads([float(start), float(end)], sex=None if sex is None else [sex] * 2)
    m = measurements(heads, dict(lin.landmarks), triangles=lin.triangles)
    rows = []
    for name in MEASUREMENTS:
        a, b = float(m[name][0]), float(m[name][1])
        ref = None if reference is None else reference.get(name)
        rows.append(GrowthRow(name, a, b, float(growth_ratio(a, b)), ref))
    return rows


def format_growth_table(
    rows: list[GrowthRow], start: float = 0.0, end: float = 20.0, reference_label: str = "thesis"
) -> str:
    """The growth table as markdown: measure | start | end | growth rate | reference."""
    lines = [
        f"| measure | {start:g} y (mm) | {end:g} y (mm) | growth rate (eq. 4.14) | "
        f"{reference_label} |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        ref = "" if r.reference is None else f"{100 * r.reference:.2f} %"
        unit_start = f"{r.start:.1f}" + (" %" if r.measure == "cephalic_index" else "")
        unit_end = f"{r.end:.1f}" + (" %" if r.measure == "cephalic_index" else "")
        lines.append(
            f"| {r.measure.replace('_', ' ')} | {unit_start} | {unit_end} | "
            f"{100 * r.ratio:.2f} % | {ref} |"
        )
    return "\n".join(lines)
