"""The numerical core shared by 2D, 3D and dense fitting: a linear model seen through a camera.

One problem covers both fits. A landmark (or vertex) ``i`` of the model instance is
``X_i(c) = m_i + B_i c`` with ``B_i`` the (3, k) basis rows scaled by the standard deviations
(coefficients ``c`` in SD units). A camera maps it to ``s · R[:q] X_i + t``, with ``q = 2`` rows
for the scaled orthographic projection (thesis eq. 6.3) and ``q = 3`` for a 3D similarity. The
energy minimised is

    E(R, s, t, c) = Σ_i w_i ||s · R[:q] X_i(c) + t − x_i||² + λ ||c||²,

thesis eq. 6.4 (times the number of landmarks) plus the Gaussian prior of the model; λ is the
variance of the observation noise (the MAP estimate of c under c ~ N(0, I)).

Two solvers:

* ``shape_given_camera``: the linear least-squares shape for a fixed camera (as eos's
  ``fit_shape_to_landmarks_linear``). Its normal matrix is
  ``s² Σ_i w_i B_iᵀ P B_i + λ I`` with ``P = R[:q]ᵀ R[:q]``; when the weights are shared by the
  batch this is ``s² Σ_ab P_ab H_ab + λ I`` with the nine (k, k) matrices
  ``H_ab = Σ_i w_i B_i[a]ᵀ B_i[b]`` computed once, so a batch of normal matrices is one
  (B, 9) x (9, k²) product.
* ``levenberg_marquardt``: joint Gauss-Newton steps on pose (a left axis-angle increment
  ``R ← exp([δω]×) R``), log-scale, translation and shape, damped by Marquardt's diagonal
  scaling. A full step factorises the (k + 4 + q)-square normal matrix once (batched
  Cholesky), bordered by the gradient so that the forward substitution comes out of the same
  factorisation. In between, chord steps (Shamanskii's lagged-Jacobian idea applied to the
  shape block) reuse the last Cholesky factor of the shape block, which changes slowly with
  the pose, and eliminate the pose through its small Schur complement: two triangular solves
  instead of a factorisation, with the exact gradient, so the fixed point is still the exact
  minimiser. The linear start hands its factor over, so a typical 2D fit costs one
  factorisation. Steps that raise the energy are rejected per batch element (``torch.where``)
  and retried shorter; the whole batch advances with tensor operations only, and autograd
  sees every iteration.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torchcranio.camera.rotation import axis_angle_to_matrix

__all__: list[str] = []  # private helpers of torchcranio.fitting


class Problem(NamedTuple):
    """A fitting problem on trusted tensors.

    mean: (L, 3) model points at the fitted vertices. basis: (L, 3, k) basis rows times the
    standard deviations. flat: (3L, k), the same basis with rows ordered (vertex, coordinate).
    targets: (B, L, q) observations. weights: None, (L,) shared or (B, L) per element.
    gram: (9, k, k) the matrices ``H_ab`` for shared weights, else None. prior: λ ≥ 0.
    padded: for shared weights, ``H_ab`` embedded in the top-left corner of zero
    (k + 1)-square and (k + 5 + q)-square matrices, flattened to (9, size²): one GEMM then
    yields the whole bordered normal matrix of a batch, with nothing copied into it.
    """

    mean: torch.Tensor
    basis: torch.Tensor
    flat: torch.Tensor
    targets: torch.Tensor
    weights: torch.Tensor | None
    gram: torch.Tensor | None
    prior: float
    padded: dict[int, torch.Tensor] | None = None

    @property
    def rows(self) -> int:
        return int(self.targets.shape[-1])


class Pose(NamedTuple):
    """Camera of each batch element: R (B, 3, 3), s (B,), t (B, q)."""

    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor


def make_problem(
    mean: torch.Tensor,
    basis: torch.Tensor,
    targets: torch.Tensor,
    weights: torch.Tensor | None,
    prior: float,
) -> Problem:
    """Precompute the flattened basis and, for shared weights, the nine Gram blocks ``H_ab``."""
    n, _, k = basis.shape
    flat = basis.reshape(3 * n, k)
    gram = None
    if weights is None or weights.dim() == 1:
        wb = basis if weights is None else basis * weights[:, None, None]
        # H_ab = Σ_i w_i B_i[a]ᵀ B_i[b]: one (3k, L) x (L, 3k) product, reshaped to (3, 3, k, k).
        left = wb.permute(1, 2, 0).reshape(3 * k, n)
        right = basis.permute(0, 1, 2).reshape(n, 3 * k)
        gram = (left @ right).reshape(3, k, 3, k).permute(0, 2, 1, 3).reshape(9, k, k)
    padded = None
    if gram is not None:
        padded = {}
        for size in (k + 1, k + 5 + targets.shape[-1]):
            pad = gram.new_zeros(9, size, size)
            pad[:, :k, :k] = gram
            padded[size] = pad.reshape(9, size * size)
    return Problem(mean, basis, flat, targets, weights, gram, float(prior), padded)


def _bordered(p: Problem, pose: Pose, size: int) -> torch.Tensor:
    """(B, size, size): the Gauss-Newton shape block top-left, zeros elsewhere."""
    k = p.flat.shape[1]
    b = pose.R.shape[0]
    if p.padded is not None:
        q = p.rows
        P = pose.R[:, :q].transpose(1, 2) @ pose.R[:, :q]
        coef = (pose.s.square()[:, None, None] * P).reshape(b, 9)
        return (coef @ p.padded[size]).reshape(b, size, size)
    M = pose.R.new_zeros(b, size, size)
    M[:, :k, :k] = _shape_block(p, pose)
    return M


def shapes(p: Problem, c: torch.Tensor) -> torch.Tensor:
    """Model points (B, L, 3) for coefficients (B, k): one GEMM with the mean as bias."""
    n = p.mean.shape[0]
    return torch.addmm(p.mean.reshape(1, 3 * n), c, p.flat.T).reshape(-1, n, 3)


def residuals(p: Problem, X: torch.Tensor, pose: Pose) -> torch.Tensor:
    """``s · R[:q] X_i + t − x_i``: (B, L, q)."""
    q = p.rows
    proj = X @ pose.R[:, :q].transpose(1, 2)
    return pose.s[:, None, None] * proj + pose.t[:, None, :] - p.targets


def data_energy(p: Problem, r: torch.Tensor) -> torch.Tensor:
    """``Σ_i w_i ||r_i||²``: (B,)."""
    sq = r.square().sum(-1)
    if p.weights is not None:
        sq = sq * p.weights
    return sq.sum(-1)


def energy(p: Problem, r: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Data term plus prior: (B,)."""
    e = data_energy(p, r)
    return e + p.prior * c.square().sum(-1) if p.prior > 0 else e


