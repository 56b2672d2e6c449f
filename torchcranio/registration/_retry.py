"""Landmark-free registration: a second try from the turned placements when the fit looks wrong.

The landmark-free placement (:func:`~torchcranio.registration.placement.place`) scores a pose by
a one-sided, capped distance, and the back of a head fits the template's face nearly as well as
its face does: now and then it keeps the template back to front, and everything after it
registers the wrong parts of the head to each other. The finished registration gives it away:
the right way round, a whole synthetic head ends with a scan-to-surface p95 of at most about
half a millimetre, back to front of 1.3 mm or more (``benchmarks/placement_flip.py``). A whole
scan's registration whose ``landmark_free_p95`` (that p95, :mod:`torchcranio.registration.qc`)
exceeds :data:`RETRY_P95` is registered again from the placement turned half a turn about an
axis of the template's symmetry frame
(:func:`~torchcranio.registration.placement.turned_placements`; the best-scored :data:`RETRIES`
of the three), and the result with the better two-sided fit (the lower sum of
``scan_to_surface_p95`` and ``template_to_scan_p95``) is kept. Its ``qc`` says so:
``placement_retried`` (1.0 or 0.0), ``placement_kept`` (0 for the first placement, k for the
k-th turned one), ``placement_other_p95`` (the lowest ``scan_to_surface_p95`` among the
results not kept) and ``placement_margin`` (that over the kept one's: near 1, neither pose fits
clearly better, and QC fails it). Scans under the limit pay nothing; a noisy scan (0.5 mm per
coordinate: right registrations at 0.98-1.06 mm) pays one more registration, and its margin
(1.74-2.17, measured) passes. Face-only and other partial scans are not
retried (their right registrations reach 1.65 mm, measured, above a whole head's back-to-front
ones, and ``template_region`` places a face-only scan), nor are registrations with
``fine=False``: without the fine stage the p95 of a right pose (0.73-1.55 mm) and of a
back-to-front one (1.35-2.41 mm) overlap, and so do the margins (right ones from 1.07;
``population(20, seed=95 000)``, whole and with holes). Nor is an open template such as the
face part of a head (:func:`openness` at least :data:`MAX_OPENNESS`): the wrong way up or round,
a face fits a face about as well as the right way.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

# Above this landmark_free_p95 (millimetres) the registration is tried again from the turned
# placements: between the right whole heads' largest (0.51 mm) and the back-to-front ones'
# smallest (1.32 mm) over population(40, seed=95 000), whole and with holes
# (benchmarks/placement_flip.py), near their geometric mean (0.82 mm).
RETRY_P95 = 0.8
# The turned placements registered, best placement score first.
RETRIES = 1
# Only a template that closes round its centre is checked and retried (openness below this). An
# open patch, such as the face part of a head, fits a face the wrong way up or round about as
# well both ways as the right way: the real face f18 (benchmarks/real_faces.py) registered
# from its placement and from the turned one gave a two-sided fit within 6 %, so the margin
# would fail a right registration. Openness of the synthetic head template 0.07 at every
# resolution (its neck opening; the detailed style 0.07), of its face part 0.59-0.61.
MAX_OPENNESS = 0.25

Similarity = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def openness(vertices: torch.Tensor, triangles: torch.Tensor) -> float:
    """How open a surface is: 0 for a closed one, near 0.5 for a half sphere, 1 for a flat patch.

    The length of the summed area vectors over the summed areas. A closed surface's area vectors
    cancel; an open one's add up to the area vector of its hole(s) (Stokes' theorem).

    Args:
        vertices: (V, 3) float tensor.
        triangles: (F, 3) int64.

    Returns:
        a number in [0, 1].
    """
    from torchcranio.geometry import face_normals

    area = face_normals(vertices.double(), triangles, normalized=False)  # (F, 3), 2A n
    return float(area.sum(0).norm() / area.norm(dim=1).sum().clamp_min(1e-300))


def closed_template(template: Any) -> bool:
    """Whether a template closes round its centre enough for the retry (:data:`MAX_OPENNESS`)."""
    return openness(template.vertices, template.triangles) < MAX_OPENNESS


def _fit(result: Any) -> float:
    """The two-sided fit of a result: the sum of its p95s both ways, millimetres."""
    return float(result.qc["scan_to_surface_p95"] + result.qc["template_to_scan_p95"])


def _pick(results: list[Any]) -> int:
    """Index of the result with the best two-sided fit (the first on ties)."""
    fits = [_fit(r) for r in results]
    return min(range(len(fits)), key=lambda k: fits[k])


def retry_turned(
    res: Any,
    template: Any,
    points: torch.Tensor,
    similarity: Similarity,
    opts: dict[str, Any],
    again: Callable[[Similarity], Any],
    clock: Any,
) -> Any:
    """The registration ``res``, or a better one from a turned placement (module docstring).

    Args:
        res: the :class:`~torchcranio.registration.register.RegistrationResult` from the
            placement ``similarity``.
        template: the template :class:`~torchcranio.Mesh`.
        points: (N, 3) scan points, millimetres.
        similarity: ``(R, s, t)`` of the placement.
        opts: the registration's options (``template_region``, ``max_points``, ``seed``).
        again: registers from another similarity, returning a result.
        clock: the registration's clock; the retry's time is its ``placement_retry`` stage.

    Returns:
        the kept result, its ``qc`` with ``placement_retried`` (and, when retried,
        ``placement_kept``, ``placement_other_p95`` and ``placement_margin``, and the verdict
        again with the margin).
    """
    from torchcranio.registration._coarse import _placed_part, _placed_rim
    from torchcranio.registration.placement import turned_placements
    from torchcranio.registration.qc import verdict

    res.qc["placement_retried"] = 0.0
    fit = res.qc.get("landmark_free_p95")
    if fit is None or not fit > RETRY_P95:
        return res
    start = time.perf_counter()
    n_points = opts["max_points"] or points.shape[0]
    turned = turned_placements(
        _placed_part(template, opts).double(), points.double(), similarity, points=n_points,
        seed=opts["seed"], rim=_placed_rim(template, opts),
    )  # fmt: skip
    results = [res]
    for p in turned[:RETRIES]:
        dtype = template.vertices.dtype
        results.append(again((p.R.to(dtype), p.s.to(dtype), p.t.to(dtype))))
        results[-1].qc["placement_score"] = p.score
    kept = _pick(results)
    out = results[kept]
    others = [k for k in range(len(results)) if k != kept]
    out.qc["placement_retried"] = 1.0
    out.qc["placement_kept"] = float(kept)
    other = min(float(results[k].qc["scan_to_surface_p95"]) for k in others)
    out.qc["placement_other_p95"] = other
    out.qc["placement_margin"] = other / max(float(out.qc["scan_to_surface_p95"]), 1e-12)
    out.qc["passed"], out.qc["failures"] = verdict(
        out.qc, opts["fill"] is not None, opts["qc_limits"]
    )
    clock.timings["placement_retry"] = time.perf_counter() - start
    out.timings = clock.timings
    return out
