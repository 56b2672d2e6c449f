"""One entry point for dense correspondence: place a template's vertices on one or more scans.

Three methods of the thesis, each followed by LB-regularised projection (§4.3.3):

- ``"icpd"`` (§4.3, Algorithm 1, the thesis' best): similarity from landmarks, adaptive template
  by LB mesh editing (§4.3.1), ICPD loops (§4.3.2), LB projection.
- ``"cpd_lb"`` (Appendix B, the two-stage core of the parts-based CPD-LB): similarity from
  landmarks, CPD-affine, CPD-nonrigid, LB projection.
- ``"sacpd_lb"`` (§5.2, Fig. 5.5): the scan moved into the template's frame by the landmark
  similarity, symmetry-aware CPD, LB projection. Needs a template with symmetric topology.

Without landmarks, every method starts from the landmark-free placement of
:func:`.placement.place` (any pose); a whole scan whose registration fits too loosely for the
right pose is registered again from the placement turned back to front or upside down, and the
better fit is kept (:mod:`._retry`).

Every result carries its vertices in the scan's frame, the time of each stage and quality
numbers (nearest-point and landmark errors), so that a batch can be screened without looking at
each mesh.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from torchcranio._progress import progress_bar
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.registration._coarse import (
    _Clock,
    _coarse_cpd_lb,
    _coarse_icpd,
    _coarse_sacpd,
    _coarse_support,
    _fine_support,
    _rigid_without_landmarks,
    _similarity,
)
from torchcranio.registration._preflight import check_landmark_mapping, check_scan_and_landmarks
from torchcranio.registration._scan_input import (
    _faces_first,
    _is_single_scan,
    _read_scan,
    _Scan,
    _template_landmarks,
)
from torchcranio.registration.options import MethodOptions, resolve_method
from torchcranio.registration.placement import unit_factor
from torchcranio.structures import Mesh, as_mesh

__all__ = ["METHODS", "RegistrationResult", "RegistrationBatch", "register"]

METHODS = ("icpd", "cpd_lb", "sacpd_lb")
# Weight of a landmark constraint in the LB projection against 1 for a scan constraint: large
# enough that a landmark is met to a small fraction of a millimetre (a hard constraint).
_HARD_LANDMARK_WEIGHT = 1e6
# A whole scan runs the coarse stage on every vertex, whose outlier term covers its gaps; the LB
# projection still constrains supported vertices only. A scan is whole when, after the
# alignment, less than this fraction of the template's surface is unsupported and farther than
# a fifth of its RMS radius from every supported vertex (partial.unsupported_area): the neck's
# cut rim, ear folds and scanner holes lie near supported vertices; the cranium a face scan
# lacks, or the side a half-head lacks, does not. Synthetic scans at 1 423 and 10 101 vertices
# (12 landmarks, 5 for face-only; benchmarks/whole_scan_rule.py, chosen on seeds 5000-5009,
# checked on 3000-3009 and 4000-4009): whole heads 0.000-0.022, with top, chin or ear holes
# 0.000-0.165, half-heads 0.287-0.493, face-only 0.577-0.742. The former rule, a fraction of
# 0.95 of the vertices supported, depended on the resolution (ear folds of many small vertices:
# whole heads 0.953-0.987 of 1 423 vertices, 0.944-0.991 of 10 101) and sent scans with holes
# (0.77-0.97) down the partial path; both measured worse there (true correspondence error).
_WHOLE_SCAN_FAR_AREA = 0.22


@dataclass
class RegistrationResult:
    """One template registered to one scan.

    Attributes:
        vertices: (V, 3) float tensor, millimetres: the template's vertices on the scan, in the
            scan's frame (same topology as the template).
        triangles: (F, 3) int64, the template's triangles.
        method: the method that produced it.
        timings: stage name → seconds, in the order the stages ran.
        qc: quality numbers: ``nearest_point_error`` (mean, millimetres; to the scan's surface
            when the scan has triangles), ``nearest_point_error_median``,
            ``nearest_point_error_p95``, ``landmark_error`` (mean over the landmarks, when
            given), ``constrained_fraction`` (vertices with a mutual nearest neighbour in the LB
            projection), per method ``loops`` / ``iterations``, the facts of
            :mod:`torchcranio.registration.qc` (head size against the scaled template, triangle
            distortion, supported fraction, two-sided errors, landmark residuals; without
            landmarks, ``placement_score``, on a whole scan and a closed template (not a
            face patch) ``landmark_free_p95``, and
            ``placement_retried`` with, when retried, ``placement_kept``,
            ``placement_other_p95`` and ``placement_margin``:
            :mod:`torchcranio.registration._retry`) and their
            verdict: ``passed`` (bool) and ``failures`` (list of reasons, empty when passed).
        observed: (V,) bool, the template vertices the scan supports (see
            :mod:`torchcranio.registration.partial`); with a fill, only these were fitted to
            the scan.
        per_vertex_error: (V,) nearest-point distance of each vertex (for an error colour map).
        stages: stage name → (V, 3) intermediate vertices in the scan's frame ("aligned",
            "adapted", "deformed").
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    method: str
    timings: dict[str, float] = field(default_factory=dict)
    qc: dict[str, Any] = field(default_factory=dict)
    per_vertex_error: torch.Tensor | None = None
    stages: dict[str, torch.Tensor] = field(default_factory=dict)
    observed: torch.Tensor | None = None

    @property
    def total_time(self) -> float:
        """Seconds over all stages."""
        return float(sum(self.timings.values()))

    def summary(self) -> str:
        """A few lines of text: stage times and QC numbers."""
        times = ", ".join(f"{k} {v:.2f} s" for k, v in self.timings.items())
        qc = ", ".join(f"{k} {v:.3g}" for k, v in self.qc.items() if isinstance(v, float))
        if self.qc.get("failures"):
            qc += "\n  QC failed: " + "; ".join(self.qc["failures"])
        return f"{self.method}: {times} (total {self.total_time:.2f} s)\n  {qc}"


