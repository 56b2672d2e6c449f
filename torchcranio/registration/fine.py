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
sparse Cholesky factorisation of the per-vertex (V, V) normal matrix.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp
import torch

from torchcranio._checks import (
    as_tensor,
    check_finite,
    check_indices,
    check_point_set,
    check_points,
    check_triangles,
)
from torchcranio.errors import ParameterError, ShapeError

__all__ = [
    "DEFAULT_SCHEDULE",
    "FineFit",
    "fine_fit",
    "fine_stage",
    "flipped_triangles",
]

# Stiffness α per stage (dimensionless: L holds cotangent weights, so L·X is in millimetres).
# Measured on the synthetic population (benchmarks/registration_accuracy.py).
DEFAULT_SCHEDULE: tuple[float, ...] = (30.0, 10.0, 3.0, 1.0)


class FineFit(NamedTuple):
    """Result of :func:`fine_fit`.

    Attributes:
        vertices: (V, 3) refined vertices, millimetres.
        flipped: (F,) bool, triangles whose normal turned by more than 90° from the reference's.
        history: one dict per solve: ``stiffness``, ``pairs`` (template → scan pairs kept),
            ``reverse_pairs`` (scan → template), ``distance`` (mean template → scan distance of
            the kept pairs, millimetres, before the solve), ``moved`` (mean vertex motion,
            millimetres).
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


def _kron3(m: sp.spmatrix) -> sp.csr_matrix:
    """(V, V) → (3V, 3V) acting on vertex-major flattened coordinates (x0, y0, z0, x1, …)."""
    return sp.kron(m, sp.eye(3), format="csr")


def _rows(
    vertex: np.ndarray, weight: np.ndarray, direction: np.ndarray, n_vertices: int
) -> sp.csr_matrix:
    """Rows Σ_m weight[k, m] · direction[k]ᵀ x_{vertex[k, m]}: (K, 3V).

    vertex: (K, m) vertex ids, weight: (K, m) (e.g. barycentric), direction: (K, 3).
    """
    k, m = vertex.shape
    cols = (3 * vertex[:, :, None] + np.arange(3)).reshape(k, -1)  # (K, 3m)
    vals = (weight[:, :, None] * direction[:, None, :]).reshape(k, -1)
    rows = np.repeat(np.arange(k), 3 * m)
    return sp.csr_matrix((vals.ravel(), (rows, cols.ravel())), shape=(k, 3 * n_vertices))


def _tangents(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (K, 3) spanning the plane orthogonal to each unit normal."""
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    t1 = np.cross(n, helper)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    return t1, np.cross(n, t1)