def _weighted(p: Problem, x: torch.Tensor) -> torch.Tensor:
    """Multiply per-point quantities (B, L, ...) by the weights."""
    if p.weights is None:
        return x
    w = p.weights if p.weights.dim() == 2 else p.weights[None]
    return x * w.reshape(*w.shape, *([1] * (x.dim() - 2)))


def _shape_block(p: Problem, pose: Pose) -> torch.Tensor:
    """``s² Σ_i w_i B_iᵀ R[:q]ᵀ R[:q] B_i`` for per-element weights (B, L): (B, k, k)."""
    q = p.rows
    b = pose.R.shape[0]
    k = p.flat.shape[1]
    w = p.weights.sqrt()
    if q == 3:  # R is orthonormal: the block does not depend on the rotation
        jw = (p.basis[None] * w[..., None, None]).reshape(b, -1, k)
    else:
        jw = torch.einsum("bqa,lak->blqk", pose.R[:, :q], p.basis) * w[..., None, None]
        jw = jw.reshape(b, -1, k)
    return pose.s.square()[:, None, None] * (jw.transpose(1, 2) @ jw)


def _basis_transpose_times(p: Problem, pose: Pose, v: torch.Tensor) -> torch.Tensor:
    """``s Σ_i B_iᵀ R[:q]ᵀ v_i`` for per-point vectors v (B, L, q, m): (B, k, m).

    Lifts each v_i to 3D with ``R[:q]ᵀ`` and contracts with the flattened basis in one GEMM.
    """
    q = p.rows
    b, n, _, m = v.shape
    # Σ_q R[q, a] v[q, m], written out: batched matmuls of 2 x 3 matrices are slow.
    Rq = pose.R[:, :q]
    lifted = Rq[:, 0, None, :, None] * v[:, :, 0, None, :]
    for j in range(1, q):
        lifted = lifted + Rq[:, j, None, :, None] * v[:, :, j, None, :]  # (B, L, 3, m)
    flat = lifted.reshape(b, 3 * n, m).transpose(1, 2).reshape(b * m, 3 * n)
    out = (flat @ p.flat).reshape(b, m, -1).transpose(1, 2)
    return pose.s[:, None, None] * out


