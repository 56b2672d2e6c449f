"""The Gaussian kernel of CPD's motion-coherence prior: products, low-rank forms, extension.

Myronenko & Song 2010, §5 (G_ij = exp(−‖y_i − y_j‖² / 2β²)) and §5.1 (the fast variant keeps the k
leading eigenpairs G ≈ Q Λ Qᵀ). Two ways to find them without forming G when M is large:

- Lanczos: scipy's ``eigsh`` (ARPACK) driven by a product ``G v`` that is either a dense matrix
  product (small M) or a chunked kernel pass (large M);
- Nyström (Williams & Seeger 2001): the kernel between all points and m random landmarks,
  C = G[:, L], gives G ≈ C G_LL⁺ Cᵀ, whose leading eigenpairs cost O(M m²).

Either way the displacement field extends to any point z through the kernel with a fixed set of
support points: ``v(z) = Σ_j g(z, s_j) c_j`` (the Nyström extension of the eigenvectors).

The batched forms take B padded point sets ``(B, M, D)`` with a (B, M) mask. The kernel of a
padded row is zero (or −1 on its diagonal for an eigendecomposition, so that its eigenvalues sort
below every real one), so padded rows never enter a pair's eigenpairs, products or solves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.sparse.linalg import LinearOperator, eigsh

from torchcranio.registration.cpd_estep import DEFAULT_BLOCK, exp_floor

__all__ = [
    "gaussian_kernel",
    "kernel_matmul",
    "LowRankKernel",
    "low_rank_kernel",
    "masked_kernel",
    "kernel_matmul_batched",
    "exact_eigenpairs_batched",
    "lanczos_batched",
    "nystrom_batched",
    "DENSE_KERNEL_BYTES",
]

# A dense M×M kernel is formed only up to this size (M = 8 000 in float64); above it every product
# with G is a chunked pass that recomputes the kernel block by block.
DENSE_KERNEL_BYTES = 512 * 1024 * 1024
# "auto" uses Lanczos up to this many points: ARPACK needs ~100 products with G for k = 50
# (7.6 s at M = 6 000 on one core, against 0.1 s for Nyström with the same leading spectrum).
LANCZOS_AUTO_LIMIT = 2000


def _exponent_factors(a: torch.Tensor, b: torch.Tensor, beta: float | torch.Tensor):
    """Augmented rows whose product is −‖a_i − b_j‖² / 2β² (any leading batch axes).

    ``beta`` is a number or a tensor of the leading batch shape (one width per pair).
    """
    inv = 0.5 / (torch.as_tensor(beta, dtype=a.dtype, device=a.device) ** 2)
    inv = inv[..., None, None]
    ones_a = a.new_ones(a.shape[:-1] + (1,))
    ones_b = b.new_ones(b.shape[:-1] + (1,))
    aa = torch.cat([a * (2.0 * inv), (a * a).sum(-1, keepdim=True) * (-inv), ones_a], -1)
    bb = torch.cat([b, ones_b, (b * b).sum(-1, keepdim=True) * (-inv)], -1)
    return aa, bb


def gaussian_kernel(a: torch.Tensor, b: torch.Tensor, beta: float | torch.Tensor) -> torch.Tensor:
    """Dense Gaussian kernel ``exp(−‖a_i − b_j‖² / 2β²)``.

    Args:
        a: (P, D) or (B, P, D) points.
        b: (M, D) or (B, M, D) points, same units and dtype.
        beta: kernel width, same units (a number, or (B,) widths).

    Returns:
        (P, M) or (B, P, M) tensor.
    """
    aa, bb = _exponent_factors(a, b, beta)
    return (aa @ bb.transpose(-1, -2)).clamp_(exp_floor(a.dtype), 0.0).exp_()


def masked_kernel(y: torch.Tensor, mask: torch.Tensor, beta: float, pad_diagonal: float = 0.0):
    """The (B, M, M) kernel of padded point sets, zero on padded rows and columns.

    Args:
        y: (B, M, D) points.
        mask: (B, M) bool, True = real point.
        beta: kernel width.
        pad_diagonal: value on the diagonal of padded rows (−1 sorts their eigenvalues last).

    Returns:
        (B, M, M) tensor.
    """
    mf = mask.to(y.dtype)
    g = gaussian_kernel(y, y, beta) * (mf[:, :, None] * mf[:, None, :])
    if pad_diagonal != 0.0:
        g.diagonal(dim1=1, dim2=2).add_((1.0 - mf) * pad_diagonal)
    return g


def kernel_matmul(
    a: torch.Tensor, b: torch.Tensor, v: torch.Tensor, beta: float, block: int = DEFAULT_BLOCK
) -> torch.Tensor:
    """``g(a, b) @ v`` without holding the (P, M) kernel: rows of ``a`` in blocks.

    Args:
        a: (P, D) points.
        b: (M, D) kernel centres.
        v: (M, C) coefficients.
        beta: kernel width.
        block: elements of the reused kernel buffer.

    Returns:
        (P, C) tensor.
    """
    return kernel_matmul_batched(a[None], b[None], v[None], beta, block=block)[0]


def kernel_matmul_batched(
    a: torch.Tensor,
    b: torch.Tensor,
    v: torch.Tensor,
    beta: float | torch.Tensor,
    block: int = DEFAULT_BLOCK,
) -> torch.Tensor:
    """:func:`kernel_matmul` for B pairs: ``g(a_b, b_b) @ v_b`` in blocks of rows.

    Padded centres contribute nothing when their rows of ``v`` are zero.

    Args:
        a: (B, P, D) points.
        b: (B, M, D) centres.
        v: (B, M, C).
        beta: width, or (B,) widths.
        block: elements of the reused (B, rows, M) buffer.

    Returns:
        (B, P, C) tensor.
    """
    n_batch, p, m = a.shape[0], a.shape[1], b.shape[1]
    aa, bb = _exponent_factors(a, b, beta)
    bbt = bb.transpose(1, 2)
    out = v.new_empty(n_batch, p, v.shape[2])
    rows = max(1, min(p, block // max(n_batch * m, 1)))
    buf = a.new_empty(n_batch * rows * m)
    floor = exp_floor(a.dtype)
    for start in range(0, p, rows):
        stop = min(p, start + rows)
        k = buf[: n_batch * (stop - start) * m].view(n_batch, stop - start, m)
        torch.bmm(aa[:, start:stop], bbt, out=k)
        k.clamp_(floor, 0.0).exp_()
        out[:, start:stop] = torch.bmm(k, v)
    return out


@dataclass
class LowRankKernel:
    """k leading eigenpairs of the kernel on the source points, and their extension.

    Batched kernels have a leading B axis on each attribute; a pair whose rank is below k has
    zero columns of ``q`` and ``extension`` with eigenvalue 1, which change no product.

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
        return self.q @ (self.lam[..., :, None] * (self.q.transpose(-1, -2) @ v))

    def field_coefficients(self, displacement: torch.Tensor) -> torch.Tensor:
        """Coefficients c (S, D) on ``support`` that reproduce the low-rank field.

        The field ``g(z, support) c`` is the low-rank field with the given (M, D) displacement ``Q Λ
        Qᵀ W`` of the source points.

        Taking the displacement rather than W avoids multiplying W's rounding by Λ.
        """
        return self.extension @ (self.q.transpose(-1, -2) @ displacement)


