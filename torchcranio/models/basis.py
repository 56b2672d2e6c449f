"""The arithmetic of a linear model's basis: decoding, orthonormality, coefficient solves.

Pure functions on trusted tensors (the model classes validate their inputs). :func:`decode` is
one fused matrix product over the flattened basis and runs unchanged under ONNX export, so the
exported graph computes exactly the arithmetic of :class:`~torchcranio.models.linear.LinearModel`.
"""

from __future__ import annotations

import torch

from torchcranio._checks import check_shape
from torchcranio.errors import NumericalError, ShapeError

__all__ = [
    "decode",
    "orthonormalise",
    "orthonormality_error",
    "project_onto_basis",
    "solve_coefficients",
]


def decode(
    coeffs: torch.Tensor, mean: torch.Tensor, components: torch.Tensor, stddev: torch.Tensor
) -> torch.Tensor:
    """Vertex sets of a linear model: ``mean + Σ_j coeffs_j · stddev_j · components_j``.

    Args:
        coeffs: (B, k) coefficients in standard deviations, k ≤ K; missing trailing ones are 0.
        mean: (N, D) mean.
        components: (K, N, D) basis.
        stddev: (K,) standard deviations.

    Returns:
        (B, N, D) vertex sets. Only the shapes are checked here (the layer checks the values).

    Example:
        >>> decode(torch.zeros(2, 3), torch.ones(4, 3), torch.randn(5, 4, 3), torch.ones(5)).shape
        torch.Size([2, 4, 3])
    """
    dims = check_shape(mean, "mean", ["N", "D"])
    check_shape(components, "components", ["K", "N", "D"], dims=dims)
    check_shape(stddev, "stddev", ["K"], dims=dims)
    check_shape(coeffs, "coeffs", ["B", "k"])
    k = coeffs.shape[-1]
    if k > dims["K"]:
        raise ShapeError(f"coeffs: {k} coefficients given but the basis has {dims['K']}")
    n, d = mean.shape
    # One fused GEMM with the mean as the bias: the (k, N·D) view of the leading components is
    # contiguous, so no copy of the basis is made.
    basis = components[:k].reshape(k, n * d)
    flat = torch.addmm(mean.reshape(1, n * d), coeffs * stddev[:k], basis)
    return flat.reshape(-1, n, d)


def _coord_weights(weights: torch.Tensor | None, d: int) -> torch.Tensor | None:
    """Per-vertex weights (..., N) repeated over the D coordinates: (..., N·D)."""
    if weights is None:
        return None
    return weights.unsqueeze(-1).expand(*weights.shape, d).reshape(*weights.shape[:-1], -1)


def _gram(flat: torch.Tensor, wc: torch.Tensor | None) -> torch.Tensor:
    """(K, K) Gram matrix ``C W Cᵀ`` of a flattened basis (K, P) under coordinate weights (P,)."""
    return (flat * wc) @ flat.T if wc is not None else flat @ flat.T


def orthonormality_error(components: torch.Tensor, weights: torch.Tensor | None = None) -> float:
    """Largest entry of ``|Cᵀ W C - I|`` for a basis (K, N, D) and optional mass weights (N,).

    Zero for a basis orthonormal in the metric of ``weights`` (Euclidean when None).
    Accumulates in float64.
    """
    k, _, d = components.shape
    flat = components.detach().reshape(k, -1).double()
    wc = _coord_weights(None if weights is None else weights.detach().double(), d)
    g = _gram(flat, wc)
    return float((g - torch.eye(k, dtype=g.dtype, device=g.device)).abs().max())


