"""A final fine stage in the manner of non-rigid ICP (Amberg, Romdhani & Vetter, CVPR 2007).

The coarse stages (ICPD, CPD-LB, SA-CPD, each followed by the LB projection of thesis §4.3.3)
leave the template on the scan but short of tips and rims (nose tip, alae, lips), and free to
slide along smooth, featureless parts (cranium, neck). This stage refines the vertices X (V, 3)
by a sequence of sparse least-squares problems, one per (stiffness, iteration) of a schedule::

    α² ‖L (X − R)‖²                      stiffness: the deformation from the reference R is
                                          smooth (L the cotangent Laplacian of R, Kronecker-
                                          expanded to the three coordinates)
  + Σ_i w_i (n_iᵀ (x_i − c_i))²          point-to-plane: template vertex i to its closest scan
                                          point c_i, along the scan's normal n_i there
  + Σ_j w_j (n_jᵀ (Σ_k b_jk x_k − q_j))² the other side: scan point q_j to its closest point on
                                          the template (barycentric b_j in a template triangle),
                                          which is what reaches tips and rims
  + μ Σ_i w_i ‖x_i − c_i‖²               a little point-to-point, as in Amberg's data term
  + γ Σ_i ‖T_i (x_i − h_i)‖²             the sliding hold: motion tangent to the surface (T_i =
                                          I − n_i n_iᵀ) away from the held positions h_i
  + β Σ_l ‖x_l − p_l‖²                   landmarks

The stiffness α decreases over the schedule, as in Amberg et al.: the first, stiff steps move
the whole template as a smooth deformation of R, so that a cranium that the coarse stage left
slid along the scan is put back where the smooth deformation from the landmarks and the
features puts it (the point-to-plane data term exerts no tangential force); the later, soft
steps reach the tips. The tangential hold (positions h: the result of the first stages) is
optional and off by default: on the synthetic population it kept some of the slide that the
stiff stages had not yet undone, and measured worse than the stiffness term alone. Each step is
one point-to-plane solve over the 3V unknowns by conjugate gradients, preconditioned with a
sparse Cholesky factorisation of the per-vertex (V, V) normal matrix. That factorisation is the
costliest part of a step; it is made at the first step of each stiffness and reused by the next
ones (a preconditioner need not be exact: the solve still meets its tolerance).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
import torch

from torchcranio._checks import as_tensor, check_point_set, check_triangles
from torchcranio.errors import ParameterError
from torchcranio.registration._fine_checks import (
    _check_landmarks,
    _check_observed,
    _check_options,
    _check_reference,
    _check_target,
    _cut,
)
from torchcranio.registration._fine_system import (
    SurfaceIndex,
    _Assembly,
    _boundary_vertices,
    _kron3,
    _on_boundary,
    _pcg,
    _unit,
    _vertex_normals,
)

__all__ = [
    "DEFAULT_SCHEDULE",
    "GP_NOISE",
    "GP_NOISE_VERTICES",
    "OPEN_SCHEDULE",
    "STAGE_SCHEDULE",
    "FineFit",
    "check_stage_options",
    "fine_fit",
    "fine_stage",
    "flipped_triangles",
]

# Stiffness α per stage (dimensionless: L holds cotangent weights, so L·X is in millimetres).
# Measured on the synthetic population (benchmarks/registration_accuracy.py).
DEFAULT_SCHEDULE: tuple[float, ...] = (30.0, 10.0, 3.0, 1.0)
# The default of fine_stage() for an open template (a face patch; _retry.closed_template false):
# one softer stage more brings the tips and rims of a real face onto its scan (scan → surface
# p95 0.4-0.6 mm against 0.8-1.0 mm) and lowers its true correspondence error (the 12 real
# faces of benchmarks/real_faces.py: median over the 132 pairs 1.44 against 1.51 mm). A closed
# head keeps DEFAULT_SCHEDULE: its landmark-free check (_retry.py) is calibrated on that
# schedule's fit, and the softer stage fitted a head placed back to front closely enough to
# pass it; with landmarks it changed the synthetic heads' error by under 0.05 mm.
OPEN_SCHEDULE: tuple[float, ...] = (30.0, 10.0, 3.0, 1.0, 0.3)


class FineFit(NamedTuple):
    """Result of :func:`fine_fit`.

    Attributes:
        vertices: (V, 3) refined vertices, millimetres.
        flipped: (F,) bool, triangles whose normal turned by more than 90° from the reference's.
        history: one dict per solve: ``stiffness``, ``pairs`` (template → scan pairs kept),
            ``reverse_pairs`` (scan → template), ``distance`` (mean template → scan distance of
            the kept pairs, millimetres, before the solve), ``moved`` (mean vertex motion,
            millimetres), ``cg_steps`` (conjugate-gradient steps of the solve).
        seconds: wall-clock time of the whole fit.
    """

    vertices: torch.Tensor
    flipped: torch.Tensor
    history: list[dict[str, float]]
    seconds: float


def flipped_triangles(vertices: Any, reference: Any, triangles: Any) -> torch.Tensor:
    """Triangles whose normal points against the reference's normal (a fold).

    Args:
        vertices: (V, 3) float tensor, the deformed mesh.
        reference: (V, 3) float tensor, the same mesh before deformation.
        triangles: (F, 3) int64.

    Returns:
        (F,) bool.
    """
    from torchcranio.geometry import face_normals

    a = face_normals(as_tensor(vertices, "vertices").double(), triangles, normalized=False)
    b = face_normals(as_tensor(reference, "reference").double(), triangles, normalized=False)
    return (a * b).sum(-1) < 0


class _Scan(NamedTuple):
    """The scan side of the fit, fixed over its steps."""

    points: np.ndarray  # (N, 3)
    triangles: np.ndarray | None  # (F', 3), None for a point cloud
    normals: np.ndarray | None  # (N, 3) vertex normals
    reverse: np.ndarray | None  # ids of the scan points of the scan → template term
    index: SurfaceIndex | None  # closest points on the scan


def _scan_side(
    x: torch.Tensor, ft: torch.Tensor | None, max_points: int | None, seed: int
) -> _Scan:
    """Normals, reverse-term points and a search index of the scan (N, 3), (F', 3)."""
    x_np = x.numpy()
    if ft is None:
        return _Scan(x_np, None, None, None, None)
    ft_np = ft.numpy()
    on_surface = np.zeros(x_np.shape[0], bool)
    on_surface[ft_np.ravel()] = True
    # Scan points on the scan's boundary have no reliable closest point on the template.
    pool = np.flatnonzero(on_surface & ~_boundary_vertices(ft_np, x_np.shape[0]))
    if max_points is not None and pool.size > max_points:
        rng = np.random.default_rng(seed)
        pool = np.sort(rng.choice(pool, max_points, replace=False))
    return _Scan(x_np, ft_np, _vertex_normals(x_np, ft_np), pool, SurfaceIndex(x_np, ft_np))


class _Gates(NamedTuple):
    """Which closest-point pairs a step keeps."""

    max_distance: float | None
    floor: float  # the smallest distance cut-off, millimetres
    cos_max: float  # the smallest cosine between the two normals
    observed: np.ndarray | None  # (V,) bool


def _forward_pairs(
    cur: np.ndarray, tpl_n: np.ndarray, scan: _Scan, gates: _Gates
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Template → scan pairs kept.

    Returns:
        vertex ids (K,), targets (K, 3), normals (K, 3), and every vertex's distance (V,).
    """
    if scan.index is not None:
        d, c, tri, bary = scan.index.query(cur)
        # The scan's vertex normals blended at the closest point: continuous where the closest
        # point crosses an edge (a face normal jumps there, and a 1e-11 mm change of the input
        # could then move the result by a tenth of a millimetre).
        n = _unit((scan.normals[scan.triangles[tri]] * bary[:, :, None]).sum(1))
    else:
        from torchcranio.geometry import nearest_neighbours

        nn = nearest_neighbours(torch.from_numpy(cur), torch.from_numpy(scan.points))
        c, d, n = scan.points[nn.index.numpy()], nn.distance.numpy(), tpl_n
    ok = (d <= _cut(d, gates.max_distance, gates.floor)) & ((n * tpl_n).sum(1) >= gates.cos_max)
    if gates.observed is not None:
        ok &= gates.observed
    ids = np.flatnonzero(ok)
    return ids, c[ids], n[ids], d


def _reverse_pairs(
    cur: np.ndarray, fnp: np.ndarray, tpl_n: np.ndarray, scan: _Scan, boundary: np.ndarray,
    gates: _Gates,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Scan → template pairs kept.

    Returns:
        triangles (K, 3), barycentrics (K, 3), points on the template (K, 3), scan points (K, 3)
        and their normals (K, 3).
    """
    q = scan.points[scan.reverse]
    bd, p, tri_id, bary = SurfaceIndex(cur, fnp).query(q)
    tri = fnp[tri_id]
    tn = _unit((tpl_n[tri] * bary[:, :, None]).sum(1))
    qn = scan.normals[scan.reverse]
    good = (bd <= _cut(bd, gates.max_distance, gates.floor)) & ((tn * qn).sum(1) >= gates.cos_max)
    # Scan points closest to the template's boundary (its neck cut) are dropped.
    good &= ~_on_boundary(bary, tri, boundary)
    if gates.observed is not None:
        good &= gates.observed[tri].all(1)
    g = np.flatnonzero(good)
    return tri[g], bary[g], p[g], q[g], qn[g]


class _Stiffness(NamedTuple):
    """The stiffness term's matrices: LᵀL (V, V) and LᵀL·R, and their 3V forms."""

    ltl: sp.csr_matrix
    ltl_ref: np.ndarray  # (V, 3)
    ltl3: sp.csr_matrix | None
    ltl3_ref: np.ndarray | None  # (3V,)


def _stiffness(ref: torch.Tensor, f: torch.Tensor, plane: bool) -> _Stiffness:
    from torchcranio.geometry import cotangent_laplacian, to_scipy_sparse

    lap = to_scipy_sparse(cotangent_laplacian(ref, f), "csr")
    ltl = (lap.T @ lap).tocsr()
    ref_np = ref.numpy()
    ltl3 = _kron3(ltl) if plane else None
    return _Stiffness(ltl, ltl @ ref_np, ltl3, None if ltl3 is None else ltl3 @ ref_np.reshape(-1))


def _solve(
    asm: _Assembly, alpha: float, stiff: _Stiffness, factor: Any, backend: str, cg_tol: float
) -> tuple[np.ndarray, int, Any]:
    """One step's (V, 3) solution, its conjugate-gradient steps and the preconditioner used.

    ``factor``: a factorisation of an earlier step of the same stiffness to precondition with
    (point-to-plane steps only), or None to factorise this step's per-vertex normal matrix.
    """
    from torchcranio.geometry.sparse_solve import SparseFactor

    S, C, W = asm.build()
    n_v = S.shape[1]
    # The per-vertex normal matrix α² LᵀL + SᵀWS: its solution starts the point-to-plane
    # solve and its factor preconditions it.
    StW1 = S.T.multiply(W.numpy()).tocsr()
    rhs1 = alpha * alpha * stiff.ltl_ref + StW1 @ C.numpy()
    if factor is None or stiff.ltl3 is None:
        factor = SparseFactor((alpha * alpha * stiff.ltl + StW1 @ S).tocsc(), backend)
    new_np = factor.solve(rhs1)
    if stiff.ltl3 is None:
        return new_np, 0, factor
    # Exact point-to-plane over the 3V coordinates by conjugate gradients; the per-vertex
    # factor (whose normal matrix bounds this one) preconditions it.
    S3, C3, W3 = asm.build3()
    StW = S3.T.multiply(W3).tocsr()
    A3 = (alpha * alpha * stiff.ltl3 + StW @ S3).tocsr()
    b3 = alpha * alpha * stiff.ltl3_ref + StW @ C3

    def precondition(r: np.ndarray) -> np.ndarray:
        return factor.solve(r.reshape(n_v, 3)).reshape(-1)

    x3, steps = _pcg(A3, b3, new_np.reshape(-1), precondition, cg_tol, 200)
    return x3.reshape(n_v, 3), steps, factor


def fine_fit(
    vertices: Any,
    triangles: Any,
    target_points: Any,
    target_triangles: Any = None,
    landmark_ids: Any = None,
    landmark_targets: Any = None,
    *,
    reference: Any = None,
    schedule: Sequence[float] = DEFAULT_SCHEDULE,
    iterations: int = 2,
    landmark_weight: float = 100.0,
    point_weight: float = 0.1,
    hold: float = 0.0,
    hold_after: int = 1,
    two_sided: bool = True,
    max_distance: float | None = None,
    max_angle: float = 60.0,
    max_reverse_points: int | None = 20000,
    affine_reference: bool = True,
    step: str = "plane",
    cg_tol: float = 1e-5,
    seed: int = 0,
    observed: Any = None,
) -> FineFit:
    """Refine a registered template towards a scan, non-rigid ICP style (see the module text).

    Args:
        vertices: (V, 3) float tensor, millimetres: the template after the coarse stages, in
            the scan's frame (the starting point and the source of the first closest points).
        triangles: (F, 3) int64 template triangles.
        target_points: (N, 3) float tensor, millimetres: the scan's points.
        target_triangles: optional (F', 3) int64 scan triangles. With them, closest points are
            on the scan's surface and normals are the scan's; a bare point cloud uses its
            nearest points and the template's normals, and no scan → template term.
        landmark_ids: optional (L,) int64 template vertex ids.
        landmark_targets: (L, 3) float tensor, millimetres, their positions on the scan.
        reference: (V, 3) the shape whose smooth deformation is sought (e.g. the similarity-
            aligned or adaptive template); default ``vertices``. Its Laplacian is the stiffness
            term's L and its normals decide which triangles count as flipped.
        schedule: decreasing stiffnesses α, one stage each.
        iterations: closest-point updates (solves) per stage.
        landmark_weight: β, relative to a data term of weight 1.
        point_weight: μ, the share of point-to-point in the data term.
        hold: γ, the weight of the sliding hold (0 turns it off).
        hold_after: the hold starts after this many stages, holding the positions reached by
            then (0: it holds the input ``vertices`` from the first stage).
        two_sided: add the scan → template term (needs ``target_triangles``).
        max_distance: pairs further apart than this (millimetres) are dropped; default 3 × the
            median pair distance of each step, at least the template's median edge length.
        max_angle: pairs whose normals differ by more than this (degrees) are dropped.
        max_reverse_points: at most this many scan points enter the scan → template term
            (a fixed random subset, ``seed``); None uses all.
        affine_reference: first move ``reference`` by the affine map that best fits it to
            ``vertices`` (least squares), so that a global scale or shear between the two costs
            no stiffness.
        step: "plane": exact point-to-plane rows over the 3V coordinates, solved by conjugate
            gradients preconditioned with the per-vertex factorisation; "normal": each data
            pair pulls its vertex to the target's tangent plane along the normal from where it
            is now (a normal-projection step: one (V, V) solve, no conjugate gradients, but a
            slide is undone only slowly, since the tangential position is held each step).
        cg_tol: relative residual at which the conjugate gradients stop.
        seed: seed of that subset.
        observed: optional (V,) bool, the vertices the scan supports
            (:mod:`torchcranio.registration.partial`): only they take template → scan pairs,
            and only scan points closest to a triangle of them take scan → template pairs; the
            others follow by the stiffness term. None: every vertex.

    Returns:
        :class:`FineFit` ``(vertices, flipped, history, seconds)``.

    Raises:
        ShapeError / ParameterError: inputs of the wrong shape, a bad schedule or weight.

    Example:
        >>> names = list(scan.landmarks)
        >>> ids = torch.tensor([tpl.landmarks[n] for n in names])
        >>> scan_landmarks = torch.stack([scan.landmarks[n] for n in names])
        >>> out = fine_fit(v, tpl.triangles, scan.vertices, scan.triangles,
        ...                ids, scan_landmarks, reference=v)
        >>> out.vertices.shape, int(out.flipped.sum())
        (torch.Size([1423, 3]), 0)
    """
    from torchcranio.geometry.sparse_solve import have_cholespy

    start = time.perf_counter()
    v = check_point_set(vertices, "vertices", dims=(3,)).double()
    n_v = v.shape[0]
    f = check_triangles(triangles, n_v)
    x, ft = _check_target(target_points, target_triangles)
    ref = _check_reference(reference, v, affine_reference)
    alphas = _check_options(
        schedule, landmark_weight, point_weight, hold, iterations, max_angle, step, max_distance,
    )  # fmt: skip
    lm_ids, lm_pos = _check_landmarks(landmark_ids, landmark_targets, n_v)
    fnp = f.numpy()
    stiff = _stiffness(ref, f, step == "plane")
    backend = "cholespy" if have_cholespy() else "splu"
    edge = (ref[f[:, [1, 2, 0]]] - ref[f]).norm(dim=-1)
    gates = _Gates(
        max_distance, float(edge.median()), math.cos(math.radians(float(max_angle))),
        _check_observed(observed, n_v),
    )  # fmt: skip
    boundary = _boundary_vertices(fnp, n_v)
    scan = _scan_side(x, ft, max_reverse_points, seed)
    current = v.numpy().copy()
    held: np.ndarray | None = current.copy() if hold_after == 0 else None
    history: list[dict[str, float]] = []
    asm = _Assembly(n_v, step == "plane")
    for stage, alpha in enumerate(alphas):
        if held is None and stage == hold_after:
            held = current.copy()
        factor = None
        for _ in range(iterations):
            tpl_n = _vertex_normals(current, fnp)
            asm.clear()
            ids, c, n, d = _forward_pairs(current, tpl_n, scan, gates)
            one = np.ones((ids.size, 1))
            asm.data(ids[:, None], one, current[ids], c, n, 1.0, float(point_weight))
            n_rev = 0
            if two_sided and scan.index is not None:
                tri, bary, p, q, qn = _reverse_pairs(current, fnp, tpl_n, scan, boundary, gates)
                n_rev = tri.shape[0]
                # Weighted so that the two directions count alike per point.
                asm.data(tri, bary, p, q, qn, ids.size / max(n_rev, 1), 0.0)
            if held is not None and hold > 0:
                asm.hold(np.arange(n_v), current, held, tpl_n, float(hold))
            if lm_ids is not None and landmark_weight > 0:
                asm.points(lm_ids.numpy(), lm_pos.numpy(), float(landmark_weight))
            if asm.empty:  # nothing pairs or holds: the stiffness alone keeps the surface
                break
            new, cg_steps, factor = _solve(asm, alpha, stiff, factor, backend, cg_tol)
            moved = float(np.linalg.norm(new - current, axis=1).mean())
            history.append(
                {
                    "stiffness": alpha,
                    "pairs": float(ids.size),
                    "reverse_pairs": float(n_rev),
                    "distance": float(d[ids].mean()) if ids.size else float("nan"),
                    "moved": moved,
                    "cg_steps": float(cg_steps),
                }
            )
            current = np.ascontiguousarray(new)
    final = torch.from_numpy(current)
    out = final.to(as_tensor(vertices, "vertices").dtype)
    return FineFit(out, flipped_triangles(final, ref, f), history, time.perf_counter() - start)


# The schedule fine_stage() runs after the GP start (gp_prior=True): with the template already
# near the scan, the stiffest stage of DEFAULT_SCHEDULE cost time and accuracy at 1 423 vertices
# (tuning seeds 3000-3019: median / worst subject 1.00 / 1.55 mm with this schedule, 1.11 /
# 1.71 mm with DEFAULT_SCHEDULE).
STAGE_SCHEDULE: tuple[float, ...] = (10.0, 3.0, 1.0)

# The GP start's variance of a point-to-plane pair (mm², gp_plane_fit's ``noise``) on a template
# of GP_NOISE_VERTICES vertices, where it was tuned (seeds 3000-3019). A template of V vertices
# has about V pairs: fit with a fixed per-pair variance, a denser template's data term outweighs
# the same prior V / GP_NOISE_VERTICES times over and the fit follows closest points that the
# prior would have corrected (most of the GP start's deficit at 10 101 vertices). The variance
# is scaled by V / GP_NOISE_VERTICES, so that the data term counts per unit of surface area, the
# same at every resolution. Tuning seeds 3000-3004 at 10 101 vertices (12 landmarks; median /
# worst subject, mm): GP start alone 0.99 / 1.03 scaled, 1.29 / 1.44 unscaled; after the fine
# stage 0.83 / 0.99 scaled, 0.85 / 1.19 unscaled, 1.18 / 1.52 without the GP start (26
# landmarks: 0.71 / 0.88, 0.81 / 0.90, 0.80 / 1.07); at 3 950 vertices 0.82 / 1.22, 0.86 / 1.24,
# 1.08 / 1.33. Rank 200 instead of 100 gave 0.82 / 0.94 at 10 101 (not adopted: the basis costs
# twice as much); pair variances 2 and 8 instead of 4 gave 0.83 / 1.01 and 0.83 / 1.02.
GP_NOISE: float = 4.0
GP_NOISE_VERTICES: int = 1423


def fine_stage(
    vertices: torch.Tensor,
    template: Any,
    points: torch.Tensor,
    triangles: torch.Tensor | None,
    lm_ids: torch.Tensor | None,
    lm_pos: torch.Tensor | None,
    stages: dict[str, torch.Tensor],
    options: bool | Mapping[str, Any],
    observed: torch.Tensor | None = None,
    reference: torch.Tensor | None = None,
    model: Any = None,
) -> tuple[torch.Tensor, dict[str, float]]:
    """The fine stage as :func:`~torchcranio.registration.register` runs it after the LB projection.

    With ``gp_prior=True`` in ``options`` (off by default), on a whole scan with triangles and
    landmarks, it starts from a Gaussian-process fit of the similarity-aligned template
    ``stages["aligned"]`` to the scan's surface, point to plane
    (:func:`~torchcranio.registration.gp_plane.gp_plane_fit`, recorded as ``stages["gp_plane"]``)
    instead of ``vertices``: its tangential placement of smooth regions (cranium, neck) is the
    prior's, where the coarse stages leave them slid. A partial scan (``observed`` given), a
    point cloud or a scan without landmarks starts from ``vertices`` regardless. Measured
    (``benchmarks/registration_accuracy.py --gp both``, 1 423-vertex template, 12 face
    landmarks, ``cpd_lb``), median / worst subject's median true correspondence error: seeds
    1000-1019 1.22 / 2.19 mm with the GP start, 1.49 / 2.73 mm without; seeds 4000-4019 1.19 /
    1.62 against 1.29 / 2.33 mm; 1.03-1.07× the time a scan once the template's basis is cached
    (the first scan of a template computes it, about 1.7 s at 1 423 vertices, 5 s at 10 101).
    The pair variance is ``gp_noise`` (default :data:`GP_NOISE`) scaled by V /
    :data:`GP_NOISE_VERTICES`, so that the data term weighs the same against the prior per unit
    of surface at every resolution (unchanged at 1 423 vertices). Unscaled, the 10 101-vertex
    template of ``benchmarks/registration.py`` (28 736-point scan) lost to the default: seed 7,
    1.46 against 1.16 mm with 12 landmarks, 1.31 against 0.75 mm with all 26. Scaled, over seeds
    7 and 1000-1002 (median / worst subject): 0.97 / 1.20 mm against the default's 1.59 / 2.19
    with 12 landmarks (unscaled 0.81 / 1.46), 0.70 / 0.99 against 0.70 / 0.75 with 26 (unscaled
    0.85 / 1.31). It stays off by default because seed 7 is still worse (1.20 against 1.16,
    0.99 against 0.75 mm: cranium and neck, where the prior's smooth tangential placement is
    further from the truth than the coarse stage's), and landmark-free on real faces (2.37
    against 1.53 mm on the pair f66 → m18, before the placement's rim).

    With ``model_prior=True`` (off by default; needs ``model``, a
    :class:`~torchcranio.models.linear.LinearModel` on the template's topology) it starts from
    the model's rigidly posed point-to-plane fit to the scan
    (:func:`~torchcranio.registration.model_plane.model_plane_fit` from ``vertices``, recorded
    as ``stages["model_plane"]``; pair variance ``model_noise``, default :data:`GP_NOISE`,
    scaled like ``gp_noise``; landmarks optional, a point cloud starts from ``vertices``), and
    seeks a smooth deformation of that fit (schedule :data:`STAGE_SCHEDULE`): the model, not the
    closest points, places the cranium and neck, and a partial scan's unsupported part. Only the
    ``observed`` vertices are paired in the model fit too.

    The stiffness term keeps the deformation of ``reference`` (default ``stages["aligned"]``)
    smooth; ``options`` (True or a mapping of :func:`fine_fit` keywords) override the defaults
    (``schedule``: :data:`STAGE_SCHEDULE` after the GP start, :data:`OPEN_SCHEDULE` for an
    open template such as a face patch, :data:`DEFAULT_SCHEDULE` otherwise); only the
    ``observed`` vertices (all when None) are pulled onto the scan. Records the input as
    ``stages["projected"]``.

    Returns:
        (V, 3) refined vertices and QC numbers (``fine_flipped``: triangles turned over).
    """
    kw = check_stage_options(options, model)
    gp_prior = bool(kw.pop("gp_prior", False))
    gp_noise = kw.pop("gp_noise", GP_NOISE)
    model_prior = bool(kw.pop("model_prior", False))
    model_noise = kw.pop("model_noise", GP_NOISE)
    stages["projected"] = vertices
    aligned = stages.get("aligned", vertices)
    start = vertices
    has_surface = triangles is not None and bool(triangles.numel())
    if model_prior and has_surface:
        from torchcranio.registration.model_plane import model_plane_fit

        kw.setdefault("schedule", STAGE_SCHEDULE)
        noise = model_noise * template.vertices.shape[0] / GP_NOISE_VERTICES
        start = model_plane_fit(
            model, vertices, points, triangles, lm_ids, lm_pos, triangles=template.triangles,
            observed=observed, noise=noise,
        ).vertices.to(vertices.dtype)  # fmt: skip
        stages["model_plane"] = start
        # The deformation sought is the model fit's: its cranium and neck are placed by the
        # model, and a partial scan's unsupported part is the model's prediction.
        reference = start
    # Measured with landmarks only: landmark-free on real faces it was worse (the pair f66 -> m18
    # of benchmarks/real_faces.py: median 2.37 mm against 1.53 mm without it, then).
    # Off by default: mixed on a 10 101-vertex template (see the docstring).
    whole = observed is None and has_surface
    if gp_prior and whole and lm_ids is not None and lm_ids.numel():
        kw.setdefault("schedule", STAGE_SCHEDULE)
        from torchcranio.registration.gp_plane import gp_plane_fit
        from torchcranio.registration.gpmm import template_basis

        basis = template_basis(template.vertices, template.regions or None)
        noise = gp_noise * template.vertices.shape[0] / GP_NOISE_VERTICES
        start = gp_plane_fit(
            aligned, template.triangles, points, triangles, basis, lm_ids, lm_pos, noise=noise
        ).vertices.to(vertices.dtype)
        stages["gp_plane"] = start
    if "schedule" not in kw:
        from torchcranio.registration._retry import closed_template

        kw["schedule"] = DEFAULT_SCHEDULE if closed_template(template) else OPEN_SCHEDULE
    out = fine_fit(
        start,
        template.triangles,
        points,
        triangles,
        lm_ids,
        lm_pos,
        reference=aligned if reference is None else reference,
        observed=observed,
        **kw,
    )
    return out.vertices, {"fine_flipped": float(out.flipped.sum())}


def check_stage_options(options: bool | Mapping[str, Any], model: Any = None) -> dict[str, Any]:
    """Check :func:`fine_stage`'s ``options`` (True or a mapping); return them as a dict.

    Raises:
        ParameterError: an unknown option, a variance that is not positive, ``model_prior``
            without a ``model``, or both starts (``gp_prior`` and ``model_prior``) asked for.
    """
    kw = dict(options) if isinstance(options, Mapping) else {}
    unknown = set(kw) - _STAGE_OPTIONS
    if unknown:
        raise ParameterError(
            f"fine: unknown options {sorted(unknown)}; expected some of {sorted(_STAGE_OPTIONS)}"
        )
    for name in ("gp_noise", "model_noise"):
        val = kw.get(name, GP_NOISE)
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not val > 0:
            raise ParameterError(f"fine: {name}: expected a positive variance (mm²), got {val!r}")
    if kw.get("model_prior") and model is None:
        raise ParameterError(
            "fine: model_prior needs model= (a LinearModel on the template topology)"
        )
    if kw.get("model_prior") and kw.get("gp_prior"):
        raise ParameterError("fine: model_prior and gp_prior are two starts: choose one")
    return kw


_STAGE_OPTIONS = {
    "schedule",
    "iterations",
    "landmark_weight",
    "point_weight",
    "hold",
    "hold_after",
    "two_sided",
    "max_distance",
    "max_angle",
    "max_reverse_points",
    "affine_reference",
    "step",
    "cg_tol",
    "seed",
    "gp_prior",
    "gp_noise",
    "model_prior",
    "model_noise",
}
