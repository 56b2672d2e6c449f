"""PCA and weighted PCA of vertex sets in correspondence.

Thesis §4.4.1, eq. 4.5-4.6 (weighted PCA): with ``Y`` the centred data and ``M`` the per-vertex
mass (e.g. the triangle-area mass matrix), solve the S x S eigenproblem ``Y M Yᵀ V = λ V`` and set
``Ψ = Yᵀ V / √λ``, which is orthonormal in the metric M (``Ψᵀ M Ψ = I``). Without weights M = I and
this is the classical Gram-matrix (snapshot) PCA. When there are more samples than coordinates the
covariance route (an eigenproblem of size N·D) is used instead.

Both routes accumulate in float64 over column (or row) blocks, so the centred data is never
copied whole: peak memory stays near the input plus the output basis.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite
from torchcranio._linalg import eigh_descending
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError

__all__ = ["PCAResult", "pca", "normalise_mass", "eigh_descending"]

# Block width (columns of the S x N·D data) for the float64 accumulations: ~8 M values a block.
_BLOCK_VALUES = 1 << 23


class PCAResult(NamedTuple):
    """Result of :func:`pca`.

    Attributes:
        mean: (N, D) sample mean.
        components: (K, N, D) principal directions, orthonormal in the metric of the weights,
            by decreasing variance.
        stddev: (K,) standard deviations, ``sqrt(λ / (S - 1))``.
        total_variance: sum of all sample variances (in the weighted metric), so that
            ``stddev² / total_variance`` is each component's fraction of the total.
        n_samples: S.
    """

    mean: torch.Tensor
    components: torch.Tensor
    stddev: torch.Tensor
    total_variance: float
    n_samples: int


def normalise_mass(weights: torch.Tensor) -> torch.Tensor:
    """Per-vertex mass scaled to mean 1.

    Uniform mass then gives plain PCA, and standard deviations keep the data's units.
    """
    return weights / weights.mean()


def pca(
    data: Any,
    weights: Any = None,
    n_components: int | None = None,
    rtol: float = 1e-10,
    method: str = "auto",
    noise_rtol: float | None = None,
    n_iter: int = 4,
    generator: torch.Generator | None = None,
) -> PCAResult:
    """Principal component analysis of S vertex sets (S, N, D), weighted by a per-vertex mass.

    Args:
        data: (S, N, D) vertex sets in correspondence (S ≥ 2), any float dtype.
        weights: (N,) positive per-vertex mass (thesis eq. 4.5), scaled internally to mean 1
            (:func:`normalise_mass`); None for ordinary PCA.
        n_components: keep at most this many components (default: all with variance above
            ``rtol`` times the largest, at most S - 1).
        rtol: relative threshold under which variances count as zero.
        noise_rtol: components whose per-vertex RMS displacement (σ / √N) is at most this
            times the mean shape's RMS radius are alignment / rounding residue: they are
            dropped with a warning, and :class:`DegenerateInputError` is raised when no
            component is above that floor (e.g. rigidly moved copies of one mesh). Default
            ``max(1e-9, 64 · eps)`` of the data's dtype (float32: 7.6e-6, float64: 1e-9); 0
            turns the floor off.
        method: ``"gram"`` (S x S eigenproblem), ``"covariance"`` (N·D x N·D), ``"randomized"``
            (Halko, Martinsson & Tropp 2011: a randomized range finder with ``n_iter`` power
            iterations over the data, for ``n_components`` ≪ S; needs ``n_components``), or
            ``"auto"``: Gram when S ≤ N·D, else covariance.
        n_iter: power iterations of the randomized method (each is one pass over the data).
        generator: random generator of the randomized method (reproducible results).

    Returns:
        :class:`PCAResult` in the input's floating dtype (float32 input → float32 basis);
        the accumulations are float64.

    Example:
        >>> res = pca(torch.randn(10, 50, 3))
        >>> res.components.shape, res.stddev.shape
        (torch.Size([9, 50, 3]), torch.Size([9]))
    """
    x = _check_data(data)
    s, n, d = x.shape
    p = n * d
    w = None if weights is None else _check_mass(weights, n, x.device)
    noise_rtol = _check_options(x.dtype, n_components, method, noise_rtol)

    flat = x.reshape(s, p)
    wc = None if w is None else w.repeat_interleave(d)  # (P,) coordinate weights
    mean = torch.zeros(p, dtype=torch.float64, device=x.device)
    # Blocks small against the data too (1/16 of it), so the float64 temporaries stay a
    # fraction of the input whatever its size.
    block = max(1, min(_BLOCK_VALUES, (s * p) // 16) // s)
    for j in range(0, p, block):
        mean[j : j + block] = flat[:, j : j + block].double().mean(0)

    if method == "randomized":
        evals, basis, sum_sq = _randomized_route(
            flat, mean, wc, block, int(n_components), int(n_iter), generator
        )
    elif method == "gram" or (method == "auto" and s <= p):
        evals, basis, sum_sq = _gram_route(flat, mean, wc, block)
    else:
        evals, basis, sum_sq = _covariance_route(flat, mean, wc)
    total = sum_sq / (s - 1)
    if total <= 0:
        raise DegenerateInputError("data: all samples are identical; there is no variation")
    keep = int((evals > rtol * evals[0]).sum())
    keep = _above_noise_floor(evals, keep, mean.reshape(n, d), s, noise_rtol)
    if n_components is not None:
        keep = min(keep, int(n_components))
    keep = max(1, keep)
    evals = evals[:keep]
    comps = basis(keep)
    # Eigenvectors have arbitrary signs: make each component's largest coordinate positive so
    # that results are reproducible across routes and machines.
    lo, hi = torch.aminmax(comps, dim=1)  # no |comps| copy: compare the extremes instead
    comps.mul_(torch.where(hi >= -lo, 1.0, -1.0).to(comps.dtype)[:, None])  # in place
    comps = comps.to(x.dtype)
    comps = comps.reshape(keep, n, d)
    stddev = (evals / (s - 1)).sqrt().to(x.dtype)
    return PCAResult(mean.to(x.dtype).reshape(n, d), comps, stddev, total, s)


def _check_data(data: Any) -> torch.Tensor:
    """(S, N, D) floating data with S ≥ 2, checked finite block by block."""
    x = as_tensor(data, "data")
    if x.dim() != 3 or x.shape[0] < 2 or x.shape[1] < 1:
        raise ShapeError(f"data: expected shape (S, N, D) with S ≥ 2, got {tuple(x.shape)}")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    s, n, d = x.shape
    # Blockwise finiteness check: a whole-array isfinite mask would cost a quarter of the data.
    rows = max(1, _BLOCK_VALUES // (n * d))
    for i in range(0, s, rows):
        check_finite(x[i : i + rows], "data")
    return x


def _check_mass(weights: Any, n: int, device: torch.device) -> torch.Tensor:
    """(N,) float64 positive mass scaled to mean 1."""
    w = as_tensor(weights, "weights").to(dtype=torch.float64, device=device)
    if w.shape != (n,):
        raise ShapeError(f"weights: expected shape ({n},), got {tuple(w.shape)}")
    check_finite(w, "weights")
    if bool((w <= 0).any()):
        raise ParameterError("weights: expected a positive mass at every vertex")
    return normalise_mass(w)


def _check_options(
    dtype: torch.dtype, n_components: int | None, method: str, noise_rtol: float | None
) -> float:
    """Check pca's options; returns the noise floor (its default for the data's dtype)."""
    if noise_rtol is None:
        noise_rtol = max(1e-9, 64 * torch.finfo(dtype).eps)
    elif not noise_rtol >= 0:
        raise ParameterError(f"noise_rtol: expected a number ≥ 0, got {noise_rtol!r}")
    if n_components is not None and int(n_components) < 1:
        raise ParameterError(f"n_components: expected ≥ 1, got {n_components}")
    if method not in ("auto", "gram", "covariance", "randomized"):
        raise ParameterError(
            f"method: expected 'auto', 'gram', 'covariance' or 'randomized', got {method!r}"
        )
    if method == "randomized" and n_components is None:
        raise ParameterError("n_components: the randomized method needs the number to keep")
    return noise_rtol


def _above_noise_floor(
    evals: torch.Tensor, keep: int, mean: torch.Tensor, s: int, noise_rtol: float
) -> int:
    """How many of the leading ``keep`` eigenvalues are above the noise floor.

    A component of standard deviation σ moves each of the N vertices by σ / √N on average (its
    direction has unit norm); when that is at most ``noise_rtol`` times the RMS radius of the
    mean shape it is what the alignment's tolerance and rounding leave behind (rigidly moved
    copies of one mesh give σ ≈ 1e-12 mm in float64, 1e-5 mm in float32), not variation. Such
    components are dropped with a warning; when none is left the data have no variation at all.
    """
    n = mean.shape[0]
    radius = float((mean - mean.mean(0)).square().sum(-1).mean().sqrt())
    floor_sd = noise_rtol * radius * math.sqrt(n)
    sd = (evals[:keep].clamp_min(0) / (s - 1)).sqrt()
    real = int((sd > floor_sd).sum())
    if real == 0:
        raise DegenerateInputError(
            f"data: the {s} samples differ only at the rounding / alignment level (largest "
            f"standard deviation {float(sd[0]):.3g} ≤ noise floor {floor_sd:.3g}, "
            f"{noise_rtol:g} × the mean's RMS radius per vertex): no shape variation to model "
            "(copies of one mesh, moved rigidly?)"
        )
    if real < keep:
        warnings.warn(
            f"pca: dropped {keep - real} of {keep} components at the noise floor (standard "
            f"deviations ≤ {floor_sd:.3g}); they hold rounding / alignment residue, not variation",
            stacklevel=3,
        )
    return real


def _gram_route(flat: torch.Tensor, mean: torch.Tensor, wc: torch.Tensor | None, block: int):
    """Eigenvalues of ``Y M Yᵀ`` (S x S) and a function building ``Ψ = Yᵀ V / √λ`` blockwise."""
    s, p = flat.shape
    gram = torch.zeros(s, s, dtype=torch.float64, device=flat.device)
    for j in range(0, p, block):
        yb = flat[:, j : j + block].to(torch.float64, copy=True).sub_(mean[j : j + block])
        gram.addmm_(yb * wc[j : j + block] if wc is not None else yb, yb.T)
    evals, evecs = eigh_descending(gram)

    def basis(k: int) -> torch.Tensor:
        out = torch.empty(k, p, dtype=flat.dtype, device=flat.device)
        scaled = evecs[:, :k] / evals[:k].sqrt()  # (S, k)
        for j in range(0, p, block):
            yb = flat[:, j : j + block].to(torch.float64, copy=True).sub_(mean[j : j + block])
            out[:, j : j + block] = scaled.T @ yb
        return out

    return evals, basis, float(torch.diagonal(gram).sum())


def _covariance_route(flat: torch.Tensor, mean: torch.Tensor, wc: torch.Tensor | None):
    """Eigen-decomposition of ``M^½ Yᵀ Y M^½`` (P x P), for S > P; ``Ψ = M^-½ U``."""
    s, p = flat.shape
    cov = torch.zeros(p, p, dtype=torch.float64, device=flat.device)
    rows = max(1, _BLOCK_VALUES // p)
    root = None if wc is None else wc.sqrt()
    for i in range(0, s, rows):
        yb = flat[i : i + rows].to(torch.float64, copy=True).sub_(mean)
        if root is not None:
            yb.mul_(root)
        cov.addmm_(yb.T, yb)
    evals, evecs = eigh_descending(cov)

    def basis(k: int) -> torch.Tensor:
        u = evecs[:, :k].T
        return (u / root if root is not None else u).to(flat.dtype)

    return evals, basis, float(torch.diagonal(cov).sum())


def _randomized_route(
    flat: torch.Tensor,
    mean: torch.Tensor,
    wc: torch.Tensor | None,
    block: int,
    k: int,
    n_iter: int,
    generator: torch.Generator | None,
):
    """Leading eigenpairs of ``Y M Yᵀ`` by a randomized range finder.

    Halko et al. 2011, alg. 4.4; each product ``Y M Yᵀ Q`` is one blockwise float64 pass over the
    data.
    """
    s, p = flat.shape
    width = min(s, k + 10)  # oversampling
    sum_sq = 0.0

    def gram_times(q: torch.Tensor) -> torch.Tensor:
        nonlocal sum_sq
        out = torch.zeros(s, q.shape[1], dtype=torch.float64, device=flat.device)
        sq = 0.0
        for j in range(0, p, block):
            yb = flat[:, j : j + block].to(torch.float64, copy=True).sub_(mean[j : j + block])
            yw = yb * wc[j : j + block] if wc is not None else yb
            out.addmm_(yb, yw.T @ q)
            sq += float((yw * yb).sum())
        sum_sq = sq
        return out

    q = torch.randn(s, width, generator=generator, dtype=torch.float64).to(flat.device)
    q = torch.linalg.qr(gram_times(q)).Q
    for _ in range(max(0, n_iter)):
        q = torch.linalg.qr(gram_times(q)).Q
    small = q.T @ gram_times(q)  # (l, l) projection of the Gram matrix onto the range
    evals, vecs = eigh_descending(0.5 * (small + small.T))
    evecs = q @ vecs  # approximate eigenvectors of the S x S Gram matrix

    def basis(kk: int) -> torch.Tensor:
        out = torch.empty(kk, p, dtype=flat.dtype, device=flat.device)
        scaled = evecs[:, :kk] / evals[:kk].clamp_min(1e-300).sqrt()
        for j in range(0, p, block):
            yb = flat[:, j : j + block].to(torch.float64, copy=True).sub_(mean[j : j + block])
            out[:, j : j + block] = scaled.T @ yb
        return out

    return evals, basis, sum_sq
