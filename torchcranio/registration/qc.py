"""Quality checks of one registration: the facts that expose a wrong result, each a pass/fail.

A template folded onto a face-only scan has a nearest-point error of about a millimetre; what
gives it away is its size (a head 50-100 mm long where the similarity alignment expects 190),
its distorted triangles, the small fraction of it that the scan supports, the scan points it
leaves far away, and landmarks it misses. :func:`quality_checks` measures each of them and
:func:`verdict` compares them with limits (:data:`QC_LIMITS`, documented below), giving
``passed`` and the list of ``failures`` with their reasons.

Facts (all distances in millimetres):

- ``head_length`` / ``head_breadth`` / ``head_height``: glabella–opisthocranion,
  eurion_l–eurion_r and vertex to the mid-tragion point on the registered template, and each over
  the same distance on the template scaled by the alignment's similarity scale
  (``head_length_ratio`` …); needs those landmarks on the template.
- ``area_distortion_median`` / ``_p99``: per-triangle area ratio (registered over scaled
  template), as ``max(r, 1/r)``; ``edge_distortion_median`` / ``_p99`` likewise per edge length;
  ``flipped_fraction``: triangles whose normal turned by more than 90° from the template's (after
  the alignment's rotation).
- ``supported_fraction``: template vertices the scan supports (``res.observed``).
- ``scan_to_surface_p95``, ``template_to_scan_p95`` (and means, medians): the two-sided error
  (:func:`torchcranio.metrics.two_sided_error`).
- ``landmark_residual_max`` / ``_median``: distance of each given landmark's vertex to its scan
  position.
- ``landmark_free_p95`` (registrations of a whole scan without landmarks, with the fine stage,
  of a template that closes round its centre, only; set by
  :func:`~torchcranio.registration.register`): ``scan_to_surface_p95`` again, under its own,
  tighter limit. A template placed back to front fits every part of the head a
  little wrong and passes the general limit; this one catches it
  (:mod:`torchcranio.registration._retry`).
- ``placement_margin`` (set by that retry, when it ran): the best other registration's
  ``scan_to_surface_p95`` over the kept one's.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

__all__ = ["QC_LIMITS", "quality_checks", "verdict"]

# Limits of the pass/fail verdict. Measured on the synthetic population (clean full heads pass
# with a wide margin: size ratios 0.93-1.07, p99 area distortion below 2.5, scan-to-surface p95
# below 1.5 mm) and on face-only scans registered without a fill (size ratios 0.25-0.6).
QC_LIMITS: dict[str, float] = {
    # Registered head size over the scaled template's, per measurement: allowed range.
    "min_size_ratio": 0.8,
    "max_size_ratio": 1.25,
    # Per-triangle area and per-edge length distortion, 99th percentile of max(r, 1/r).
    "max_area_distortion_p99": 6.0,
    "max_edge_distortion_p99": 3.0,
    "max_flipped_fraction": 0.01,
    # Without a fill, every vertex is pulled onto the scan: the scan must support nearly all.
    "min_supported_fraction_without_fill": 0.9,
    # With a fill, a scan supporting less than this leaves the result to the fill alone.
    "min_supported_fraction": 0.05,
    # Two-sided surface error, millimetres (95th percentiles).
    "max_scan_to_surface_p95": 3.0,
    "max_template_to_scan_p95": 3.0,
    # Given landmarks, millimetres.
    "max_landmark_residual": 2.0,
    # A whole scan registered without landmarks: scan-to-surface p95, millimetres. Placed back to
    # front, a head's registration ends at 1.3-2.4 mm (benchmarks/placement_flip.py, 95 000:
    # 1.32-2.10 mm over 80 forced back-to-front registrations; the right ones 0.30-0.51 mm,
    # 0.64-0.75 mm with 0.3 mm scan noise, 0.98-1.06 mm with 0.5 mm). Above it, the fit is too
    # loose for the right pose whatever the retry (_retry.py) found; noisier scans need more.
    "max_landmark_free_p95": 1.5,
    # After the retry from the turned placements: the best other result's p95 over the kept
    # one's. Near 1, neither pose fits clearly better (95 000: 1.74-2.17 for right, noisy
    # registrations; a pose 57 degrees off on 96 000, 1.01).
    "min_placement_margin": 1.3,
}

_SIZES = {
    "head_length": ("glabella", "opisthocranion"),
    "head_breadth": ("eurion_l", "eurion_r"),
    "head_height": ("vertex", ("tragion_l", "tragion_r")),
}


def _point(v: torch.Tensor, landmarks: Mapping[str, Any], key: Any) -> torch.Tensor:
    if isinstance(key, tuple):
        return 0.5 * (v[int(landmarks[key[0]])] + v[int(landmarks[key[1]])])
    return v[int(landmarks[key])]


def head_sizes(vertices: torch.Tensor, landmarks: Mapping[str, Any]) -> dict[str, float]:
    """Head length, breadth and height (millimetres) from template landmark vertex ids.

    The measurements whose landmarks are missing are left out.
    """
    out = {}
    for name, (a, b) in _SIZES.items():
        keys = [a, *(b if isinstance(b, tuple) else (b,))]
        if all(k in landmarks for k in keys):
            out[name] = float(
                (_point(vertices, landmarks, a) - _point(vertices, landmarks, b)).norm()
            )
    return out


def _ratio_spread(r: torch.Tensor) -> torch.Tensor:
    r = r.clamp_min(1e-12)
    return torch.maximum(r, 1.0 / r)


def quality_checks(
    template: Any,
    vertices: torch.Tensor,
    rotation: torch.Tensor,
    scale: float,
    observed: torch.Tensor,
    scan_points: torch.Tensor,
    scan_triangles: torch.Tensor | None,
    lm_ids: torch.Tensor | None = None,
    lm_pos: torch.Tensor | None = None,
    template_to_scan: torch.Tensor | None = None,
) -> dict[str, float]:
    """The facts of a registration (see the module's docstring).

    Args:
        template: the template :class:`~torchcranio.Mesh` (its vertices, triangles, landmarks).
        vertices: (V, 3) registered vertices in the scan's frame, millimetres.
        rotation: (3, 3) rotation of the similarity that aligned the template to the scan.
        scale: scale of that similarity.
        observed: (V,) bool, the supported vertices.
        scan_points: (N, 3) points of the scan.
        scan_triangles: (F', 3) triangles of the scan, or None.
        lm_ids: optional (L,) template vertex ids of given landmarks.
        lm_pos: optional (L, 3) scan positions of those landmarks.
        template_to_scan: optional (V,) distances of the vertices to the scan, when already
            measured (the registration's per-vertex error).

    Returns:
        name → float.
    """
    from torchcranio.geometry import edges, face_normals, triangle_areas
    from torchcranio.metrics.two_sided import two_sided_error

    v = vertices.detach().double()
    t0 = template.vertices.double()
    f = template.triangles
    s = float(scale)
    facts: dict[str, float] = {}
    got, ref = head_sizes(v, template.landmarks), head_sizes(t0, template.landmarks)
    for name, value in got.items():
        facts[name] = value
        facts[f"{name}_ratio"] = value / (s * ref[name])
    area = _ratio_spread(triangle_areas(v, f) / (s * s * triangle_areas(t0, f).clamp_min(1e-12)))
    facts["area_distortion_median"] = float(area.median())
    facts["area_distortion_p99"] = float(torch.quantile(area, 0.99))
    e = edges(f)
    length = (v[e[:, 0]] - v[e[:, 1]]).norm(dim=1)
    length0 = s * (t0[e[:, 0]] - t0[e[:, 1]]).norm(dim=1)
    edge = _ratio_spread(length / length0.clamp_min(1e-12))
    facts["edge_distortion_median"] = float(edge.median())
    facts["edge_distortion_p99"] = float(torch.quantile(edge, 0.99))
    n0 = face_normals(t0, f) @ rotation.double().T
    facts["flipped_fraction"] = float(((face_normals(v, f) * n0).sum(1) < 0).double().mean())
    facts["supported_fraction"] = float(observed.double().mean())
    err = two_sided_error(
        scan_points.double(), v, f, scan_triangles, observed, template_to_scan=template_to_scan
    )
    for side, key in (
        ("scan_to_template", "scan_to_surface"),
        ("template_to_scan", "template_to_scan"),
    ):
        for stat in ("mean", "median", "p95"):
            facts[f"{key}_{stat}"] = err[side][stat]
    if lm_ids is not None and lm_pos is not None and lm_ids.numel():
        res = (v[lm_ids] - lm_pos.double()).norm(dim=1)
        facts["landmark_residual_max"] = float(res.max())
        facts["landmark_residual_median"] = float(res.median())
    return facts


def verdict(
    facts: Mapping[str, float], filled: bool, limits: Mapping[str, float] | None = None
) -> tuple[bool, list[str]]:
    """Pass/fail of the facts against ``limits`` (default :data:`QC_LIMITS`).

    Args:
        facts: from :func:`quality_checks`.
        filled: whether unsupported vertices were filled (``fill`` not None).
        limits: overrides of :data:`QC_LIMITS` (missing keys take the defaults).

    Returns:
        ``(passed, failures)``: failures are readable reasons, empty when passed.
    """
    lim = {**QC_LIMITS, **(limits or {})}
    out: list[str] = []

    def above(key: str, limit_key: str, unit: str = "") -> None:
        value = facts.get(key)
        if value is not None and value == value and value > lim[limit_key]:
            out.append(f"{key} {value:.3g}{unit} > {limit_key} {lim[limit_key]:g}{unit}")

    for name in _SIZES:
        r = facts.get(f"{name}_ratio")
        if r is not None and not lim["min_size_ratio"] <= r <= lim["max_size_ratio"]:
            out.append(
                f"{name} {facts[name]:.1f} mm is {r:.2f} × the scaled template's (allowed "
                f"{lim['min_size_ratio']:g}-{lim['max_size_ratio']:g}): the head has been "
                "squashed or stretched"
            )
    above("area_distortion_p99", "max_area_distortion_p99")
    above("edge_distortion_p99", "max_edge_distortion_p99")
    above("flipped_fraction", "max_flipped_fraction")
    sup = facts.get("supported_fraction")
    if sup is not None:
        if not filled and sup < lim["min_supported_fraction_without_fill"]:
            out.append(
                f"supported_fraction {sup:.2f} < {lim['min_supported_fraction_without_fill']:g} "
                "with fill=None: template vertices the scan does not support were pulled onto it "
                "(a partial scan? use fill='template' or fill='model')"
            )
        elif filled and sup < lim["min_supported_fraction"]:
            out.append(
                f"supported_fraction {sup:.3f} < {lim['min_supported_fraction']:g}: the scan "
                "supports almost none of the template"
            )
    above("scan_to_surface_p95", "max_scan_to_surface_p95", " mm")
    above("template_to_scan_p95", "max_template_to_scan_p95", " mm")
    above("landmark_residual_max", "max_landmark_residual", " mm")
    fit = facts.get("landmark_free_p95")
    if fit is not None and fit == fit and fit > lim["max_landmark_free_p95"]:
        out.append(
            f"landmark_free_p95 {fit:.3g} mm > max_landmark_free_p95 "
            f"{lim['max_landmark_free_p95']:g} mm: registered without landmarks, the template fits "
            "the whole scan too loosely for the right pose (placed back to front or upside down, "
            "even after trying the turned placements?); give a few landmarks, or raise the limit "
            "for a noisy scan"
        )
    margin = facts.get("placement_margin")
    if margin is not None and margin == margin and margin < lim["min_placement_margin"]:
        out.append(
            f"placement_margin {margin:.3g} < min_placement_margin "
            f"{lim['min_placement_margin']:g}: registered without landmarks from the placement "
            "and from it turned half a turn, neither fits the scan clearly better (the pose is "
            "ambiguous, or wrong both ways); give a few landmarks"
        )
    return not out, out