def _lanczos(y: torch.Tensor, beta: float, k: int) -> LowRankKernel:
    m = y.shape[0]
    y64 = y.double()
    if m * m * 8 <= DENSE_KERNEL_BYTES:
        g = gaussian_kernel(y64, y64, beta).cpu().numpy()
        op = LinearOperator((m, m), matvec=lambda v: g @ v, matmat=lambda v: g @ v, dtype=float)
    else:

        def apply(v: np.ndarray) -> np.ndarray:
            vv = torch.from_numpy(np.ascontiguousarray(v.reshape(m, -1), dtype=np.float64))
            out = kernel_matmul(y64, y64, vv.to(y.device), beta)
            return out.cpu().numpy().reshape(v.shape)

        op = LinearOperator((m, m), matvec=apply, matmat=apply, dtype=float)
    # A fixed start vector keeps the result deterministic.
    v0 = np.ones(m) / np.sqrt(m)
    lam, q = eigsh(op, k=k, which="LA", v0=v0)
    order = np.argsort(lam)[::-1]
    lam_t = torch.from_numpy(np.ascontiguousarray(lam[order])).to(y.device, y.dtype)
    q_t = torch.from_numpy(np.ascontiguousarray(q[:, order])).to(y.device, y.dtype)
    # Nyström extension of an exact eigenvector: q(z) = g(z, Y) q / λ.
    return LowRankKernel(q=q_t, lam=lam_t, support=y, extension=q_t / lam_t)


def exact_eigenpairs_batched(
    y: torch.Tensor, mask: torch.Tensor, beta: float, k: int
) -> LowRankKernel:
    """The k leading eigenpairs of each pair's kernel by one batched dense eigendecomposition.

    O(M³) per pair: the choice on a GPU; on a CPU ARPACK (:func:`lanczos_batched`) is 10-25x
    faster for k ≪ M (measured at M = 1 000-2 000, k = 30).

    Args:
        y: (B, M, D) points, padded rows zero.
        mask: (B, M) bool.
        beta: kernel width.
        k: eigenpairs per pair, below every pair's point count.

    Returns:
        Batched :class:`LowRankKernel` whose support is ``y`` (zero extension on padded rows).
    """
    s, v = torch.linalg.eigh(masked_kernel(y.double(), mask, beta, pad_diagonal=-1.0))
    lam = s.flip(-1)[:, :k]
    q = v.flip(-1)[:, :, :k] * mask[:, :, None]
    # Nyström extension of an exact eigenvector: q(z) = g(z, Y) q / λ.
    ext = q / lam[:, None, :]
    return LowRankKernel(q=q.to(y.dtype), lam=lam.to(y.dtype), support=y, extension=ext.to(y.dtype))