class RegistrationBatch(list):
    """The results of registering several scans to one template.

    A list of :class:`RegistrationResult`, with the vertices stacked as ``.vertices`` (B, V, 3).
    """

    @property
    def vertices(self) -> torch.Tensor:
        """(B, V, 3) the registered vertices of every scan, stacked."""
        return torch.stack([r.vertices for r in self])

    @property
    def timings(self) -> dict[str, float]:
        """Stage name → seconds summed over the batch."""
        out: dict[str, float] = {}
        for r in self:
            for k, v in r.timings.items():
                out[k] = out.get(k, 0.0) + v
        return out


def _register_one(
    template: Mesh,
    scan: _Scan,
    lm_ids: torch.Tensor | None,
    lm_pos: torch.Tensor | None,
    lm_names: list[str] | None,
    method: str,
    opts: dict[str, Any],
    clock: _Clock,
) -> RegistrationResult:
    v0 = template.vertices
    x = scan.points.to(v0.dtype)
    # Global similarity from the landmarks (Algorithm 1, steps 1-2; §5.2.1).
    if lm_ids is not None:
        similarity = _similarity(v0, lm_ids, lm_pos)
        return _register_from(template, scan, similarity, lm_ids, lm_pos, lm_names, method, opts,
                              clock)  # fmt: skip
    from torchcranio.registration._retry import retry_turned

    *similarity, score = _rigid_without_landmarks(template, x, opts)
    res = _register_from(template, scan, tuple(similarity), None, None, None, method, opts, clock)
    res.qc["placement_score"] = score

    def again(sim: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> RegistrationResult:
        return _register_from(template, scan, sim, None, None, None, method, opts, _Clock())

    return retry_turned(res, template, x, tuple(similarity), opts, again, clock)


def _register_from(
    template: Mesh,
    scan: _Scan,
    similarity: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    lm_ids: torch.Tensor | None,
    lm_pos: torch.Tensor | None,
    lm_names: list[str] | None,
    method: str,
    opts: dict[str, Any],
    clock: _Clock,
) -> RegistrationResult:
    """Register from a similarity ``(R, s, t)`` (template to scan): every stage after it."""
    from torchcranio.registration.lb_projection import lb_projection

    v0 = template.vertices
    x = scan.points.to(v0.dtype)
    stages: dict[str, torch.Tensor] = {}
    qc: dict[str, float] = {}
    R, s, t = similarity
    aligned = s * v0 @ R.T + t
    stages["aligned"] = aligned
    # Partial coverage: the coarse stage fits only the vertices the scan supports (a fill given).
    support = _coarse_support(template, aligned, scan, opts)
    # A whole head (gaps near supported vertices): the coarse stage as measured, on every vertex.
    need = opts["fill"] is not None or lm_ids is None  # landmark-free: its own QC limit
    whole = need and _is_whole_scan(aligned, template.triangles, support)
    fit = support if opts["fill"] is not None and not whole else None
    clock.lap("align")

    if method == "icpd":
        deformed = _coarse_icpd(template, x, aligned, fit, lm_ids, lm_pos, lm_names, opts, stages,
                                qc, clock)  # fmt: skip
    elif method == "cpd_lb":
        deformed = _coarse_cpd_lb(template, x, aligned, fit, opts, qc, clock)
    else:
        deformed = _coarse_sacpd(template, x, (R, s, t), fit, opts, stages, qc, clock)
    stages["deformed"] = deformed

    observed, deformed = _fine_support(template, deformed, aligned, scan, support, opts)
    fixed_ids, fixed_pos, fixed_weight = _landmark_constraints(lm_ids, lm_pos, opts)
    proj = lb_projection(
        deformed,
        template.triangles,
        x,
        stiffness=opts["lb_stiffness"],
        max_distance=opts["max_distance"],
        target_triangles=scan.triangles if opts["project_onto"] == "surface" else None,
        candidates=None if opts["fill"] is None else observed,
        fixed_ids=fixed_ids,
        fixed_positions=fixed_pos,
        fixed_weight=fixed_weight,
    )
    vertices = proj.vertices
    if opts["fill"] == "model" and not bool(observed.all()):
        from torchcranio.registration.partial import model_fill

        vertices = model_fill(vertices, template.triangles, observed, opts["model"])
        if fixed_ids is not None:  # the model may not move a given landmark
            vertices = lb_projection(
                vertices, template.triangles, x, stiffness=opts["lb_stiffness"],
                target_triangles=scan.triangles if opts["project_onto"] == "surface" else None,
                candidates=observed, fixed_ids=fixed_ids, fixed_positions=fixed_pos,
                fixed_weight=fixed_weight,
            ).vertices  # fmt: skip
    clock.lap("lb_projection")
    if opts["fine"]:  # the final non-rigid ICP stage (torchcranio.registration.fine)
        from torchcranio.registration.fine import fine_stage

        fine_opts = opts["fine"]
        if fixed_ids is not None and fixed_weight != _HARD_LANDMARK_WEIGHT:
            # Soft landmarks stay soft: the same weight against 1 for a data pair.
            fine_opts = {
                "landmark_weight": fixed_weight,
                **(fine_opts if isinstance(fine_opts, Mapping) else {}),
            }
        vertices, fine_qc = fine_stage(
            vertices, template, x, scan.triangles, fixed_ids, fixed_pos, stages, fine_opts,
            # A partial scan: only its supported part is pulled onto it, the rest keeps its
            # fill (template or model) and follows smoothly. A whole scan (the neck rim and a
            # few ear folds unsupported) is refined everywhere: leaving those out measured
            # worse (benchmarks/registration_accuracy.py).
            observed=None if fit is None else observed,
            reference=None if fit is None else vertices,
            model=opts["model"],
        )  # fmt: skip
        qc.update(fine_qc)
        clock.lap("fine")

    from torchcranio.metrics.correspondence import landmark_error, nearest_point_error

    per_vertex = nearest_point_error(vertices, x, scan.triangles, reduction="none")
    # Over every vertex (template_to_scan_* below: over the supported ones only).
    qc["nearest_point_error"] = float(per_vertex.mean())
    qc["nearest_point_error_median"] = float(per_vertex.median())
    qc["nearest_point_error_p95"] = float(torch.quantile(per_vertex.double(), 0.95))
    if lm_ids is not None:
        qc["landmark_error"] = float(landmark_error(vertices, lm_ids, lm_pos, "mean"))
    qc["constrained_fraction"] = float(proj.constrained.double().mean())
    from torchcranio.registration._retry import closed_template
    from torchcranio.registration.qc import quality_checks, verdict

    qc.update(
        quality_checks(
            template,
            vertices,
            R,
            float(s),
            observed,
            x,
            scan.triangles,
            lm_ids,
            lm_pos,
            template_to_scan=per_vertex,  # measured above: not again
        )
    )
    if lm_ids is None and whole and opts["fine"] and closed_template(template):
        # Its own limit, measured after the fine stage (_retry.py); not for an open template.
        qc["landmark_free_p95"] = qc["scan_to_surface_p95"]
    limits = dict(opts["qc_limits"] or {})
    if opts["landmark_weight"] == 0:  # landmarks only placed the template: no residual to meet
        limits.setdefault("max_landmark_residual", float("inf"))
    qc["passed"], qc["failures"] = verdict(qc, opts["fill"] is not None, limits)
    clock.lap("qc")
    return RegistrationResult(
        vertices, template.triangles, method, clock.timings, qc, per_vertex, stages, observed
    )


def _is_whole_scan(aligned: torch.Tensor, triangles: torch.Tensor, support: torch.Tensor) -> bool:
    """Whether a scan covers the whole head (see ``_WHOLE_SCAN_FAR_AREA``).

    Args:
        aligned: (V, 3) the template after the alignment, in the scan's frame.
        triangles: (F, 3) int64 template triangles.
        support: (V,) bool, the vertices the scan supports there.
    """
    from torchcranio.registration.partial import unsupported_area

    return unsupported_area(aligned, triangles, support) < _WHOLE_SCAN_FAR_AREA


def _landmark_constraints(
    lm_ids: torch.Tensor | None, lm_pos: torch.Tensor | None, opts: dict
) -> tuple[torch.Tensor | None, torch.Tensor | None, float]:
    """Given landmarks as constraints of the LB projection.

    Hard by default (met to a small fraction of a millimetre), soft with ``landmark_weight`` (0: not
    constrained).
    """
    weight = opts["landmark_weight"]
    if lm_ids is None or lm_pos is None or weight == 0:
        return None, None, 0.0
    ids, first = torch.unique(lm_ids, return_inverse=True)
    pos = torch.zeros(ids.numel(), 3, dtype=lm_pos.dtype).index_add_(0, first, lm_pos)
    pos /= torch.bincount(first, minlength=ids.numel()).unsqueeze(1).to(pos.dtype)
    return ids, pos, (_HARD_LANDMARK_WEIGHT if weight is None else float(weight))


def register(
    template: Any,
    scan: Any,
    template_landmarks: Any = None,
    scan_landmarks: Any = None,
    method: str | MethodOptions = "icpd",
    *,
    lb_stiffness: float = 1.0,
    max_distance: float | None = None,
    project_onto: str = "surface",
    template_region: Any = None,
    fill: str | None = "template",
    model: Any = None,
    landmark_weight: float | None = None,
    qc_limits: Mapping[str, float] | None = None,
    fine: bool | Mapping[str, Any] = True,
    units: str | None = None,
    progress: bool | None = None,
    **method_keywords: Any,
) -> RegistrationResult | RegistrationBatch:
    """Register a template to one scan or several (thesis §4.3, §5.2, Appendix B).

    Args:
        template: the template mesh: a :class:`torchcranio.Mesh` (e.g. the synthetic template,
            whose ``.landmarks``, ``.regions`` and ``.sym`` are used), a ``trimesh.Trimesh`` or a
            ``(vertices (V, 3), triangles (F, 3))`` tuple, millimetres.
        scan: one scan (a mesh as above, an object with ``.vertices`` only, or a bare (N, 3)
            point cloud) or several (a list of those, or a (B, N, 3) tensor).
        template_landmarks: (L,) int64 template vertex ids (or name → id), matched by order (or
            name) with ``scan_landmarks``; None uses the template's and the scan's
            ``.landmarks`` with the names they share.
        scan_landmarks: (L, 3) float tensor, millimetres (or name → (3,)); for a batch, (B, L, 3)
            or a list.
        method: the method and its options: an :class:`~torchcranio.registration.options.ICPD`,
            :class:`~torchcranio.registration.options.CPDLB` or
            :class:`~torchcranio.registration.options.SACPDLB` instance (each holds its
            method's defaults), or the name "icpd", "cpd_lb" or "sacpd_lb" (that method with its
            defaults).
        lb_stiffness: λ of the LB-regularised projection (eq. 4.4).
        max_distance: optional cut-off, millimetres, on the LB projection's constraints.
        project_onto: "surface" pulls the constrained vertices onto the closest point of the
            scan's surface (scans with triangles; bare point clouds fall back to their points),
            "vertices" onto the scan's points as in eq. 4.4.
        template_region: the template vertices the scan covers, given rather than detected:
            region names of ``template.regions`` (e.g. ``["face", "eyes", "nose", "mouth"]``) or
            vertex ids / a (V,) bool mask. None detects them after the similarity alignment and
            again after the coarse stage (distance, normal agreement, closest point inside the
            scan's rim, mutual matching; :func:`torchcranio.registration.partial.support_mask`).
            Without landmarks, only this region is placed on the scan (a face-only scan placed
            against the whole head can fit its back).
        fill: what the vertices the scan does not support do (they are never pulled onto it):
            ``"template"`` follows the supported part's deformation with its smoothest
            (Laplace-Beltrami) continuation; ``"model"`` takes a shape model's conditional mean
            given the supported part (thesis §4.4.2; needs ``model``); None pulls every vertex
            onto the scan, the behaviour before partial scans were handled (kept for
            comparison; QC flags it on a partial scan).
        model: a :class:`~torchcranio.models.linear.LinearModel` on the template's topology,
            for ``fill="model"`` and for the fine stage's ``model_prior`` start.
        landmark_weight: None makes the given landmarks hard constraints of the final LB
            projection (each ends within a small fraction of a millimetre of its scan position);
            a number makes them soft, with this weight against 1 for a scan constraint (0: not
            constrained, as before landmarks were enforced).
        qc_limits: overrides of :data:`torchcranio.registration.qc.QC_LIMITS` for the
            ``passed`` / ``failures`` verdict in ``res.qc``.
        fine: run the final fine stage after the LB projection (non-rigid ICP with decreasing
            stiffness, :func:`torchcranio.registration.fine.fine_fit`): True, False, or a
            mapping of its options (``schedule``, ``iterations``, ``gp_prior``, ...). Over 20
            fresh synthetic subjects (``benchmarks/registration_accuracy.py``, seeds 1000-1019,
            ``cpd_lb``, 12 landmarks) it takes the median true correspondence error from 3.9 to
            1.5 mm (1.2 mm with ``gp_prior=True``, a Gaussian-process point-to-plane start:
            :func:`torchcranio.registration.fine.fine_stage`, opt-in, mixed on a dense
            template). ``model_prior=True`` starts it from a fit of ``model`` instead
            (:func:`torchcranio.registration.model_plane.model_plane_fit`). On by default;
            its result does not depend on the number of torch threads (to about 1e-12 mm).
        units: the scans' length unit, "mm", "cm" or "m"; None reads it from each scan's size
            against the template's (:func:`~torchcranio.registration.placement.unit_factor`).
            Scans and their landmarks are converted to millimetres, and so is the result
            (``qc["scan_to_mm"]`` is the factor).
        progress: a progress bar over the scans of a batch (tqdm on stderr): None shows it
            when stderr is a terminal, False never.
        method_keywords: deprecated: the method's options as flat keywords (``beta``,
            ``lam``, ``w``, ``max_points``, ``low_rank``, ``seed``, ``adapt``, ``gp_fit``,
            ``parts``, ``adapt_stiffness``, ``max_loops``, ``icpd_tol``, ``icpd_hysteresis``,
            ``warm_start``, ``trim``, ``cpd_nonrigid``) beside a method name; they warn
            (DeprecationWarning) and give the same result as the dataclass. Keywords another
            method takes are ignored.

    Returns:
        A :class:`RegistrationResult` for one scan, a :class:`RegistrationBatch` for several.

    Example:
        >>> tpl = torchcranio.synthetic.head_template(resolution=12)
        >>> res = register(tpl, scan)                 # landmarks from tpl / scan .landmarks
        >>> res.vertices.shape, "nearest_point_error" in res.qc   # and res.timings (s)
        (torch.Size([1423, 3]), True)
    """
    from torchcranio.registration._preflight import OPTION_CHECKS

    # The method and its options as one checked instance (flat keywords warn).
    method_opts = resolve_method(method, method_keywords)
    method = method_opts.name
    if not lb_stiffness > 0:
        raise ParameterError(f"lb_stiffness: expected a positive number, got {lb_stiffness}")
    if project_onto not in ("surface", "vertices"):
        raise ParameterError(
            f"project_onto: expected 'surface' or 'vertices', got {project_onto!r}"
        )
    for key, value in (
        ("template_region", template_region),
        ("fill", fill),
        ("model", model),
        ("landmark_weight", landmark_weight),
        ("qc_limits", qc_limits),
    ):
        OPTION_CHECKS[key](key, value)
    if fill == "model" and model is None:
        raise ParameterError("fill='model' needs model= (a LinearModel on the template topology)")
    OPTION_CHECKS["fine"]("fine", fine)
    if fine is not False:
        from torchcranio.registration.fine import check_stage_options

        check_stage_options(fine, model)
    tpl = as_mesh(_faces_first(template), "template")
    if model is not None and model.mean.reshape(-1, 3).shape[0] != tpl.n_vertices:
        raise ShapeError(
            f"model: {model.mean.reshape(-1, 3).shape[0]} vertices, the template has "
            f"{tpl.n_vertices} (fill='model' and the fine stage's model_prior need the "
            "template's topology)"
        )
    opts = {
        **method_opts.register_options(),
        "lb_stiffness": lb_stiffness,
        "max_distance": max_distance,
        "project_onto": project_onto,
        "template_region": template_region,
        "fill": fill,
        "model": model,
        "landmark_weight": landmark_weight,
        "qc_limits": qc_limits,
        "fine": fine,
    }

    single = _is_single_scan(scan)
    scans = [scan] if single else list(scan)
    if single:
        lm_list = [scan_landmarks]
    elif scan_landmarks is None:
        lm_list = [None] * len(scans)
    else:
        lm_list = list(scan_landmarks)
        if len(lm_list) != len(scans):
            raise ShapeError(
                f"scan_landmarks: expected one entry per scan ({len(scans)}), got {len(lm_list)}"
            )
    out = RegistrationBatch()
    bar = progress_bar(len(scans), "register", "scan", False if single else progress)
    for k, (obj, lm) in enumerate(zip(scans, lm_list)):
        clock = _Clock()
        name = "scan" if single else f"scan[{k}]"
        sc = _read_scan(obj, name)
        check_landmark_mapping(template_landmarks, lm, name)
        ids, pos, names = _template_landmarks(tpl, sc, template_landmarks, lm)
        check_scan_and_landmarks(tpl, sc.points, sc.triangles, ids, pos, name)
        to_mm = unit_factor(tpl.vertices, sc.points, units, name)
        sc.points, pos = sc.points * to_mm, None if pos is None else pos * to_mm
        clock.lap("input")
        out.append(_register_one(tpl, sc, ids, pos, names, method, opts, clock))
        out[-1].qc["scan_to_mm"] = to_mm
        bar.update()
    bar.close()
    return out[0] if single else out