def _face_cross(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) area-weighted face normals (twice the area long)."""
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(V, 3) unit, area-weighted vertex normals (numpy: called once per solve)."""
    fn = _face_cross(v, f)
    out = np.zeros_like(v)
    for k in range(3):
        np.add.at(out, f[:, k], fn)
    return _unit(out)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def _check_schedule(schedule: Sequence[float]) -> tuple[float, ...]:
    try:
        out = tuple(float(s) for s in schedule)
    except TypeError as exc:
        raise ParameterError(
            f"schedule: expected a sequence of stiffnesses, got {schedule!r}"
        ) from exc
    if not out or not all(math.isfinite(s) and s > 0 for s in out):
        raise ParameterError(
            f"schedule: expected one or more positive finite stiffnesses, got {schedule!r}"
        )
    return out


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
    from torchcranio.geometry import (
        cotangent_laplacian,
        nearest_neighbours,
        point_to_surface,
        to_scipy_sparse,
    )
    from torchcranio.geometry.sparse_solve import SparseFactor, have_cholespy

    start = time.perf_counter()
    v = check_point_set(vertices, "vertices", dims=(3,)).double()
    n_v = v.shape[0]
    f = check_triangles(triangles, n_v)
    x, ft = _check_target(target_points, target_triangles)
    ref = _check_reference(reference, v, affine_reference)
    alphas = _check_options(
        schedule, landmark_weight, point_weight, hold, iterations, max_angle, step, max_distance
    )
    lm_ids, lm_pos = _check_landmarks(landmark_ids, landmark_targets, n_v)
    obs = _check_observed(observed, n_v)
    fnp = f.numpy()
    plane = step == "plane"
    lap = to_scipy_sparse(cotangent_laplacian(ref, f), "csr")
    ltl = (lap.T @ lap).tocsr()
    ref_np = ref.numpy()
    backend = "cholespy" if have_cholespy() else "splu"
    if plane:
        ltl3 = _kron3(ltl)
        ltl3_ref = ltl3 @ ref_np.reshape(-1)
    edge = (ref[f[:, [1, 2, 0]]] - ref[f]).norm(dim=-1)
    floor = float(edge.median())
    cos_max = math.cos(math.radians(float(max_angle)))
    boundary = _boundary_vertices(fnp, n_v)
    x_np = x.numpy()
    if ft is not None:
        ft_np = ft.numpy()
        scan_vn = _vertex_normals(x_np, ft.numpy())
        on_surface = np.zeros(x.shape[0], bool)
        on_surface[ft.numpy().ravel()] = True
        # Scan points on the scan's boundary have no reliable closest point on the template.
        rev_pool = np.flatnonzero(on_surface & ~_boundary_vertices(ft.numpy(), x.shape[0]))
        if max_reverse_points is not None and rev_pool.size > max_reverse_points:
            rng = np.random.default_rng(seed)
            rev_pool = np.sort(rng.choice(rev_pool, max_reverse_points, replace=False))
    current = v.clone()
    held: np.ndarray | None = v.numpy().copy() if hold_after == 0 else None
    history: list[dict[str, float]] = []
    asm = _Assembly(n_v, plane)
    for stage, alpha in enumerate(alphas):
        if held is None and stage == hold_after:
            held = current.numpy().copy()
        for _ in range(iterations):
            cur = current.numpy()
            tpl_n = _vertex_normals(current.numpy(), fnp)
            asm.clear()
            # Template → scan: closest points and the scan's normals there.
            if ft is not None:
                proj = point_to_surface(current, x, ft)
                c, d = proj.point.numpy(), proj.distance.numpy()
                # The scan's vertex normals blended at the closest point: continuous where the
                # closest point crosses an edge (a face normal jumps there, and a 1e-11 mm change
                # of the input could then move the result by a tenth of a millimetre).
                tri_s = ft_np[proj.triangle.numpy()]
                n = _unit((scan_vn[tri_s] * proj.barycentric.numpy()[:, :, None]).sum(1))
            else:
                nn = nearest_neighbours(current, x)
                c, d, n = x_np[nn.index.numpy()], nn.distance.numpy(), tpl_n
            cut = _cut(d, max_distance, floor)
            ok = (d <= cut) & ((n * tpl_n).sum(1) >= cos_max)
            if obs is not None:
                ok &= obs
            ids = np.flatnonzero(ok)
            one = np.ones((ids.size, 1))
            asm.data(ids[:, None], one, cur[ids], c[ids], n[ids], 1.0, float(point_weight))
            n_rev = 0
            if two_sided and ft is not None:
                q = x_np[rev_pool]
                back = point_to_surface(torch.from_numpy(q), current, f)
                tri = fnp[back.triangle.numpy()]
                bary = back.barycentric.numpy()
                tn = _unit((tpl_n[tri] * bary[:, :, None]).sum(1))
                qn = scan_vn[rev_pool]
                bd = back.distance.numpy()
                good = (bd <= _cut(bd, max_distance, floor)) & ((tn * qn).sum(1) >= cos_max)
                # Scan points closest to the template's boundary (its neck cut) are dropped.
                good &= ~_on_boundary(bary, tri, boundary)
                if obs is not None:
                    good &= obs[tri].all(1)
                g = np.flatnonzero(good)
                n_rev = g.size
                p = back.point.numpy()[g]
                # Weighted so that the two directions count alike per point.
                wr = ids.size / max(n_rev, 1)
                asm.data(tri[g], bary[g], p, q[g], qn[g], wr, 0.0)
            if held is not None and hold > 0:
                asm.hold(np.arange(n_v), cur, held, tpl_n, float(hold))
            if lm_ids is not None and landmark_weight > 0:
                asm.points(lm_ids.numpy(), lm_pos.numpy(), float(landmark_weight))
            S, C, W = asm.build()
            # The per-vertex normal matrix α² LᵀL + SᵀWS, factorised once per solve: its
            # solution starts the point-to-plane solve and its factor preconditions it.
            StW1 = S.T.multiply(W.numpy()).tocsr()
            factor = SparseFactor((alpha * alpha * ltl + StW1 @ S).tocsc(), backend)
            rhs1 = alpha * alpha * (ltl @ ref_np) + StW1 @ C.numpy()
            new_np = factor.solve(rhs1)
            cg_steps = 0
            if plane:
                # Exact point-to-plane over the 3V coordinates by conjugate gradients; the
                # per-vertex factor (whose normal matrix bounds this one) preconditions it.
                S3, C3, W3 = asm.build3()
                StW = S3.T.multiply(W3).tocsr()
                A3 = (alpha * alpha * ltl3 + StW @ S3).tocsr()
                b3 = alpha * alpha * ltl3_ref + StW @ C3

                def precondition(r: np.ndarray, factor: Any = factor) -> np.ndarray:
                    return factor.solve(r.reshape(n_v, 3)).reshape(-1)

                x3, cg_steps = _pcg(A3, b3, new_np.reshape(-1), precondition, cg_tol, 200)
                new_np = x3.reshape(n_v, 3)
            new = torch.from_numpy(np.ascontiguousarray(new_np))
            history.append(
                {
                    "stiffness": alpha,
                    "pairs": float(ids.size),
                    "reverse_pairs": float(n_rev),
                    "distance": float(d[ids].mean()) if ids.size else float("nan"),
                    "moved": float((new - current).norm(dim=1).mean()),
                    "cg_steps": float(cg_steps),
                }
            )
            current = new
    out = current.to(as_tensor(vertices, "vertices").dtype)
    return FineFit(out, flipped_triangles(current, ref, f), history, time.perf_counter() - start)


