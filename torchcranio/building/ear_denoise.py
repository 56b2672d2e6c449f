"""Step (B) of the ear augmentation (thesis §6.1.2): denoise fitted ears, batched.

Non-rigid CPD from the model mean to every fitted mesh with the known one-to-one
correspondence, then the LB-regularised projection. With the correspondence known, CPD's
E-step is the identity, so EM reduces to the M-step ``(G + λσ² I) W = X − Y``, ``T = Y + G W``
alternated with the σ² update. ``G`` is a Nyström approximation of the Gaussian kernel on the
mean whose eigenbasis is computed once per batch (:func:`denoise_operator`), so the step is a
spectral filter of the displacement field. :mod:`torchcranio.building.ear` runs the loop.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from torchcranio.geometry import SparseLeastSquares, cotangent_laplacian

__all__ = ["DenoiseOperator", "denoise_operator", "denoise_ears"]


def _nystrom_basis(
    y: torch.Tensor, beta: float, n_landmarks: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenpairs of a Nyström approximation of the Gaussian kernel on points.

    The kernel is ``exp(−|y_i − y_j|² / (2β²))``, approximated from ``n_landmarks`` random
    points.

    Args:
        y: (N, 3) points, millimetres.
        beta: kernel width, millimetres.
        n_landmarks: Nyström points.
        seed: seed of the point choice.

    Returns:
        (N, k) orthonormal eigenvectors and their (k,) eigenvalues.
    """
    n = y.shape[0]
    g = torch.Generator().manual_seed(seed)
    m = min(n, n_landmarks)
    pick = torch.randperm(n, generator=g)[:m]
    C = torch.exp(-torch.cdist(y, y[pick]).square() / (2 * beta * beta))  # (N, m)
    W = C[pick]
    ew, ev = torch.linalg.eigh(W)
    keep = ew > 1e-10 * ew.max()
    w_isqrt = ev[:, keep] / ew[keep].sqrt()  # W^{-1/2} on its range
    M = w_isqrt.T @ (C.T @ C) @ w_isqrt
    lam, U = torch.linalg.eigh(M)
    keep2 = lam > 1e-10 * lam.max()
    lam, U = lam[keep2], U[:, keep2]
    Q = C @ w_isqrt @ U / lam.sqrt()
    return Q, lam


class DenoiseOperator(NamedTuple):
    """What step (B) shares across a batch: everything that depends on the mean only.

    Attributes:
        mean: (N, 3) the model mean Y, millimetres.
        basis: (N, k) orthonormal eigenvectors Q of the (Nyström) CPD kernel on the mean.
        eigenvalues: (k,) their kernel eigenvalues g.
        projected: (N, k) ``(λ²LᵀL + I)⁻¹ Q``, the LB projection applied to the basis.
        gram: (k, k) ``QᵀQ`` (the identity up to rounding; kept so that the σ² update is
            exact for the computed basis).
    """

    mean: torch.Tensor
    basis: torch.Tensor
    eigenvalues: torch.Tensor
    projected: torch.Tensor
    gram: torch.Tensor


def denoise_operator(
    mean: torch.Tensor,
    triangles: torch.Tensor,
    beta: float = 6.0,
    stiffness: float = 1.0,
    n_landmarks: int = 400,
    seed: int = 0,
    laplacian: torch.Tensor | None = None,
) -> DenoiseOperator:
    """Factorise step (B) once for a batch (:func:`denoise_ears`).

    The CPD kernel's eigenbasis is computed once on the mean, and the LB projection
    ``(λ²LᵀL + I)⁻¹`` is applied to that basis (k right-hand sides of one factorisation)
    instead of to every image's mesh (3B right-hand sides).

    Args:
        mean: (N, 3) the model mean, millimetres.
        triangles: (F, 3) int64.
        beta: width of CPD's Gaussian kernel, millimetres.
        stiffness: λ of the LB projection.
        n_landmarks: Nyström points of the kernel approximation.
        seed: seed of the Nyström points.
        laplacian: optional (N, N) Laplacian of the mean (default: cotangent).

    Returns:
        :class:`DenoiseOperator`.
    """
    y = mean.detach().double()
    Q, g = _nystrom_basis(y, float(beta), n_landmarks, seed)
    L = cotangent_laplacian(y, triangles) if laplacian is None else laplacian
    n = y.shape[0]
    solver = SparseLeastSquares(L, torch.arange(n), lam=float(stiffness))
    return DenoiseOperator(y, Q, g, solver.solve_normal(Q), Q.T @ Q)