def _solve_assembled(M: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Solve SPD systems ``N x = g`` given bordered as ``M = [[N, g], [gᵀ, γ]]`` (B, n + 1, n + 1).

    The last row of the Cholesky factor L of M is ``y = L_N⁻¹ g``, and ``Lᵀ [x; 0] = [y; 0]``
    finishes the solve with the whole (contiguous) factor: one factorisation and one back
    substitution, no block copied out. ``γ`` must exceed ``gᵀ N⁻¹ g``; callers use twice an
    energy that bounds it (the minimum of a non-negative quadratic model) plus one. Returns
    ``(x (B, n), ok (B,) bool, L (B, n + 1, n + 1))``; failed factorisations give x = 0 and
    ok False.
    """
    L, info = torch.linalg.cholesky_ex(M)
    ok = (info == 0) | (info > n)
    rhs = torch.cat([L[:, n, :n], torch.zeros_like(L[:, n, :1])], -1)[..., None]
    x = torch.linalg.solve_triangular(L.transpose(1, 2), rhs, upper=True)[:, :n, 0]
    x = torch.where(ok[:, None] & torch.isfinite(x).all(-1, keepdim=True), x, torch.zeros_like(x))
    return x, ok, L


def _ridge(N: torch.Tensor) -> torch.Tensor:
    """A rounding-level ridge (B,) that keeps a singular Gram matrix factorisable."""
    eps = torch.finfo(N.dtype).eps
    return 10 * eps * torch.diagonal(N, dim1=-2, dim2=-1).mean(-1).detach()


def shape_given_camera(p: Problem, pose: Pose) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares shape coefficients (B, k) for fixed cameras (eos's linear shape fit).

    Also returns the (B, k, k) Cholesky factor of the shape normal matrix, which the
    refinement reuses for its first steps.
    """
    # Residual of the mean shape, then the normal equations (s² BᵀPB + λI) c = s Bᵀ R[:q]ᵀ e.
    e = -residuals(p, p.mean[None].expand(pose.R.shape[0], -1, -1), pose)
    h = _basis_transpose_times(p, pose, _weighted(p, e)[..., None])[..., 0]
    k = p.flat.shape[1]
    M = _bordered(p, pose, k + 1)
    diag = torch.diagonal(M, dim1=-2, dim2=-1)[:, :k]
    if p.prior > 0:
        diag += p.prior
    else:
        diag += _ridge(M[:, :k, :k])[:, None]
    M[:, k, :k] = h
    M[:, :k, k] = h
    M[:, k, k] = 2.0 * data_energy(p, e).detach() + 1.0
    c, _, L = _solve_assembled(M, k)
    return c, L[:, :k, :k].contiguous()


def _pose_jacobian(p: Problem, X: torch.Tensor, pose: Pose) -> torch.Tensor:
    """∂r_i/∂(δω, δ log s, δt): (B, L, q, 4 + q) for the left increment ``exp([δω]×) R``."""
    q = p.rows
    y = X @ pose.R.transpose(1, 2)  # (B, L, 3) rotated points
    s = pose.s[:, None, None]
    zero = torch.zeros_like(y[..., 0])
    y1, y2, y3 = y.unbind(-1)
    # d/dδω of s R[:q] exp([δω]×)... = −s [y]× (rows :q); [y]× = [[0,−y3,y2],[y3,0,−y1],[−y2,y1,0]].
    rows = [
        torch.stack([zero, y3, -y2], -1),
        torch.stack([-y3, zero, y1], -1),
        torch.stack([y2, -y1, zero], -1),
    ][:q]
    j_rot = s[..., None] * torch.stack(rows, -2)  # (B, L, q, 3)
    j_scale = (s * y[..., :q])[..., None]  # (B, L, q, 1)
    eye = torch.eye(q, dtype=X.dtype, device=X.device).expand(*y.shape[:2], q, q)
    return torch.cat([j_rot, j_scale, eye], -1)


def _apply_step(
    pose: Pose, c: torch.Tensor, step: torch.Tensor, q: int
) -> tuple[Pose, torch.Tensor]:
    k = c.shape[1]
    dc, dw, dls, dt = step[:, :k], step[:, k : k + 3], step[:, k + 3], step[:, k + 4 :]
    R = axis_angle_to_matrix(dw) @ pose.R
    return Pose(R, pose.s * dls.exp(), pose.t + dt), c + dc


class LMState(NamedTuple):
    pose: Pose
    coeffs: torch.Tensor
    energy: torch.Tensor
    converged: torch.Tensor
    iterations: int


def levenberg_marquardt(
    p: Problem,
    pose: Pose,
    c: torch.Tensor,
    n_iter: int,
    ftol: float,
    damping: float = 1e-4,
    fix_scale: bool = False,
    factor: torch.Tensor | None = None,
    refresh: int = 6,
) -> LMState:
    """Joint damped Gauss-Newton refinement of pose and shape; see the module docstring.

    ``factor`` (B, k, k) is a Cholesky factor of the shape block at (or near) the starting
    pose, typically from :func:`shape_given_camera`. While it is fresh, steps reuse it (a chord
    step: the exact gradient and pose blocks, the lagged shape block, the pose eliminated by
    its 6 x 6 or 7 x 7 Schur complement), which costs two triangular solves instead of a
    factorisation; the fixed point is the same exact minimiser. A rejected chord step is
    retried shorter (the chord direction is a descent direction); every ``refresh``-th
    iteration, and after a failed factorisation, the full damped system is factorised again.

    Converged elements are those whose last accepted step lowered the energy by less than
    ``ftol`` relative (or left it at rounding level); iteration stops when all have converged.
    """
    q = p.rows
    b, k = c.shape
    n_pose = 4 + q
    n = k + n_pose
    dtype = c.dtype
    X = shapes(p, c)
    r = residuals(p, X, pose)
    E = energy(p, r, c)
    mu = torch.full((b,), damping, dtype=dtype, device=c.device)
    converged = torch.zeros(b, dtype=torch.bool, device=c.device)
    tiny = torch.finfo(dtype).eps
    # Rounding level of the energy: 64 ulps of the largest coordinate at every point. And the
    # gain below which a step is negligible whatever the energy (noise-free data): moving
    # every point by less than 1e-9 of the coordinates' magnitude.
    extent = p.targets.detach().abs().amax((1, 2))
    floor = (64 * tiny * extent).square() * p.targets.shape[1]
    negligible = (1e-9 * extent).square() * p.targets.shape[1]
    # Smallest damping: keeps the full system factorisable in float32 near degenerate couplings.
    mu_min = 100 * tiny
    alpha = torch.ones(b, dtype=dtype, device=c.device)  # chord step length
    stale = False
    it = 0
    for it in range(1, n_iter + 1):  # noqa: B007 - the count is returned
        jp = _pose_jacobian(p, X, pose)  # (B, L, q, n_pose)
        wjp = _weighted(p, jp)
        wr = _weighted(p, r)
        # Shape rows: s Bᵀ R[:q]ᵀ [w Jp | w r] in one GEMM.
        mixed = _basis_transpose_times(p, pose, torch.cat([wjp, wr[..., None]], -1))
        A_cp, g_c = mixed[..., :n_pose], mixed[..., n_pose]
        both = wjp.reshape(b, -1, n_pose).transpose(1, 2) @ torch.cat(
            [jp.reshape(b, -1, n_pose), r.reshape(b, -1, 1)], -1
        )
        A_pp, g_p = both[..., :n_pose], both[..., n_pose]
        if p.prior > 0:
            g_c = g_c + p.prior * c
        g = torch.cat([g_c, g_p], -1)
        full = stale or factor is None or it % refresh == 0
        stale = False
        if full:
            M = _bordered(p, pose, n + 1)
            M[:, :k, k:n] = A_cp
            M[:, k:n, :k] = A_cp.transpose(1, 2)
            M[:, k:n, k:n] = A_pp
            diag = torch.diagonal(M, dim1=-2, dim2=-1)[:, :n]
            if p.prior > 0:
                diag[:, :k] += p.prior
            # Marquardt scaling: damp each parameter in proportion to its own curvature.
            # (Not detached: the damped step is part of the unrolled computation.)
            scale = diag.clone().clamp_min(tiny * diag.detach().amax(-1, keepdim=True))
            diag += mu[:, None] * scale
            if fix_scale:  # a rigid fit: the log-scale row and column become the identity
                M[:, k + 3, :n] = 0.0
                M[:, :n, k + 3] = 0.0
                M[:, k + 3, k + 3] = 1.0
                g = torch.cat([g[:, : k + 3], torch.zeros_like(g[:, :1]), g[:, k + 4 :]], -1)
            M[:, n, :n] = -g
            M[:, :n, n] = -g
            M[:, n, n] = 2.0 * E.detach() + 1.0
            step, ok, L = _solve_assembled(M, n)
            fresh = L[:, :k, :k].contiguous()
            # Keep the previous factor where this factorisation failed.
            if factor is not None:
                factor = torch.where(ok[:, None, None], fresh, factor)
            elif bool(ok.all()):
                factor = fresh
            stale = not bool(ok.all())
        else:
            step, ok = _chord_step(factor, A_cp, A_pp, g_c, g_p, mu, fix_scale)
            # The chord direction descends (its matrix is positive definite), so shortening it
            # after a rejection always succeeds eventually, without a new factorisation.
            step = step * alpha[:, None]
        pose_new, c_new = _apply_step(pose, c, step, q)
        X_new = shapes(p, c_new)
        r_new = residuals(p, X_new, pose_new)
        E_new = energy(p, r_new, c_new)
        accept = ok & (E_new <= E)
        a1, a2 = accept[:, None], accept[:, None, None]
        decrease = (E - E_new).detach()
        # Converged: an accepted step gained little, or the damped Gauss-Newton model predicts
        # little to gain (that test survives float32 rounding, which can reject tiny steps).
        predicted = -(step * g).sum(-1).detach()
        tol = max(ftol, 32 * tiny) * E.detach()
        small = (accept & (decrease <= tol)) | (ok & (predicted <= torch.maximum(tol, negligible)))
        converged = converged | small | (torch.where(accept, E_new, E).detach() <= floor)
        pose = Pose(
            torch.where(a2, pose_new.R, pose.R),
            torch.where(accept, pose_new.s, pose.s),
            torch.where(a1, pose_new.t, pose.t),
        )
        c = torch.where(a1, c_new, c)
        X = torch.where(a2, X_new, X)
        r = torch.where(a2, r_new, r)
        E = torch.where(accept, E_new, E)
        mu = torch.where(accept, (mu * 0.3).clamp_min(mu_min), mu * 10.0)
        if bool(converged.all()):
            break
        alpha = torch.where(accept, (alpha * 2).clamp_max(1.0), alpha * 0.25)
    return LMState(pose, c, E, converged, it)


def _chord_step(
    F: torch.Tensor,
    A_cp: torch.Tensor,
    A_pp: torch.Tensor,
    g_c: torch.Tensor,
    g_p: torch.Tensor,
    mu: torch.Tensor,
    fix_scale: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Step of ``[[F Fᵀ, C], [Cᵀ, P + μD]] δ = −g`` by the Schur complement of the pose block.

    With ``Y = F⁻¹ [C | g_c]``: ``(P + μD − Y_Cᵀ Y_C) δ_p = −g_p + Y_Cᵀ y_g`` and
    ``δ_c = −F⁻ᵀ (y_g + Y_C δ_p)``. Returns ``(δ (B, k + n_pose), ok (B,))``.
    """
    tiny = torch.finfo(A_pp.dtype).eps
    P = A_pp.clone()
    dp = torch.diagonal(P, dim1=-2, dim2=-1)
    dp += mu[:, None] * dp.clone().clamp_min(tiny * dp.detach().amax(-1, keepdim=True))
    if fix_scale:
        A_cp = torch.cat([A_cp[..., :3], torch.zeros_like(A_cp[..., :1]), A_cp[..., 4:]], -1)
        P[:, 3, :] = 0.0
        P[:, :, 3] = 0.0
        P[:, 3, 3] = 1.0
        g_p = torch.cat([g_p[:, :3], torch.zeros_like(g_p[:, :1]), g_p[:, 4:]], -1)
    n_pose = A_pp.shape[-1]
    # The right-hand sides in column-major layout, which LAPACK takes without a slow copy.
    rhs = torch.cat([A_cp.transpose(1, 2), g_c[:, None, :]], 1).transpose(1, 2)
    Y = torch.linalg.solve_triangular(F, rhs, upper=False)
    Yc, yg = Y[..., :n_pose], Y[..., n_pose:]
    S = P - Yc.transpose(1, 2) @ Yc
    Ls, info = torch.linalg.cholesky_ex(S)
    ok = info == 0
    d_pose = torch.cholesky_solve(Yc.transpose(1, 2) @ yg - g_p[..., None], Ls)
    d_shape = -torch.linalg.solve_triangular(F.transpose(1, 2), yg + Yc @ d_pose, upper=True)
    step = torch.cat([d_shape[..., 0], d_pose[..., 0]], -1)
    step = torch.where(ok[:, None] & torch.isfinite(step).all(-1, keepdim=True), step, 0.0)
    return step, ok
