"""The M-steps of Coherent Point Drift, written on the posterior reductions of the E-step.

Myronenko & Song, "Point Set Registration: Coherent Point Drift", IEEE TPAMI 2010: rigid and
similarity (Fig. 2, Lemma 1), affine (Fig. 3) and non-rigid (Fig. 4, eq. 22-23; fast low-rank form
§5.1). Every function works on one pair of point sets in the frame the caller chose (the public
API uses a normalised frame) and uses the column convention ``x ≈ s R y + t`` / ``B y + t``.

The non-rigid step never solves the dense M×M system of the paper every iteration: it runs a
warm-started, Jacobi-preconditioned conjugate gradient on the symmetric form
``(G + λσ² diag(P1)⁻¹) W = diag(P1)⁻¹ P X − Y`` (same solution), or, with a low-rank kernel
G ≈ Q Λ Qᵀ, the Woodbury identity, which costs O(M k²).

Every function also takes B pairs at once: points ``(B, M, D)``, a batched :class:`Posterior`
and ``(B,)`` scalars. Padded rows (zero points with zero posterior mass) drop out of every sum,
and batched CG stops each pair when its own residual is met, so each pair gets the answer it
would get alone.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from torchcranio.registration.cpd_estep import Posterior
from torchcranio.registration.cpd_kernel import LowRankKernel

__all__ = [
    "add_prior",
    "residual_sum",
    "update_rigid",
    "update_affine",
    "update_nonrigid",
    "conjugate_gradient",
    "low_rank_preconditioner",
]

# Posterior rows below this mass are treated as unmatched (their W row goes to zero).
_P1_FLOOR = 1e-12


def _lead(value: float | torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """A number or a per-pair tensor as a tensor on ``ref``'s device and dtype."""
    return torch.as_tensor(value, dtype=ref.dtype, device=ref.device)


def add_prior(
    post: Posterior,
    x: torch.Tensor,
    source_ids: torch.Tensor,
    target_ids: torch.Tensor,
    weight: float | torch.Tensor,
) -> Posterior:
    """Posterior with known pairs added: ``P + weight · P̃`` (P̃ the pair indicator).

    The constrained CPD of pycpd adds ``(1 / 2e_α) Σ ‖x_n − T(y_m)‖²`` over known pairs to the
    objective; in the M-step that is the posterior plus ``σ² / e_α`` on each pair, so the caller
    passes ``weight = prior_weight · σ²``.

    Args:
        post: posterior reductions (batched or not).
        x: (N, D) or (B, N, D) targets.
        source_ids: (K,) int64 source index of each pair, the same for every batch element.
        target_ids: (K,) int64 target index of each pair.
        weight: mass added per pair, a number or (B,).

    Returns:
        A new :class:`Posterior`.
    """
    wt = _lead(weight, x)[..., None].expand(*x.shape[:-2], source_ids.shape[0])
    p1 = post.p1.index_add(-1, source_ids, wt)
    pt1 = post.pt1.index_add(-1, target_ids, wt)
    px = post.px.index_add(-2, source_ids, wt[..., None] * x[..., target_ids, :])
    return Posterior(p1=p1, pt1=pt1, px=px, np=post.np + wt.sum(-1))


def residual_sum(x: torch.Tensor, ty: torch.Tensor, post: Posterior) -> torch.Tensor:
    """``Σ_mn P_mn ‖x_n − ty_m‖²`` from the reductions, in O((M + N) D).

    σ² of the next iteration is this divided by ``Np · D`` (CPD Fig. 2-4). Takes one pair or B
    pairs ((B, N, D), (B, M, D)); returns a scalar or (B,).
    """
    xx = (post.pt1 * (x * x).sum(-1)).sum(-1)
    yy = (post.p1 * (ty * ty).sum(-1)).sum(-1)
    return xx - 2.0 * (ty * post.px).sum((-2, -1)) + yy