def _check_target(target_points: Any, target_triangles: Any) -> tuple[torch.Tensor, Any]:
    """The scan as (N, 3) float64 points and its (F', 3) triangles, or None for a cloud."""
    x, xb = check_points(target_points, "target_points", dims=(3,), dtype=torch.float64)
    if xb:
        raise ShapeError(f"target_points: expected (N, 3), got shape {tuple(x.shape)}")
    x = x[0]
    ft = (
        None
        if target_triangles is None
        else check_triangles(target_triangles, x.shape[0], "target_triangles")
    )
    if ft is not None and ft.numel() == 0:
        ft = None
    return x, ft


def _check_reference(reference: Any, v: torch.Tensor, affine_reference: bool) -> torch.Tensor:
    """The (V, 3) stiffness reference, affinely fitted to ``v`` (V, 3) when asked."""
    ref = v if reference is None else as_tensor(reference, "reference", dtype=torch.float64)
    if ref.shape != v.shape:
        raise ShapeError(f"reference: expected {tuple(v.shape)}, got {tuple(ref.shape)}")
    check_finite(ref, "reference")
    if affine_reference:
        # The stiffness term penalises any deformation of a curved surface, scaling included:
        # the reference is first moved by the affine map that best fits it to the input.
        ref = _affine_fit(ref, v)
    return ref


def _check_observed(observed: Any, n_v: int) -> np.ndarray | None:
    """The optional (V,) bool mask of supported vertices, as numpy."""
    if observed is None:
        return None
    obs = as_tensor(observed, "observed").bool().reshape(-1).numpy()
    if obs.shape != (n_v,):
        raise ShapeError(f"observed: expected ({n_v},) bool, got {tuple(obs.shape)}")
    return obs