def denoise_ears(
    mean: torch.Tensor,
    fitted: torch.Tensor,
    triangles: torch.Tensor,
    beta: float = 6.0,
    lam: float = 2.0,
    stiffness: float = 1.0,
    n_iter: int = 5,
    n_landmarks: int = 400,
    seed: int = 0,
    operator: DenoiseOperator | None = None,
) -> torch.Tensor:
    """Step (B), §6.1.2: CPD from the mean to every fitted mesh, then the LB projection.

    CPD is non-rigid with the known one-to-one correspondence, so its E-step is the identity
    and EM reduces to the M-step ``(G + λσ² I) W = X − Y``, ``T = Y + G W``, alternated with
    the σ² update. With ``G = Q diag(g) Qᵀ`` (Nyström, orthonormal Q) the M-step is the
    spectral filter ``G W = Q diag(g / (g + λσ²)) Qᵀ (X − Y)`` and the σ² update needs only
    the coefficients ``c = Qᵀ (X − Y)``: ``|X − Y − Q a|² = |X − Y|² − 2 cᵀa + aᵀ QᵀQ a``
    with ``a = c ∘ filter``, so the EM loop runs on (B, k, 3) coefficients. The LB projection
    ``[λL; I] X = [λ L Y; T]`` gives
    ``X = Y + (λ²LᵀL + I)⁻¹ (T − Y)``, linear in ``T − Y``, hence
    ``X = Y + P diag(filter) Qᵀ (X − Y)`` with ``P`` from :func:`denoise_operator`.

    Args:
        mean: (N, 3) the model mean Y, millimetres.
        fitted: (B, N, 3) the fitted meshes X.
        triangles: (F, 3).
        beta: width of CPD's Gaussian kernel, millimetres.
        lam: CPD's λ (motion coherence).
        stiffness: λ of the LB projection ``[λL; I] X = [λ L Y; T]``.
        n_iter: EM iterations (M-step and σ² update; the E-step is the identity).
        n_landmarks: Nyström points of the kernel approximation.
        seed: seed of the Nyström points.
        operator: a :func:`denoise_operator` of this mean (then ``beta``, ``stiffness``,
            ``n_landmarks`` and ``seed`` are its own); built here when None.

    Returns:
        (B, N, 3) denoised meshes.
    """
    if operator is None:
        operator = denoise_operator(mean, triangles, beta, stiffness, n_landmarks, seed)
    y, Q, g, P, gram = operator
    b, n = fitted.shape[:2]
    d = fitted.double() - y  # (B, N, 3) displacements X − Y
    cols = d.permute(1, 0, 2).reshape(n, -1)  # (N, 3B): one matrix product for the batch
    k = Q.shape[1]
    coef = (Q.T @ cols).reshape(k, b, 3).permute(1, 0, 2)  # (B, k, 3)
    d2 = d.square().sum((1, 2))
    sigma2 = d2 / (3 * n)  # (B,)
    for _ in range(max(1, n_iter)):
        filt = g[None] / (g[None] + float(lam) * sigma2[:, None])  # (B, k)
        kept = coef * filt[..., None]
        # |d − Q a|² = |d|² − 2 cᵀa + aᵀ QᵀQ a, a = c ∘ f
        cols_k = kept.permute(1, 0, 2).reshape(k, -1)  # (k, 3B): one product for the batch
        quad = (cols_k * (gram @ cols_k)).reshape(k, b, 3).sum((0, 2))
        sigma2 = (d2 - 2 * (coef * kept).sum((1, 2)) + quad).clamp_min(0) / (3 * n)
        sigma2 = sigma2.clamp_min(1e-12)
    moved = P @ kept.permute(1, 0, 2).reshape(-1, 3 * b)  # (N, 3B)
    return (y + moved.reshape(n, b, 3).permute(1, 0, 2)).to(fitted.dtype)