def orthonormalise(
    components: torch.Tensor,
    stddev: torch.Tensor,
    weights: torch.Tensor | None = None,
    rtol: float = 1e-10,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Re-diagonalise the covariance ``Σ_j stddev_j² c_j c_jᵀ`` of a (nearly) orthonormal basis.

    Returns ``(components (K', N, D), stddev (K',))``, orthonormal in the metric of ``weights``
    (N,), with standard deviations in decreasing order and the same covariance; directions with
    variance below ``rtol`` times the largest are dropped. Computed in float64, returned in the
    input dtype.
    """
    k, n, d = components.shape
    flat = components.double().reshape(k, n * d)
    sd = stddev.double()
    wc = _coord_weights(None if weights is None else weights.double(), d)
    # Covariance in the weighted metric, expressed on the span of the given basis: its K x K
    # representation is Σ (C W Cᵀ) Σ; its eigenvectors give the new basis.
    g = sd[:, None] * _gram(flat, wc) * sd[None, :]
    evals, evecs = torch.linalg.eigh(g)
    evals, evecs = evals.flip(0), evecs.flip(1)
    keep = evals > rtol * evals[0].clamp_min(torch.finfo(torch.float64).tiny)
    evals, evecs = evals[keep], evecs[:, keep]
    new = (evecs.T * sd[None, :]) @ flat / evals.sqrt()[:, None]
    return new.reshape(-1, n, d).to(components.dtype), evals.sqrt().to(stddev.dtype)


def solve_coefficients(
    gram: torch.Tensor, rhs: torch.Tensor, sd: torch.Tensor, prior: float, n_obs: int
) -> torch.Tensor:
    """Solve the normal equations of a (weighted, regularised) projection in float64.

    With ``Φ = Ψ Σ`` the basis scaled by the standard deviations, the coefficients in SD units
    minimise ``||r - Φ b||²_W + prior · ||b||²``, that is ``(Σ G Σ + prior I) b = Σ h`` where
    ``G = Ψᵀ W Ψ`` (``gram``, (K, K) or (B, K, K)) and ``h = Ψᵀ W r`` (``rhs``, (B, K)).
    Rank-deficient systems (fewer observed coordinates than components) without a prior get
    the minimum-norm least-squares solution, the noise-free limit of Gaussian conditioning.
    """
    k = gram.shape[-1]
    g = sd[:, None] * gram.double() * sd[None, :]
    h = (rhs.double() * sd)[..., None]  # (B, K, 1)
    eye = torch.eye(k, dtype=g.dtype, device=g.device)
    if prior > 0:
        chol, info = torch.linalg.cholesky_ex(g + prior * eye)
        if bool((info == 0).all()):
            return torch.cholesky_solve(h, chol).squeeze(-1)
        raise NumericalError(  # pragma: no cover - an SPD matrix plus a positive ridge
            "project: the regularised normal equations are not positive definite"
        )
    if n_obs >= k:
        chol, info = torch.linalg.cholesky_ex(g)
        if bool((info == 0).all()):
            diag = torch.diagonal(chol, dim1=-2, dim2=-1)
            scale = torch.diagonal(g, dim1=-2, dim2=-1).amax(-1).clamp_min(1e-300)
            # A successful but near-singular factorisation would amplify noise: use the
            # pseudo-inverse instead when the smallest pivot is at rounding level.
            if bool(((diag.amin(-1) ** 2) > 1e-12 * scale).all()):
                return torch.cholesky_solve(h, chol).squeeze(-1)
    return (torch.linalg.pinv(g, hermitian=True) @ h).squeeze(-1)


def project_onto_basis(
    residuals: torch.Tensor,
    components: torch.Tensor,
    stddev: torch.Tensor,
    weights: torch.Tensor | None,
    prior: float,
) -> torch.Tensor:
    """Coefficients (SD units) of the (weighted, regularised) projection of residuals on a basis.

    Minimises ``Σ_v w_v ||r_v - Σ_j b_j σ_j ψ_j[v]||² + prior · ||b||²`` through
    :func:`solve_coefficients`. Inputs are trusted (checked by the caller).

    Args:
        residuals: (B, n, D) points minus the model's mean on the observed vertices.
        components: (K, n, D) the basis on those vertices.
        stddev: (K,) standard deviations.
        weights: (n,) or (B, n) per-point weights (mass times confidence), or None.
        prior: ridge weight ≥ 0.

    Returns:
        (B, K) float64 coefficients.
    """
    b_size, n_obs, d = residuals.shape
    k = components.shape[0]
    flat = components.reshape(k, -1)  # (K, n·D)
    resid = residuals.reshape(b_size, -1)  # (B, n·D)
    wc = _coord_weights(weights, d)
    if weights is None or weights.dim() == 1:
        gram = _gram(flat, wc)
        rhs = (resid * wc if wc is not None else resid) @ flat.T
        n_eff = n_obs if weights is None else int((weights > 0).sum())
    else:
        # One K x K Gram per shape (wc is (B, n·D)): a loop over the batch keeps memory at K·n·D.
        gram = torch.stack([_gram(flat, wc[i]) for i in range(b_size)])
        rhs = (resid * wc) @ flat.T
        n_eff = int((weights > 0).sum(-1).min())
    return solve_coefficients(gram, rhs, stddev.double(), prior, n_eff * d)


def _tracing() -> bool:
    """True under ONNX export, TorchScript tracing or torch.compile.

    There, checks that read tensor values cannot run.
    """
    return bool(
        torch.jit.is_tracing() or torch.onnx.is_in_onnx_export() or torch.compiler.is_compiling()
    )