def _vecmat(v: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """``v @ a`` over leading batch axes: (..., M) and (..., M, D) → (..., D)."""
    return (v[..., None, :] @ a)[..., 0, :]


def _matvec(a: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``a @ v`` over leading batch axes: (..., D, D) and (..., D) → (..., D)."""
    return (a @ v[..., None])[..., 0]


def _weighted_means(x, y, post):
    mu_x = _vecmat(post.pt1, x) / post.np[..., None]
    mu_y = _vecmat(post.p1, y) / post.np[..., None]
    yh = y - mu_y[..., None, :]
    # A = Σ_mn P_mn (x_n − μx)(y_m − μy)ᵀ, from P X and P 1 only.
    a = post.px.transpose(-1, -2) @ yh - mu_x[..., :, None] * _vecmat(post.p1, yh)[..., None, :]
    return mu_x, mu_y, yh, a


def update_rigid(
    x: torch.Tensor, y: torch.Tensor, post: Posterior, scale: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rigid or similarity M-step (CPD Fig. 2; Umeyama's reflection-free rotation).

    Args:
        x: (N, D) or (B, N, D) targets.
        y: (M, D) or (B, M, D) sources.
        post: reductions.
        scale: estimate the scale s (similarity); otherwise s = 1.

    Returns:
        ``(R (D, D), s scalar, t (D,))`` (a leading B axis when batched) with ``x ≈ s R y + t``.
    """
    mu_x, mu_y, yh, a = _weighted_means(x, y, post)
    u, sv, vh = torch.linalg.svd(a)
    c = torch.ones_like(sv)
    c[..., -1] = torch.sign(torch.linalg.det(u @ vh))
    r = (u * c[..., None, :]) @ vh
    if scale:
        s = (sv * c).sum(-1) / (post.p1 * (yh * yh).sum(-1)).sum(-1)
    else:
        s = torch.ones_like(post.np)
    t = mu_x - s[..., None] * _matvec(r, mu_y)
    return r, s, t


def update_affine(
    x: torch.Tensor, y: torch.Tensor, post: Posterior
) -> tuple[torch.Tensor, torch.Tensor]:
    """Affine M-step (CPD Fig. 3): ``B = A (Ŷᵀ diag(P1) Ŷ)⁻¹``, ``t = μx − B μy``.

    Returns:
        ``(B (D, D), t (D,))`` (a leading B axis when batched) with ``x ≈ B y + t``.
    """
    mu_x, mu_y, yh, a = _weighted_means(x, y, post)
    ypy = (yh * post.p1[..., None]).transpose(-1, -2) @ yh
    b = torch.linalg.solve(ypy, a.transpose(-1, -2)).transpose(-1, -2)
    return b, mu_x - _matvec(b, mu_y)


def conjugate_gradient(
    matmul: Callable[[torch.Tensor], torch.Tensor],
    diag: torch.Tensor,
    rhs: torch.Tensor,
    x0: torch.Tensor,
    tol: float,
    max_iter: int,
    precond: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Solve ``(K + diag(d)) X = B`` column by column with preconditioned CG.

    ``K`` is symmetric positive semi-definite with unit diagonal (a Gaussian kernel); without a
    preconditioner Jacobi's ``1 / (1 + d)`` is used. With a leading batch axis, each system
    iterates until its own columns meet the tolerance and is then left unchanged, so it ends
    where it would end alone.

    Args:
        matmul: ``V ↦ K V`` for V (M, C) or (B, M, C).
        diag: (M,) or (B, M) non-negative d.
        rhs: (M, C) or (B, M, C).
        x0: warm start, as ``rhs``.
        tol: relative residual per column.
        max_iter: CG iterations.
        precond: ``R ↦ approximately (K + diag(d))⁻¹ R``, symmetric positive definite.

    Returns:
        ``(X, iterations)``, the iterations a scalar or (B,) int64 tensor.
    """
    x = x0.clone()
    dg = diag[..., None]
    r = rhs - matmul(x) - dg * x
    if precond is None:
        minv = (1.0 + dg).reciprocal()

        def precond(v: torch.Tensor) -> torch.Tensor:
            return minv * v

    tiny = torch.finfo(x.dtype).tiny
    z = precond(r)
    p = z.clone()
    rz = (r * z).sum(-2)
    bound = tol * rhs.norm(dim=-2)
    it = torch.zeros(rhs.shape[:-2], dtype=torch.long, device=rhs.device)
    run = (r.norm(dim=-2) > bound).any(-1) & (max_iter > 0)
    while bool(run.any()):
        ap = matmul(p) + dg * p
        pap = (p * ap).sum(-2)
        # A system that has met its tolerance takes no further step.
        alpha = torch.where(pap > 0, rz / pap.clamp(min=tiny), 0.0) * run[..., None]
        x.add_(alpha[..., None, :] * p)
        r.sub_(alpha[..., None, :] * ap)
        z = precond(r)
        rz_new = (r * z).sum(-2)
        beta = torch.where(rz > 0, rz_new / rz.clamp(min=tiny), 0.0)
        p = z + beta[..., None, :] * p
        rz = rz_new
        it = it + run.long()
        run = run & (it < max_iter) & (r.norm(dim=-2) > bound).any(-1)
    return x, it


def low_rank_preconditioner(
    approx: LowRankKernel, diag: torch.Tensor
) -> Callable[[torch.Tensor], torch.Tensor]:
    """Inverse of ``Q Λ Qᵀ + diag(e)`` by Woodbury, a preconditioner for ``G + diag(d)``.

    ``e = d + diag(G − Q Λ Qᵀ)`` (G has unit diagonal), so the preconditioner matches the
    system's diagonal; with a Nyström ``Q Λ Qᵀ`` capturing the kernel's leading spectrum, CG
    then needs a handful of products with G instead of tens. Batched ``approx`` and ``diag``
    ((B, M)) give one preconditioner per pair; a pair whose inner factorisation fails falls
    back to Jacobi's.
    """
    q, lam = approx.q, approx.lam
    e = diag + (1.0 - _matvec(q * q, lam)).clamp(min=0.0)
    e = e.clamp(min=torch.finfo(q.dtype).eps)
    einv = e.reciprocal()[..., None]
    inner = torch.diag_embed(lam.reciprocal()) + q.transpose(-1, -2) @ (einv * q)
    chol, info = torch.linalg.cholesky_ex(inner)
    ok = (info == 0)[..., None, None]
    eye = torch.eye(inner.shape[-1], dtype=q.dtype, device=q.device)
    chol = torch.where(ok, chol, eye)

    def apply(v: torch.Tensor) -> torch.Tensor:
        u = einv * v
        corr = einv * (q @ torch.cholesky_solve(q.transpose(-1, -2) @ u, chol))
        return u - torch.where(ok, corr, 0.0)

    return apply


def update_nonrigid(
    y: torch.Tensor,
    post: Posterior,
    reg: float | torch.Tensor,
    kernel: torch.Tensor | LowRankKernel | Callable[[torch.Tensor], torch.Tensor],
    w0: torch.Tensor | None = None,
    solver: str = "cg",
    cg_tol: float = 1e-6,
    cg_max_iter: int = 500,
    precond_kernel: LowRankKernel | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Non-rigid M-step (CPD eq. 22): solve ``(diag(P1) G + λσ² I) W = P X − diag(P1) Y``.

    Args:
        y: (M, D) or (B, M, D) source points (padded rows zero).
        post: posterior reductions.
        reg: ``λ σ²`` (λ the regularisation weight, pycpd's alpha), a number or (B,).
        kernel: the dense (M, M) / (B, M, M) kernel G (zero on padded rows and columns); a
            :class:`LowRankKernel` (Woodbury form); or a function ``V ↦ G V`` (chunked products
            for large M).
        w0: (M, D) warm start for CG (zeros when None).
        solver: ``"cg"`` or ``"direct"`` (dense G only; the paper's solve).
        cg_tol: CG relative residual.
        cg_max_iter: CG iteration cap.
        precond_kernel: a low-rank approximation of G used to precondition CG (the answer is
            still that of the full kernel).

    Returns:
        ``(W (M, D), G W (M, D))``: coefficients and the displacement of the sources.
    """
    p1 = post.p1
    reg_t = _lead(reg, y)[..., None, None]
    if isinstance(kernel, LowRankKernel):
        # Woodbury: (λσ² I + dP Q Λ Qᵀ)⁻¹ = (1/λσ²) [I − dP Q S⁻¹ Qᵀ], S = λσ² Λ⁻¹ + Qᵀ dP Q.
        # The displacement simplifies to G W = Q Λ Qᵀ W = Q S⁻¹ Qᵀ F, free of the 1/λσ² that
        # would amplify rounding (float32) once σ² is small.
        f = post.px - p1[..., None] * y
        q = kernel.q
        qt = q.transpose(-1, -2)
        inner = torch.diag_embed(reg_t[..., 0] / kernel.lam) + (qt * p1[..., None, :]) @ q
        chol, info = torch.linalg.cholesky_ex(inner)
        qf = qt @ f
        sol = torch.cholesky_solve(qf, chol)
        if bool((info != 0).any()):
            sol = torch.where((info == 0)[..., None, None], sol, torch.linalg.solve(inner, qf))
        w = (f - p1[..., None] * (q @ sol)) / reg_t
        return w, q @ sol
    if isinstance(kernel, torch.Tensor):
        dense = kernel

        def matmul(v: torch.Tensor) -> torch.Tensor:
            return dense @ v

        if solver == "direct":
            f = post.px - p1[..., None] * y
            a = p1[..., None] * dense
            a.diagonal(dim1=-2, dim2=-1).add_(reg_t[..., 0])
            w = torch.linalg.solve(a, f)
            return w, dense @ w
    else:
        matmul = kernel
    p1c = p1.clamp(min=_P1_FLOOR)
    rhs = post.px / p1c[..., None] - y
    start = torch.zeros_like(y) if w0 is None else w0
    diag = reg_t[..., 0] / p1c
    pre = None if precond_kernel is None else low_rank_preconditioner(precond_kernel, diag)
    w, _ = conjugate_gradient(matmul, diag, rhs, start, cg_tol, cg_max_iter, precond=pre)
    return w, matmul(w)
