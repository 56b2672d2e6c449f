"""The Gaussian kernel of CPD's motion-coherence prior: products, low-rank forms, extension.

Myronenko & Song 2010, §5 (G_ij = exp(−‖y_i − y_j‖² / 2β²)) and §5.1 (the fast variant keeps the k
leading eigenpairs G ≈ Q Λ Qᵀ). Two ways to find them without forming G when M is large:

- Lanczos: scipy's ``eigsh`` (ARPACK) driven by a product ``G v`` that is either a dense matrix
  product (small M) or a chunked kernel pass (large M);
- Nyström (Williams & Seeger 2001): the kernel between all points and m random landmarks,
  C = G[:, L], gives G ≈ C G_LL⁺ Cᵀ, whose leading eigenpairs cost O(M m²).

Either way the displacement field extends to any point z through the kernel with a fixed set of
support points: ``v(z) = Σ_j g(z, s_j) c_j`` (the Nyström extension of the eigenvectors).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse.linalg import LinearOperator, eigsh

from torchcranio.registration._cpd_estep import DEFAULT_BLOCK, exp_floor

__all__ = [
    "gaussian_kernel",
    "kernel_matmul",
    "LowRankKernel",
    "low_rank_kernel",
    "DENSE_KERNEL_BYTES",
]

# A dense M×M kernel is formed only up to this size (M = 8 000 in float64); above it every product
# with G is a chunked pass that recomputes the kernel block by block.
DENSE_KERNEL_BYTES = 512 * 1024 * 1024
# "auto" uses Lanczos up to this many points: ARPACK needs ~100 products with G for k = 50
# (7.6 s at M = 6 000 on one core, against 0.1 s for Nyström with the same leading spectrum).
LANCZOS_AUTO_LIMIT = 2000


def _exponent_factors(a: torch.Tensor, b: torch.Tensor, beta: float):
    """Augmented rows whose product is −‖a_i − b_j‖² / 2β²."""
    inv = 0.5 / (beta * beta)
    ones_a = torch.ones(a.shape[0], 1, dtype=a.dtype)
    ones_b = torch.ones(b.shape[0], 1, dtype=b.dtype)
    aa = torch.cat([a * (2.0 * inv), (a * a).sum(1, keepdim=True) * (-inv), ones_a], 1)
    bb = torch.cat([b, ones_b, (b * b).sum(1, keepdim=True) * (-inv)], 1)
    return aa, bb


def gaussian_kernel(a: torch.Tensor, b: torch.Tensor, beta: float) -> torch.Tensor:
    """Dense Gaussian kernel ``exp(−‖a_i − b_j‖² / 2β²)``.

    Args:
        a: (P, D) points. b: (M, D) points, same units and dtype. beta: kernel width, same units.

    Returns:
        (P, M) tensor.
    """
    aa, bb = _exponent_factors(a, b, beta)
    return (aa @ bb.T).clamp_(exp_floor(a.dtype), 0.0).exp_()


def kernel_matmul(
    a: torch.Tensor, b: torch.Tensor, v: torch.Tensor, beta: float, block: int = DEFAULT_BLOCK
) -> torch.Tensor:
    """``g(a, b) @ v`` without holding the (P, M) kernel: rows of ``a`` in blocks.

    Args:
        a: (P, D) points. b: (M, D) kernel centres. v: (M, C) coefficients. beta: kernel width.
        block: elements of the reused kernel buffer.

    Returns:
        (P, C) tensor.
    """
    p, m = a.shape[0], b.shape[0]
    aa, bb = _exponent_factors(a, b, beta)
    out = torch.empty(p, v.shape[1], dtype=v.dtype)
    rows = max(1, min(p, block // max(m, 1)))
    buf = torch.empty(rows * m, dtype=a.dtype)
    floor = exp_floor(a.dtype)
    for start in range(0, p, rows):
        stop = min(p, start + rows)
        k = buf[: (stop - start) * m].view(stop - start, m)
        torch.mm(aa[start:stop], bb.T, out=k)
        k.clamp_(floor, 0.0).exp_()
        torch.mm(k, v, out=out[start:stop])
    return out


@dataclass
class LowRankKernel:
    """k leading eigenpairs of the kernel on the source points, and their extension.

    Attributes:
        q: (M, k) orthonormal eigenvectors.
        lam: (k,) eigenvalues, descending.
        support: (S, D) kernel centres of the extension (the source points, or the landmarks).
        extension: (S, k) so that the eigenvectors at any z are ``g(z, support) @ extension``.
    """

    q: torch.Tensor
    lam: torch.Tensor
    support: torch.Tensor
    extension: torch.Tensor

    def matmul(self, v: torch.Tensor) -> torch.Tensor:
        """``Q Λ Qᵀ v`` for v (M, C)."""
        return self.q @ (self.lam[:, None] * (self.q.T @ v))

    def field_coefficients(self, displacement: torch.Tensor) -> torch.Tensor:
        """Coefficients c (S, D) on ``support`` whose field ``g(z, support) c`` is the low-rank
        field with the given (M, D) displacement ``Q Λ Qᵀ W`` of the source points.

        Taking the displacement rather than W avoids multiplying W's rounding by Λ.
        """
        return self.extension @ (self.q.T @ displacement)


def _lanczos(y: torch.Tensor, beta: float, k: int) -> LowRankKernel:
    m = y.shape[0]
    y64 = y.double()
    if m * m * 8 <= DENSE_KERNEL_BYTES:
        g = gaussian_kernel(y64, y64, beta).numpy()
        op = LinearOperator((m, m), matvec=lambda v: g @ v, matmat=lambda v: g @ v, dtype=float)
    else:

        def apply(v: np.ndarray) -> np.ndarray:
            vv = torch.from_numpy(np.ascontiguousarray(v.reshape(m, -1), dtype=np.float64))
            return kernel_matmul(y64, y64, vv, beta).numpy().reshape(v.shape)

        op = LinearOperator((m, m), matvec=apply, matmat=apply, dtype=float)
    # A fixed start vector keeps the result deterministic.
    v0 = np.ones(m) / np.sqrt(m)
    lam, q = eigsh(op, k=k, which="LA", v0=v0)
    order = np.argsort(lam)[::-1]
    lam_t = torch.from_numpy(np.ascontiguousarray(lam[order])).to(y.dtype)
    q_t = torch.from_numpy(np.ascontiguousarray(q[:, order])).to(y.dtype)
    # Nyström extension of an exact eigenvector: q(z) = g(z, Y) q / λ.
    return LowRankKernel(q=q_t, lam=lam_t, support=y, extension=q_t / lam_t)


def _nystrom(y: torch.Tensor, beta: float, k: int, landmarks: int | None, seed: int):
    m = y.shape[0]
    n_land = min(m, landmarks if landmarks is not None else max(4 * k, k + 50))
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(m, generator=gen)[:n_land]
    y64 = y.double()
    land = y64[idx]
    s, v = torch.linalg.eigh(gaussian_kernel(land, land, beta))
    # Drop the numerically null directions of G_LL before taking its inverse square root.
    keep = s > s[-1] * 1e-10
    proj = v[:, keep] * s[keep].rsqrt()
    z = gaussian_kernel(y64, land, beta) @ proj  # (M, r), G ≈ Z Zᵀ
    sig, e = torch.linalg.eigh(z.T @ z)
    sig, e = sig.flip(0)[:k], e.flip(1)[:, :k]
    sig = sig.clamp(min=torch.finfo(torch.float64).tiny)
    rot = e * sig.rsqrt()
    q = z @ rot
    return LowRankKernel(
        q=q.to(y.dtype),
        lam=sig.to(y.dtype),
        support=land.to(y.dtype),
        extension=(proj @ rot).to(y.dtype),
    )


def low_rank_kernel(
    y: torch.Tensor,
    beta: float,
    k: int,
    method: str = "auto",
    landmarks: int | None = None,
    seed: int = 0,
) -> LowRankKernel:
    """The k leading eigenpairs of the Gaussian kernel on ``y`` (CPD §5.1).

    Args:
        y: (M, D) points (normalised frame). beta: kernel width, same units.
        k: number of eigenpairs, 1 ≤ k < M.
        method: ``"lanczos"`` (ARPACK on exact kernel products), ``"nystrom"`` (random
            landmarks) or ``"auto"`` (Lanczos up to 2 000 points, else Nyström).
        landmarks: Nyström landmark count (default max(4k, k + 50)).
        seed: Nyström landmark sampling seed.

    Returns:
        :class:`LowRankKernel`.
    """
    if method == "auto":
        method = "lanczos" if y.shape[0] <= LANCZOS_AUTO_LIMIT else "nystrom"
    if method == "lanczos":
        return _lanczos(y, beta, k)
    return _nystrom(y, beta, k, landmarks, seed)
