"""Checks :func:`torchcranio.registration.register` runs before any work.

Also the table of its keyword options that the pipeline checks a whole configuration against.

A registration to a scan of five points, to a scan whose triangles all have zero area, or from
collinear landmarks does not fail by itself: it returns a template collapsed onto a line or a
point with landmark errors of 100 mm. These checks turn each of those inputs into a typed error
that names the argument before the first stage runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_spread
from torchcranio.errors import DegenerateInputError, MeshError, ParameterError, ShapeError

__all__ = [
    "MIN_SCAN_POINTS",
    "OPTION_CHECKS",
    "check_landmark_mapping",
    "check_register_options",
    "check_scan_and_landmarks",
]

# Fewest scan points a template is registered to: below this the dense stages have nothing to
# follow (a scan of 5 points collapses the head onto them).
MIN_SCAN_POINTS = 100
# Landmark sets flatter than this (second singular value over the first) are collinear: the
# rotation about their line is undetermined.
_COLLINEAR_RTOL = 1e-3
# Scans flatter than this (third singular value over the first) are planar.
_PLANAR_RTOL = 1e-3


def check_landmark_mapping(template_landmarks: Any, scan_landmarks: Any, name: str) -> None:
    """Check the landmark mappings share a name and scan positions are finite 3-vectors.

    Name → value mappings must share at least one name, and each scan position must be three finite
    numbers (other forms are checked where they are read).
    """
    if not isinstance(scan_landmarks, Mapping) or not isinstance(template_landmarks, Mapping):
        return
    shared = [n for n in template_landmarks if n in scan_landmarks]
    if not shared:
        raise ParameterError(
            f"scan_landmarks: no landmark name is shared with template_landmarks for {name} "
            f"(scan has {sorted(map(str, scan_landmarks))[:6]}, template has "
            f"{sorted(map(str, template_landmarks))[:6]})"
        )
    for n in shared:
        pos = as_tensor(scan_landmarks[n], f"scan_landmarks[{n!r}]")
        if pos.numel() != 3:
            raise ShapeError(
                f"scan_landmarks[{n!r}]: expected an (x, y, z) position, got shape "
                f"{tuple(pos.shape)}"
            )


def _triangle_areas(points: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    p = points.double()
    a, b, c = p[triangles[:, 0]], p[triangles[:, 1]], p[triangles[:, 2]]
    return 0.5 * torch.linalg.cross(b - a, c - a).norm(dim=-1)


def check_scan_and_landmarks(
    template: Any,
    points: torch.Tensor,
    triangles: torch.Tensor | None,
    lm_ids: torch.Tensor | None,
    lm_pos: torch.Tensor | None,
    name: str,
) -> None:
    """Scan size and shape, its triangles, and the geometry of the matched landmarks.

    Args:
        template: the template :class:`~torchcranio.Mesh`.
        points: (N, 3) scan points, millimetres.
        triangles: (F, 3) scan triangles or None (a point cloud).
        lm_ids: (L,) template vertex ids of the landmarks, or None.
        lm_pos: (L, 3) their scan positions, or None.
        name: the scan's argument name ("scan", "scan[3]").

    Raises:
        DegenerateInputError: fewer than :data:`MIN_SCAN_POINTS` points, a flat or collapsed
            scan, collinear or coincident landmarks (on either side), landmarks far from the
            scan or of another size (other units?).
        MeshError: at least half of the scan's triangles have zero area (e.g. all ``[0, 0, 0]``).
    """
    n = points.shape[0]
    if n < MIN_SCAN_POINTS:
        raise DegenerateInputError(
            f"{name}: {n} points; registering a template of {template.n_vertices} vertices needs "
            f"a scan of at least {MIN_SCAN_POINTS}"
        )
    sv = check_spread(points, name, min_rank=3, rtol=_PLANAR_RTOL)
    if triangles is not None and triangles.numel():
        extent = float(sv[0]) / math.sqrt(n)
        flat = _triangle_areas(points, triangles) <= 1e-12 * extent**2
        if 2 * int(flat.sum()) >= triangles.shape[0]:
            raise MeshError(
                f"{name}.triangles: {int(flat.sum())} of {triangles.shape[0]} triangles have zero "
                "area (repeated vertex indices such as [0, 0, 0]?); pass the points alone to "
                "register a point cloud"
            )
    if lm_ids is None or lm_pos is None or lm_ids.numel() < 3:
        return  # fewer than three: the similarity step says so
    check_spread(lm_pos, "scan_landmarks", min_rank=2, rtol=_COLLINEAR_RTOL)
    check_spread(template.vertices[lm_ids], "template_landmarks", min_rank=2, rtol=_COLLINEAR_RTOL)
    pts = points.double()
    lo, hi = pts.min(0).values, pts.max(0).values
    diag = float((hi - lo).norm())
    pos = lm_pos.double()
    outside = (torch.clamp(lo - pos, min=0) + torch.clamp(pos - hi, min=0)).norm(dim=1)
    worst = int(outside.argmax())
    if float(outside[worst]) > diag:
        raise DegenerateInputError(
            f"scan_landmarks: landmark {worst} lies {float(outside[worst]):.3g} from the bounding "
            f"box of {name} (diagonal {diag:.3g}): another scan's landmarks, or other units?"
        )
    lm_radius = float((pos - pos.mean(0)).square().sum(-1).mean().sqrt())
    scan_radius = float((pts - pts.mean(0)).square().sum(-1).mean().sqrt())
    if lm_radius < 1e-2 * scan_radius:
        raise DegenerateInputError(
            f"scan_landmarks: they spread over {lm_radius:.3g}, {name} over {scan_radius:.3g}: "
            "other units?"
        )


# -- keyword options ---------------------------------------------------------------------------
def _number(low: float, high: float | None = None, *, closed: bool = False, none: bool = False):
    def check(name: str, value: Any) -> None:
        if value is None and none:
            return
        ok = (
            isinstance(value, (int, float))
            and not isinstance(value, bool)
            and math.isfinite(value)
            and (value >= low if closed else value > low)
            and (high is None or value < high)
        )
        if not ok:
            rng = f"{'≥' if closed else '>'} {low:g}" + ("" if high is None else f" and < {high:g}")
            raise ParameterError(
                f"{name}: expected a number {rng}{' or null' if none else ''}, got {value!r}"
            )

    return check


def _integer(low: int, *, none: bool = False):
    def check(name: str, value: Any) -> None:
        if value is None and none:
            return
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ParameterError(
                f"{name}: expected an integer ≥ {low}{' or null' if none else ''}, got {value!r}"
            )

    return check


def _flag(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ParameterError(f"{name}: expected true or false, got {value!r}")


def _choice(*allowed: Any):
    def check(name: str, value: Any) -> None:
        if value not in allowed:
            raise ParameterError(f"{name}: expected one of {allowed}, got {value!r}")

    return check


def _adapt(name: str, value: Any) -> None:
    if value not in (None, "lb", "posterior") and not isinstance(value, bool):
        raise ParameterError(
            f"{name}: expected true, false, null, 'lb' or 'posterior', got {value!r}"
        )


def _parts(name: str, value: Any) -> None:
    if value is None:
        return
    if not isinstance(value, Mapping) or not all(
        isinstance(v, (list, tuple)) and all(isinstance(x, str) for x in v) for v in value.values()
    ):
        raise ParameterError(
            f"{name}: expected a mapping of part name → list of landmark names, got {value!r}"
        )


def _region(name: str, value: Any) -> None:
    if value is None or isinstance(value, str):
        return
    if isinstance(value, torch.Tensor):
        if value.dim() != 1 or value.is_floating_point():
            raise ParameterError(
                f"{name}: expected region names, vertex ids or a (V,) bool mask, got a tensor "
                f"of shape {tuple(value.shape)} and dtype {value.dtype}"
            )
        return
    if hasattr(value, "dtype") and hasattr(value, "ndim"):  # numpy
        if value.ndim != 1 or value.dtype.kind not in "biu":
            raise ParameterError(f"{name}: expected names, vertex ids or a bool mask")
        return
    items = list(value) if isinstance(value, (list, tuple)) else None
    ok = (
        items is not None
        and len(items) > 0
        and (
            all(isinstance(x, str) for x in items)
            or all(isinstance(x, int) and not isinstance(x, bool) and x >= 0 for x in items)
        )
    )
    if not ok:
        raise ParameterError(
            f"{name}: expected null, a region name, a list of region names or a list of vertex "
            f"ids, got {value!r}"
        )


def _linear_model(name: str, value: Any) -> None:
    if value is not None and not hasattr(value, "reconstruct_partial"):
        raise ParameterError(
            f"{name}: expected a LinearModel (with reconstruct_partial) or null, got "
            f"{type(value).__name__}"
        )


def _qc_limits(name: str, value: Any) -> None:
    if value is None:
        return
    from torchcranio.registration.qc import QC_LIMITS

    if not isinstance(value, Mapping):
        raise ParameterError(f"{name}: expected a mapping of limit name → number, got {value!r}")
    unknown = sorted(set(map(str, value)) - set(QC_LIMITS))
    if unknown:
        raise ParameterError(f"{name}: unknown limit(s) {unknown}; known: {sorted(QC_LIMITS)}")
    for key, limit in value.items():
        _number(0.0, closed=True)(f"{name}.{key}", limit)


def _fine(name: str, value: Any) -> None:
    if isinstance(value, bool) or (
        isinstance(value, Mapping) and all(isinstance(k, str) for k in value)
    ):
        return
    raise ParameterError(
        f"{name}: expected true, false or a mapping of fine-stage options, got {value!r}"
    )


# Keyword option → check(name, value); the pipeline checks a configuration's options against
# it before any scan is registered. Options of register() missing here are passed through and
# checked when register() runs: a new option joins by adding a line.
OPTION_CHECKS: dict[str, Callable[[str, Any], None]] = {
    "adapt": _adapt,
    "gp_fit": _flag,
    "parts": _parts,
    "beta": _number(0.0, none=True),
    "lam": _number(0.0, none=True),
    "w": _number(0.0, 1.0, closed=True),
    "lb_stiffness": _number(0.0),
    "adapt_stiffness": _number(0.0),
    "cpd_nonrigid": _flag,
    "max_loops": _integer(1),
    "icpd_tol": _number(0.0, closed=True),
    "icpd_hysteresis": _number(0.0, closed=True),
    "warm_start": _flag,
    "trim": _number(0.0, none=True),
    "max_distance": _number(0.0, none=True),
    "project_onto": _choice("surface", "vertices"),
    "max_points": _integer(10, none=True),
    "low_rank": _integer(1, none=True),
    "seed": _integer(0),
    "template_region": _region,
    "fill": _choice("template", "model", None),
    "model": _linear_model,
    "landmark_weight": _number(0.0, closed=True, none=True),
    "qc_limits": _qc_limits,
    "fine": _fine,
    "units": _choice(None, "mm", "cm", "m"),
}


def check_register_options(options: Mapping[str, Any], where: str = "options") -> None:
    """Check keyword options of :func:`~torchcranio.registration.register` without any data.

    Raises :class:`ParameterError` naming ``where.<option>``.
    """
    for key, value in options.items():
        check = OPTION_CHECKS.get(key)
        if check is not None:
            check(f"{where}.{key}", value)
