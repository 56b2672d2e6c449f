"""The coarse stages of :func:`~torchcranio.registration.register`, before the LB projection.

The global similarity (from landmarks, or the landmark-free placement), then one method's
coarse deformation: ICPD with its adaptive template (thesis §4.3), CPD affine and nonrigid
(Appendix B) or symmetry-aware CPD (§5.2); on a partial scan, only the supported vertices are
fitted and the others continue the deformation smoothly.
"""

from __future__ import annotations

import time
from typing import Any

import torch

from torchcranio.errors import DegenerateInputError, MeshError, ParameterError
from torchcranio.registration._fit import facing_subset, random_subset
from torchcranio.registration._scan_input import _Scan
from torchcranio.structures import Mesh


class _Clock:
    def __init__(self) -> None:
        self.timings: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings[stage] = self.timings.get(stage, 0.0) + now - self._t
        self._t = now


def _similarity(
    template: torch.Tensor, ids: torch.Tensor, pos: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    from torchcranio.geometry.procrustes import procrustes

    if ids.numel() < 3:
        raise ParameterError(
            f"landmarks: a similarity alignment needs at least 3 landmarks, got {ids.numel()}"
        )
    R, s, t = procrustes(template[ids], pos, scale=True)
    return R.to(template.dtype), torch.as_tensor(s, dtype=template.dtype), t.to(template.dtype)


def _rigid_without_landmarks(
    template: Mesh, points: torch.Tensor, opts: dict[str, Any]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """Similarity ``(R, s, t)`` and its placement score, template to a scan in any pose.

    The landmark-free placement (placement.py). With ``template_region`` given, only that part
    of the template is placed: a face-only scan scored against the whole head can fit its back
    as well as its face (a smooth convex cap either way), and the region says which one the
    scan shows.
    """
    from torchcranio.registration.placement import place

    v = _placed_part(template, opts)
    n_final = opts["max_points"] or points.shape[0]
    R, s, t, score = place(
        v, points.to(v.dtype), final_points=n_final, seed=opts["seed"],
        rim=_placed_rim(template, opts), cover=_placed_open(template, opts),
    )  # fmt: skip
    return R.to(v.dtype), s.to(v.dtype), t.to(v.dtype), score


def _placed_part(template: Mesh, opts: dict[str, Any]) -> torch.Tensor:
    """The template vertices the landmark-free placement places: (V', 3), ``template_region``'s."""
    from torchcranio.registration.partial import region_mask

    v = template.vertices
    if opts["template_region"] is not None:
        v = v[region_mask(template, opts["template_region"])]
    return v


def _placed_rim(template: Mesh, opts: dict[str, Any]) -> torch.Tensor:
    """(V',) bool: the vertices of :func:`_placed_part` on its boundary (its triangles' edges).

    A ``template_region``'s own edge counts: the scan beyond it is not the region's.
    """
    from torchcranio.metrics.two_sided import boundary_vertices

    keep, f = _placed_triangles(template, opts)
    rim = boundary_vertices(f, template.vertices.shape[0])
    return rim if keep is None else rim[keep]


def _placed_open(template: Mesh, opts: dict[str, Any]) -> bool:
    """Whether :func:`_placed_part` is an open patch (a face), which the scan shows whole.

    A closed head may meet a scan of part of it (a face-only scan); an open patch, a face
    template or a face ``template_region``, is met by a scan of at least that much, and the
    placement scores it from both sides (``placement.place(..., cover=True)``).
    """
    from torchcranio.registration._retry import MAX_OPENNESS, openness

    return openness(template.vertices, _placed_triangles(template, opts)[1]) >= MAX_OPENNESS


def _placed_triangles(
    template: Mesh, opts: dict[str, Any]
) -> tuple[torch.Tensor | None, torch.Tensor]:
    """The ``template_region`` vertex mask (None: the whole template) and its own triangles.

    The triangles index the whole template's vertices; a region's are those with all three
    corners in it, so that its own edge is a boundary.
    """
    from torchcranio.registration.partial import region_mask

    if opts["template_region"] is None:
        return None, template.triangles
    keep = region_mask(template, opts["template_region"])
    return keep, template.triangles[keep[template.triangles].all(1)]


def _coarse_icpd(
    template: Mesh,
    x: torch.Tensor,
    aligned: torch.Tensor,
    fit: torch.Tensor | None,
    lm_ids: torch.Tensor | None,
    lm_pos: torch.Tensor | None,
    lm_names: list[str] | None,
    opts: dict[str, Any],
    stages: dict[str, torch.Tensor],
    qc: dict[str, float],
    clock: _Clock,
) -> torch.Tensor:
    """Run ICPD's coarse stage (adaptive template, GP fit, ICPD); return (V, 3) vertices."""
    from torchcranio.registration.adaptive_template import (
        adaptive_template,
        part_landmarks,
        posterior_template,
    )
    from torchcranio.registration.gpmm import gp_fit, template_basis
    from torchcranio.registration.icpd import icpd

    v0 = template.vertices
    start = aligned
    if opts["adapt"] == "lb" and lm_ids is not None and template.regions:
        if lm_names is not None:
            parts = part_landmarks(lm_names, opts["parts"])
        else:  # names unknown: a part is placed by the landmarks lying in its region
            parts = {}
            for part in opts["parts"] or ():
                if part in template.regions:
                    inside = torch.isin(lm_ids, template.regions[part])
                    parts[part] = inside.nonzero()[:, 0].tolist()
        start = adaptive_template(
            aligned,
            template.triangles,
            template.regions,
            lm_ids,
            lm_pos,
            parts,
            stiffness=opts["adapt_stiffness"],
        ).vertices
        stages["adapted"] = start
        clock.lap("adapt")
    if opts["adapt"] == "posterior" and lm_ids is not None:  # eq. 4.2-4.3
        start = posterior_template(aligned, lm_ids, lm_pos, template.regions).vertices
        stages["adapted"] = start
        clock.lap("adapt")
    if opts["gp_fit"]:  # GP coefficients fitted to the scan, before ICPD and LB
        basis = template_basis(v0, template.regions)
        start = gp_fit(start, x, basis, lm_ids, lm_pos).vertices
        stages["gp_fit"] = start
        clock.lap("gp_fit")
    res = icpd(
        start if fit is None else start[fit],
        x,
        max_iter=opts["max_loops"],
        tol=opts["icpd_tol"],
        hysteresis=opts["icpd_hysteresis"],
        warm_start=opts["warm_start"],
        beta=opts["beta"],
        lam=opts["lam"],
        w=opts["w"],
        trim=opts["trim"],
        low_rank=opts["low_rank"],
        max_points=opts["max_points"],
        seed=opts["seed"],
    )
    deformed = _continue(start, res.points, template.triangles, fit)
    qc["loops"] = float(res.loops)
    qc["changed_fraction"] = res.changed[-1] / (v0.shape[0] if fit is None else int(fit.sum()))
    clock.lap("icpd")
    return deformed


def _coarse_cpd_lb(
    template: Mesh,
    x: torch.Tensor,
    aligned: torch.Tensor,
    fit: torch.Tensor | None,
    opts: dict[str, Any],
    qc: dict[str, float],
    clock: _Clock,
) -> torch.Tensor:
    """Run CPD-LB's coarse stage (CPD affine, then nonrigid); return (V, 3) vertices."""
    from torchcranio.registration import cpd

    v0 = template.vertices
    g = torch.Generator().manual_seed(opts["seed"])
    a = random_subset(v0.shape[0], opts["max_points"], g)
    if fit is not None:  # CPD's source: supported vertices only
        ids = fit.nonzero()[:, 0]
        pick = random_subset(ids.numel(), opts["max_points"], g)
        a = ids if pick is None else ids[pick]
    b = None if a is None else facing_subset(aligned[a], x)
    res = cpd.affine(aligned if a is None else aligned[a], x if b is None else x[b], w=opts["w"])
    deformed = (res.points if a is None else res.transform(aligned)).to(v0.dtype)
    deformed = _continue(aligned, deformed, template.triangles, fit, full=True)
    qc["iterations"] = float(res.iterations)
    clock.lap("cpd_affine")
    if opts["cpd_nonrigid"]:
        # Appendix B, step 5: CPD-nonrigid refines the affine fit before the projection.
        src = deformed if a is None else deformed[a]
        low_rank = opts["low_rank"]
        res = cpd.nonrigid(
            src,
            x if b is None else x[b],
            beta=opts["beta"],
            lam=opts["lam"],
            w=opts["w"],
            low_rank=None if low_rank is None else min(low_rank, src.shape[0] - 1),
        )
        moved = (res.points if a is None else res.transform(deformed)).to(v0.dtype)
        deformed = _continue(deformed, moved, template.triangles, fit, full=True)
        clock.lap("cpd_nonrigid")
    return deformed


def _coarse_sacpd(
    template: Mesh,
    x: torch.Tensor,
    similarity: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    fit: torch.Tensor | None,
    opts: dict[str, Any],
    stages: dict[str, torch.Tensor],
    qc: dict[str, float],
    clock: _Clock,
) -> torch.Tensor:
    """Run SA-CPD in the template's frame; return the (V, 3) vertices in the scan's frame."""
    from torchcranio.registration.sacpd import sacpd

    v0 = template.vertices
    R, s, t = similarity
    if template.sym is None:
        raise MeshError("method='sacpd_lb': the template has no .sym (mirror permutation)")
    # The data go to the template's frame (symmetry plane x = 0); the template keeps it.
    x_t = ((x - t) @ R) / s
    sym, sub = template.sym, None
    if fit is not None:  # a subset closed under the mirror pairs, re-indexed
        from torchcranio.registration.partial import symmetric_closure

        keep = symmetric_closure(fit, template.sym)
        sub = keep.nonzero()[:, 0]
        new = torch.full((v0.shape[0],), -1, dtype=torch.long)
        new[sub] = torch.arange(sub.numel())
        sym = new[template.sym[sub]]
    res = sacpd(
        v0 if sub is None else v0[sub],
        x_t,
        sym,
        w=opts["w"],
        beta=opts["beta"],
        lam=opts["lam"],
        max_points=opts["max_points"],
        trim=opts["trim"],
        low_rank=opts["low_rank"],
        seed=opts["seed"],
    )
    points = res.points
    if sub is not None:  # the rest continued in the template's frame: still symmetric
        keep_sub = torch.zeros_like(fit)
        keep_sub[sub] = True
        points = _continue(v0, points, template.triangles, keep_sub)
    stages["symmetric"] = points
    on_target = points @ res.R.transpose(-1, -2) + res.t.unsqueeze(-2)
    deformed = s * on_target @ R.T + t
    qc["iterations"] = float(res.iterations[0])
    clock.lap("sacpd")
    return deformed


def _coarse_support(template: Mesh, aligned: torch.Tensor, scan: _Scan, opts: dict) -> torch.Tensor:
    """(V,) bool: the vertices the scan supports after the similarity alignment.

    When ``template_region`` is given, that region instead.
    """
    from torchcranio.registration.partial import region_mask, support_mask

    if opts["template_region"] is not None:
        return region_mask(template, opts["template_region"])
    mask = support_mask(aligned, template.triangles, scan.points.to(aligned.dtype), scan.triangles)
    if int(mask.sum()) < 10 and opts["fill"] is not None:
        raise DegenerateInputError(
            f"the scan supports {int(mask.sum())} of {template.n_vertices} template vertices "
            "after the similarity alignment: the template and scan do not overlap (landmarks, "
            "pose or units?)"
        )
    return mask


def _fine_support(
    template: Mesh,
    deformed: torch.Tensor,
    aligned: torch.Tensor,
    scan: _Scan,
    support: torch.Tensor,
    opts: dict,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The observed mask after the coarse stage, and the deformed template.

    In the template, the vertices that lost their support are continued again (fill given). Without
    a fill the mask is the coarse stage's: after every vertex was pulled onto the scan, distance
    tells nothing.
    """
    from torchcranio.registration.partial import support_mask

    if opts["fill"] is None:
        return support, deformed
    observed = support_mask(
        deformed, template.triangles, scan.points.to(deformed.dtype), scan.triangles, stage="fine"
    )
    observed &= support
    if int(observed.sum()) < 10:  # the coarse stage's support is the better guess
        observed = support.clone()
    if not bool(observed.all()):
        deformed = _continue(aligned, deformed, template.triangles, observed, full=True)
    if opts["fill"] == "model" and not bool(observed.all()):
        from torchcranio.registration.partial import model_fill

        deformed = model_fill(deformed, template.triangles, observed, opts["model"])
    return observed, deformed


def _continue(
    rest: torch.Tensor,
    moved: torch.Tensor,
    triangles: torch.Tensor,
    fit: torch.Tensor | None,
    full: bool = False,
) -> torch.Tensor:
    """``moved`` with the vertices outside ``fit`` continued smoothly from ``rest``.

    ``moved`` holds the fitted vertices only, or all when ``full``
    (:func:`~torchcranio.registration.partial.continue_deformation`); ``moved`` itself when nothing
    was left out.
    """
    if fit is None:
        return moved
    from torchcranio.registration.partial import continue_deformation

    if not full:
        whole = rest.clone()
        whole[fit] = moved.to(rest.dtype)
        moved = whole
    return continue_deformation(rest, moved, triangles, fit)