def lanczos_batched(y: torch.Tensor, mask: torch.Tensor, beta: float, k: int) -> LowRankKernel:
    """The k leading eigenpairs of each pair's kernel by ARPACK, padded into one batched kernel.

    ARPACK factorises one matrix at a time, so this one-off step (before the EM) visits the pairs
    in turn; each pair's eigenpairs are exactly those of a call with its real points alone.

    Args:
        y: (B, M, D) points, padded rows zero.
        mask: (B, M) bool.
        beta: kernel width.
        k: eigenpairs per pair, below every pair's point count.

    Returns:
        Batched :class:`LowRankKernel` whose support is ``y`` (zero extension on padded rows).
    """
    q = y.new_zeros(y.shape[0], y.shape[1], k)
    lam = y.new_ones(y.shape[0], k)
    for b in range(y.shape[0]):
        one = _lanczos(y[b][mask[b]], beta, k)
        q[b, mask[b]] = one.q
        lam[b] = one.lam
    return LowRankKernel(q=q, lam=lam, support=y, extension=q / lam[:, None, :])


def _landmark_rows(mask: torch.Tensor, n_land: list[int], seed: int) -> torch.Tensor:
    """(B, L) rows of each pair's landmarks: seed-fixed random picks among its real rows.

    The draw depends on a pair's own point count only, so that a pair gets the same landmarks
    alone or in any batch; only these index draws (not the arithmetic) visit the pairs in turn.
    """
    size = max(n_land)
    rows = torch.zeros(mask.shape[0], size, dtype=torch.long, device=mask.device)
    counts = mask.sum(1).tolist()
    for b, (m_b, n_b) in enumerate(zip(counts, n_land)):
        gen = torch.Generator().manual_seed(seed)
        pick = torch.randperm(m_b, generator=gen)[:n_b].to(mask.device)
        rows[b, :n_b] = mask[b].nonzero()[:, 0][pick]
    return rows


def nystrom_batched(
    y: torch.Tensor,
    mask: torch.Tensor,
    beta: float,
    k: list[int],
    landmarks: int | None = None,
    seed: int = 0,
) -> LowRankKernel:
    """Nyström approximation of each pair's kernel, k[b] leading eigenpairs, in one program.

    Each pair draws ``min(M_b, landmarks)`` landmarks (default max(4k, k + 50)); the padded
    landmark sets are solved together.

    Args:
        y: (B, M, D) points, padded rows zero.
        mask: (B, M) bool.
        beta: kernel width.
        k: (B,) eigenpairs per pair.
        landmarks: landmark count.
        seed: sampling seed.

    Returns:
        Batched :class:`LowRankKernel` with ``max(k)`` columns and the landmarks as support.
    """
    counts = mask.sum(1).tolist()
    n_land = [
        min(m_b, landmarks if landmarks is not None else max(4 * k_b, k_b + 50))
        for m_b, k_b in zip(counts, k)
    ]
    rows = _landmark_rows(mask, n_land, seed)
    n_batch, size = rows.shape
    land_mask = (
        torch.arange(size, device=y.device)[None] < torch.tensor(n_land, device=y.device)[:, None]
    )
    y64 = y.double()
    land = torch.gather(y64, 1, rows[:, :, None].expand(-1, -1, y.shape[2]))
    land = land * land_mask[:, :, None]
    s, v = torch.linalg.eigh(masked_kernel(land, land_mask, beta, pad_diagonal=-1.0))
    # Drop the numerically null directions of G_LL before taking its inverse square root; the
    # padded landmarks' eigenvalues (−1) go with them.
    keep = s > s[:, -1:] * 1e-10
    proj = v * torch.where(keep, s.clamp(min=torch.finfo(s.dtype).tiny).rsqrt(), 0.0)[:, None]
    proj = proj * land_mask[:, :, None]
    cross = gaussian_kernel(y64, land, beta) * (mask[:, :, None] & land_mask[:, None, :])
    z = cross @ proj  # (B, M, L), G ≈ Z Zᵀ; dropped directions are zero columns
    sig, e = torch.linalg.eigh(z.transpose(1, 2) @ z)
    k_max = max(k)
    sig, e = sig.flip(-1)[:, :k_max], e.flip(-1)[:, :, :k_max]
    # A pair keeps min(k_b, rank_b) columns; the rest become inert zero columns.
    valid = (
        torch.arange(k_max, device=y.device)[None]
        < torch.minimum(keep.sum(1), torch.tensor(k, device=y.device))[:, None]
    )
    sig = torch.where(valid, sig.clamp(min=torch.finfo(torch.float64).tiny), 1.0)
    rot = e * (sig.rsqrt() * valid)[:, None, :]
    return LowRankKernel(
        q=(z @ rot).to(y.dtype),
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
        y: (M, D) points (normalised frame).
        beta: kernel width, same units.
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
    mask = torch.ones(1, y.shape[0], dtype=torch.bool, device=y.device)
    lr = nystrom_batched(y[None], mask, beta, [k], landmarks, seed)
    return LowRankKernel(q=lr.q[0], lam=lr.lam[0], support=lr.support[0], extension=lr.extension[0])