def _check_options(
    schedule: Sequence[float],
    landmark_weight: float,
    point_weight: float,
    hold: float,
    iterations: int,
    max_angle: float,
    step: str,
    max_distance: float | None,
) -> tuple[float, ...]:
    """Check :func:`fine_fit`'s numeric options; return the stiffness schedule."""
    alphas = _check_schedule(schedule)
    for name, value in (
        ("landmark_weight", landmark_weight),
        ("point_weight", point_weight),
        ("hold", hold),
    ):
        if not (math.isfinite(float(value)) and float(value) >= 0):
            raise ParameterError(f"{name}: expected a finite number >= 0, got {value!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ParameterError(f"iterations: expected an integer >= 1, got {iterations!r}")
    if not 0 < float(max_angle) <= 180:
        raise ParameterError(f"max_angle: expected degrees in (0, 180], got {max_angle!r}")
    if step not in ("normal", "plane"):
        raise ParameterError(f"step: expected 'normal' or 'plane', got {step!r}")
    if max_distance is not None and not float(max_distance) > 0:
        raise ParameterError(f"max_distance: expected a positive number, got {max_distance!r}")
    return alphas


def _check_landmarks(
    landmark_ids: Any, landmark_targets: Any, n_v: int
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Check the optional landmarks: (L,) template ids and their (L, 3) scan positions."""
    lm_ids = lm_pos = None
    if (landmark_ids is None) != (landmark_targets is None):
        raise ParameterError("landmark_ids and landmark_targets: give both or neither")
    if landmark_ids is not None:
        lm_ids = check_indices(landmark_ids, n_v, "landmark_ids")
        lm_pos = as_tensor(landmark_targets, "landmark_targets", dtype=torch.float64)
        if lm_pos.shape != (lm_ids.numel(), 3):
            raise ShapeError(
                f"landmark_targets: expected ({lm_ids.numel()}, 3), got {tuple(lm_pos.shape)}"
            )
        check_finite(lm_pos, "landmark_targets")

    return lm_ids, lm_pos


def _cut(d: np.ndarray, max_distance: float | None, floor: float) -> float:
    if max_distance is not None:
        return float(max_distance)
    return max(3.0 * float(np.median(d)), floor) if d.size else floor


class _Assembly:
    """Constraint rows of one solve.

    Always per vertex (V columns, the three coordinates as right-hand-side columns): the
    normal-projection rows, or for ``plane=True`` their isotropic bound (each row weighted as
    if it held all three coordinates), which is the preconditioner of the point-to-plane solve.
    With ``plane=True`` also the exact rows over the 3V coordinates.
    """

    def __init__(self, n_vertices: int, plane: bool) -> None:
        self.n, self.plane = n_vertices, plane
        self.clear()

    def clear(self) -> None:
        self._S: list[sp.csr_matrix] = []
        self._C: list[np.ndarray] = []
        self._W: list[np.ndarray] = []
        self._S3: list[sp.csr_matrix] = []
        self._C3: list[np.ndarray] = []
        self._W3: list[np.ndarray] = []

    def _add(self, S: sp.csr_matrix, C: np.ndarray, w: float) -> None:
        self._S.append(S)
        self._C.append(C)
        self._W.append(np.full(S.shape[0], float(w)))

    def _add3(self, S: sp.csr_matrix, C: np.ndarray, w: float) -> None:
        self._S3.append(S)
        self._C3.append(C)
        self._W3.append(np.full(S.shape[0], float(w)))

    def data(
        self,
        vertex: np.ndarray,
        weight: np.ndarray,
        now: np.ndarray,
        target: np.ndarray,
        normal: np.ndarray,
        w: float,
        mu: float,
    ) -> None:
        """Points Σ weight·x_vertex (now at ``now``) towards ``target`` along ``normal``.

        Plus ``mu`` of point-to-point. Without ``plane``, the plane is replaced by the target
        projected on it along the normal from the current point (a normal-projection step).
        """
        if vertex.shape[0] == 0:
            return
        rows = _blend(vertex, weight, self.n)
        if self.plane:
            self._add(rows, target, w * (1.0 + mu))
            self._add3(_rows(vertex, weight, normal, self.n), (normal * target).sum(1), w)
            if mu > 0:
                self._add3(_rows_xyz(vertex, weight, self.n), target.reshape(-1), w * mu)
            return
        along = ((target - now) * normal).sum(1, keepdims=True) * normal
        self._add(rows, now + along + mu * (target - now - along), w)

    def hold(
        self, vertex: np.ndarray, now: np.ndarray, held: np.ndarray, normal: np.ndarray, w: float
    ) -> None:
        """Tangential motion away from ``held`` costs ``w``; motion along the normal is free."""
        one = np.ones((vertex.size, 1))
        rows = _blend(vertex[:, None], one, self.n)
        if self.plane:
            self._add(rows, held[vertex], w)
            for t in _tangents(normal[vertex]):
                self._add3(_rows(vertex[:, None], one, t, self.n), (t * held[vertex]).sum(1), w)
            return
        goal = held + ((now - held) * normal).sum(1, keepdims=True) * normal
        self._add(rows, goal[vertex], w)

    def points(self, vertex: np.ndarray, target: np.ndarray, w: float) -> None:
        one = np.ones((vertex.size, 1))
        self._add(_blend(vertex[:, None], one, self.n), target, w)
        if self.plane:
            self._add3(_rows_xyz(vertex[:, None], one, self.n), target.reshape(-1), w)

    def build(self) -> tuple[sp.csr_matrix, torch.Tensor, torch.Tensor]:
        """Per-vertex rows (K, V), targets (K, 3), weights (K,)."""
        S = sp.vstack(self._S, format="csr")
        C = np.ascontiguousarray(np.concatenate(self._C))
        return S, torch.from_numpy(C), torch.from_numpy(np.concatenate(self._W))

    def build3(self) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
        """Rows over the 3V coordinates (K', 3V), targets (K',), weights (K',)."""
        return sp.vstack(self._S3, format="csr"), np.concatenate(self._C3), np.concatenate(self._W3)


def _pcg(
    A: sp.csr_matrix,
    b: np.ndarray,
    x: np.ndarray,
    precondition: Any,
    rtol: float,
    max_iter: int,
) -> tuple[np.ndarray, int]:
    """Preconditioned conjugate gradients for the SPD ``A x = b`` (3V,), from ``x``."""
    r = b - A @ x
    norm_b = max(float(np.linalg.norm(b)), 1e-300)
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    for k in range(max_iter):
        if float(np.linalg.norm(r)) <= rtol * norm_b:
            return x, k
        ap = A @ p
        step = rz / float(p @ ap)
        x = x + step * p
        r = r - step * ap
        z = precondition(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, max_iter


def _blend(vertex: np.ndarray, weight: np.ndarray, n: int) -> sp.csr_matrix:
    """(K, V) rows Σ_m weight[k, m] e_{vertex[k, m]}."""
    k, m = vertex.shape
    rows = np.repeat(np.arange(k), m)
    return sp.csr_matrix((weight.ravel(), (rows, vertex.ravel())), shape=(k, n))


def _rows_xyz(vertex: np.ndarray, weight: np.ndarray, n: int) -> sp.csr_matrix:
    """(3K, 3V) rows blending each coordinate of vertex rows separately."""
    k, m = vertex.shape
    cols = (3 * vertex[:, None, :] + np.arange(3)[None, :, None]).reshape(3 * k, m)
    rows = np.repeat(np.arange(3 * k), m)
    vals = np.repeat(weight, 3, axis=0).ravel()
    return sp.csr_matrix((vals, (rows, cols.ravel())), shape=(3 * k, 3 * n))


def _affine_fit(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``source`` (V, 3) moved by the affine map minimising ‖A·source + t − target‖."""
    h = torch.cat([source, torch.ones_like(source[:, :1])], 1)
    coef = torch.linalg.lstsq(h, target).solution  # (4, 3)
    return h @ coef


def _boundary_vertices(triangles: np.ndarray, n: int) -> np.ndarray:
    """(n,) bool: vertices on a boundary edge (an edge of one triangle only)."""
    e = np.sort(
        np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), 1
    )
    keys, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
    b = keys[counts == 1]
    out = np.zeros(n, bool)
    out[b // n] = True
    out[b % n] = True
    return out


def _on_boundary(bary: np.ndarray, tri: np.ndarray, boundary: np.ndarray) -> np.ndarray:
    """(K,) bool: closest points on a boundary vertex or edge of the template.

    One barycentric weight ~0 with the other corners on the boundary.
    """
    zero = bary < 1e-9
    inner = ~boundary[tri]
    # The point lies on the face spanned by its nonzero corners; it is on the boundary when
    # all of those are boundary vertices and it is not in the interior.
    return zero.any(1) & ~(inner & ~zero).any(1)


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
) -> tuple[torch.Tensor, dict[str, float]]:
    """The fine stage as :func:`~torchcranio.registration.register` runs it after the LB projection.

    The stiffness term keeps the deformation of ``reference`` (default the similarity-aligned
    template, ``stages["aligned"]``) smooth; ``options`` (True or a mapping of :func:`fine_fit`
    keywords) override the defaults; only the ``observed`` vertices (all when None) are pulled
    onto the scan. Records the input as ``stages["projected"]``.

    Returns:
        (V, 3) refined vertices and QC numbers (``fine_flipped``: triangles turned over).
    """
    kw = dict(options) if isinstance(options, Mapping) else {}
    unknown = set(kw) - _STAGE_OPTIONS
    if unknown:
        raise ParameterError(
            f"fine: unknown options {sorted(unknown)}; expected some of {sorted(_STAGE_OPTIONS)}"
        )
    stages["projected"] = vertices
    out = fine_fit(
        vertices,
        template.triangles,
        points,
        triangles,
        lm_ids,
        lm_pos,
        reference=stages.get("aligned", vertices) if reference is None else reference,
        observed=observed,
        **kw,
    )
    return out.vertices, {"fine_flipped": float(out.flipped.sum())}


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
}
