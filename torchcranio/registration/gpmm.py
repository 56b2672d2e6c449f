"""Gaussian-process deformation models over a template (GPMM; thesis §2.8, §4.3.1 eq. 4.2-4.3).

A deformation field ``u`` on the template's vertices is modelled as a Gaussian process with zero
mean and a matrix-valued kernel built, in the manner of the Basel Open Framework (Gerig et al.
2018), from Gaussian kernels at several scales whose amplitudes vary over the template's regions:

    k(x, y) = Σ_s a_s(x) a_s(y) exp(-‖x - y‖² / σ_s²) · I_3.

``a_s(x)`` is the standard deviation (millimetres) that scale ``s`` contributes at vertex ``x``:
a global amplitude times a per-region weight, blended across region borders so that samples have
no seams. A product ``a(x) a(y) g(x, y)`` of a positive-definite ``g`` stays positive definite, so
any weights give a valid kernel. Because the kernel is a scalar times ``I_3``, the three
coordinates are independent and share one scalar kernel on the V vertices: every computation
here works with that (V, V) kernel, and the (3V, 3V) one is its Kronecker product with ``I_3``.

What this module offers, as pure functions on tensors:

- :func:`kernel_matrix` / :func:`scalar_kernel`: the kernel between two point sets (small sets);
- :func:`kl_basis`: a low-rank Karhunen-Loève basis of the kernel on the template, by Nyström
  (on a subsample) or Lanczos (ARPACK with a chunked product); the (V, V) kernel is never formed;
- :func:`gp_posterior`: the posterior of the low-rank GP given noisy displacements at a few
  vertices, in closed form, as a mean and a covariance in the low-rank basis;
- :func:`gp_regression`: the exact posterior mean of the full GP given a few displacements
  (eq. 4.2; the adaptive template of eq. 4.3 is the template plus this mean);
- :func:`gp_fit`: a registration stage that fits the basis' coefficients to a scan from robust
  closest points, regularised by the prior (as in Scalismo's GPMM registration).

``torchcranio.models.gpmm`` wraps the basis as a :class:`~torchcranio.models.LinearModel`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_indices
from torchcranio.errors import ParameterError, ShapeError

__all__ = [
    "DEFAULT_REGION_WEIGHTS",
    "DeformationKernel",
    "GPFit",
    "GPPosterior",
    "KLBasis",
    "gp_fit",
    "gp_posterior",
    "gp_regression",
    "kernel_matrix",
    "kl_basis",
    "scalar_kernel",
]

# Per-region multipliers of each scale's amplitude (coarse → fine), in the spirit of the Basel
# Open Framework: the nose and mouth are the least regularised at fine scales, the ears the most
# (scans are noisiest there). Regions a template lacks are ignored; other vertices take 1.
DEFAULT_REGION_WEIGHTS: dict[str, tuple[float, ...]] = {
    "nose": (1.0, 1.2, 1.6),
    "mouth": (1.0, 1.2, 1.4),
    "eyes": (1.0, 1.1, 1.3),
    "ear_l": (1.0, 0.8, 0.6),
    "ear_r": (1.0, 0.8, 0.6),
}


def _as_points(x: Any, name: str) -> torch.Tensor:
    p = as_tensor(x, name)
    p = p if p.is_floating_point() else p.double()
    if p.dim() != 2 or p.shape[1] != 3:
        raise ShapeError(f"{name}: expected shape (N, 3), got {tuple(p.shape)}")
    check_finite(p, name)
    return p


@dataclass(frozen=True)
class DeformationKernel:
    """A multi-scale Gaussian deformation kernel with per-region amplitudes.

    Args:
        scales: (S,) Gaussian widths σ_s, millimetres (``exp(-d² / σ_s²)``).
        amplitudes: (S,) standard deviation of each scale's deformation, millimetres, per
            coordinate.
        region_weights: region name → (S,) multipliers of the amplitudes on that region's
            vertices (default :data:`DEFAULT_REGION_WEIGHTS`); {} for one amplitude everywhere.
        blend: the region weights are smoothed over the template with a Gaussian of width
            ``blend × σ_s`` before use, so that a scale's amplitude changes no faster than the
            scale itself; 0 keeps the sharp region borders.

    Example:
        >>> k = DeformationKernel(scales=(80.0, 30.0), amplitudes=(10.0, 3.0), region_weights={})
        >>> a = k.vertex_amplitudes(v)                         # (2, V)
        >>> a.shape
        torch.Size([2, 1423])
    """

    scales: tuple[float, ...] = (80.0, 40.0, 20.0)
    amplitudes: tuple[float, ...] = (12.0, 5.0, 2.0)
    region_weights: Mapping[str, tuple[float, ...]] = field(
        default_factory=lambda: dict(DEFAULT_REGION_WEIGHTS)
    )
    blend: float = 0.5

    def __post_init__(self) -> None:
        """Check the scales, amplitudes and region weights, and store them as floats."""
        object.__setattr__(self, "scales", tuple(float(s) for s in self.scales))
        object.__setattr__(self, "amplitudes", tuple(float(a) for a in self.amplitudes))
        n = len(self.scales)
        if n == 0 or len(self.amplitudes) != n:
            raise ParameterError(
                f"scales, amplitudes: expected the same number (≥ 1) of each, got {n} and "
                f"{len(self.amplitudes)}"
            )
        if not all(math.isfinite(s) and s > 0 for s in self.scales):
            raise ParameterError(f"scales: expected positive widths (mm), got {self.scales}")
        if not all(math.isfinite(a) and a >= 0 for a in self.amplitudes):
            raise ParameterError(f"amplitudes: expected values ≥ 0 (mm), got {self.amplitudes}")
        for name, w in self.region_weights.items():
            w = tuple(float(x) for x in w)
            if len(w) != n or not all(math.isfinite(x) and x >= 0 for x in w):
                raise ParameterError(
                    f"region_weights[{name!r}]: expected {n} multipliers ≥ 0, got {w}"
                )
        if not (math.isfinite(self.blend) and self.blend >= 0):
            raise ParameterError(f"blend: expected a number ≥ 0, got {self.blend}")

    @property
    def n_scales(self) -> int:
        """Number of kernel scales."""
        return len(self.scales)

    def vertex_amplitudes(
        self, vertices: Any, regions: Mapping[str, Any] | None = None, max_points: int = 1000
    ) -> torch.Tensor:
        """Each scale's amplitude a_s at each vertex.

        Args:
            vertices: (V, 3) template vertices, millimetres.
            regions: region name → (R,) int64 vertex ids (e.g. a template's ``.regions``);
                None or {} gives the global amplitudes everywhere.
            max_points: the blending averages the region weights over at most this many
                evenly spread vertices (a chunked (V, max_points) pass, never (V, V)).

        Returns:
            (S, V) amplitudes, millimetres, in the dtype of ``vertices``.
        """
        v = _as_points(vertices, "vertices")
        nv = v.shape[0]
        amp = torch.tensor(self.amplitudes, dtype=v.dtype)
        w = torch.ones(self.n_scales, nv, dtype=v.dtype)
        used = [r for r in (regions or {}) if r in self.region_weights]
        if not used:
            return amp[:, None] * w
        for r in used:
            ids = check_indices(regions[r], nv, f"regions[{r!r}]")
            w[:, ids] = torch.tensor(self.region_weights[r], dtype=v.dtype)[:, None]
        if self.blend > 0:
            sub = farthest_points(v, min(max_points, nv))
            for s, sigma in enumerate(self.scales):
                width = self.blend * sigma
                num = torch.zeros(nv, dtype=v.dtype)
                den = torch.zeros(nv, dtype=v.dtype)
                for lo in range(0, nv, 4096):
                    g = torch.exp(-_sqdist(v[lo : lo + 4096], v[sub]) / width**2)
                    num[lo : lo + 4096] = g @ w[s, sub]
                    den[lo : lo + 4096] = g.sum(1)
                w[s] = num / den
        return amp[:, None] * w


def _sqdist(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(N, M) squared distances by the expanded form.

    The expanded form is several times faster than ``cdist`` and its round-off (~1e-12 mm² at head
    sizes) is far below the kernels' widths.
    """
    d2 = x.square().sum(1)[:, None] + y.square().sum(1)[None, :] - 2.0 * (x @ y.T)
    return d2.clamp_min_(0.0)


def farthest_points(points: torch.Tensor, k: int, start: int = 0) -> torch.Tensor:
    """(k,) int64 ids of ``k`` evenly spread points of (N, 3) ``points``.

    Farthest-point sampling from ``start``; deterministic.
    """
    n = points.shape[0]
    k = min(k, n)
    ids = torch.empty(k, dtype=torch.long)
    d = torch.full((n,), float("inf"), dtype=points.dtype)
    cur = start
    for i in range(k):
        ids[i] = cur
        d = torch.minimum(d, (points - points[cur]).square().sum(1))
        cur = int(d.argmax())
    return ids


def scalar_kernel(x: Any, y: Any, scales: Any, ax: Any, ay: Any) -> torch.Tensor:
    """The scalar part of the kernel between two point sets: Σ_s a_s(x) a_s(y) exp(-d²/σ_s²).

    Args:
        x: (N, 3) points, millimetres.
        y: (M, 3) points, millimetres.
        scales: (S,) widths σ_s, millimetres.
        ax: (S, N) amplitudes at ``x``.
        ay: (S, M) amplitudes at ``y``.

    Returns:
        (N, M) kernel values, mm². Forms the whole (N, M) block: for small sets.
    """
    x, y = _as_points(x, "x"), _as_points(y, "y")
    sig = torch.as_tensor(scales, dtype=x.dtype)
    ax, ay = torch.as_tensor(ax, dtype=x.dtype), torch.as_tensor(ay, dtype=x.dtype)
    if ax.shape != (sig.numel(), x.shape[0]) or ay.shape != (sig.numel(), y.shape[0]):
        raise ShapeError(
            f"ax, ay: expected ({sig.numel()}, {x.shape[0]}) and ({sig.numel()}, {y.shape[0]}), "
            f"got {tuple(ax.shape)} and {tuple(ay.shape)}"
        )
    d2 = _sqdist(x, y.to(x.dtype))
    out = torch.zeros_like(d2)
    for s in range(sig.numel()):
        out += ax[s, :, None] * ay[s, None, :] * torch.exp(-d2 / sig[s] ** 2)
    return out


def kernel_matrix(x: Any, y: Any, scales: Any, ax: Any, ay: Any) -> torch.Tensor:
    """The matrix-valued kernel between two point sets, flattened.

    Entry ``(3i + c, 3j + d)`` is ``k(x_i, y_j)[c, d]``.

    Args:
        x: (N, 3) points, millimetres.
        y: (M, 3) points, millimetres.
        scales: (S,) widths σ_s, millimetres.
        ax: (S, N) amplitudes at ``x``.
        ay: (S, M) amplitudes at ``y``.

    Returns:
        (3N, 3M) kernel matrix, mm² (small sets only: it is formed in full).
    """
    k = scalar_kernel(x, y, scales, ax, ay)
    eye = torch.eye(3, dtype=k.dtype)
    return (k[:, None, :, None] * eye[None, :, None, :]).reshape(3 * k.shape[0], 3 * k.shape[1])


def _kernel_apply(
    x: torch.Tensor,
    y: torch.Tensor,
    sig: torch.Tensor,
    ax: torch.Tensor,
    ay: torch.Tensor,
    vec: torch.Tensor,
    chunk: int = 2048,
) -> torch.Tensor:
    """(N, k) product of the (N, M) scalar kernel with (M, k) ``vec``, ``chunk`` rows at a time.

    Fewer when M is large: a block holds at most ~4 M entries, 32 MB in float64.
    """
    chunk = max(1, min(chunk, 4_000_000 // max(y.shape[0], 1)))
    out = torch.empty(x.shape[0], vec.shape[1], dtype=x.dtype)
    for lo in range(0, x.shape[0], chunk):
        d2 = _sqdist(x[lo : lo + chunk], y)
        acc = torch.zeros(d2.shape[0], vec.shape[1], dtype=x.dtype)
        for s in range(sig.numel()):
            g = torch.exp(-d2 / sig[s] ** 2)
            acc += ax[s, lo : lo + chunk, None] * (g @ (ay[s, :, None] * vec))
        out[lo : lo + chunk] = acc
    return out


def _amplitudes(
    kernel: DeformationKernel, v: torch.Tensor, regions: Mapping[str, Any] | None, given: Any
) -> torch.Tensor:
    """(S, V) amplitudes: ``given`` when not None (checked), else the kernel's on ``v``."""
    if given is None:
        return kernel.vertex_amplitudes(v, regions)
    a = as_tensor(given, "amplitudes", dtype=v.dtype)
    if a.shape != (kernel.n_scales, v.shape[0]):
        raise ShapeError(
            f"amplitudes: expected ({kernel.n_scales}, {v.shape[0]}), got {tuple(a.shape)}"
        )
    check_finite(a, "amplitudes")
    return a


class KLBasis(NamedTuple):
    """A low-rank Karhunen-Loève basis of the scalar kernel on V vertices.

    Attributes:
        eigenvalues: (r,) eigenvalues of the (V, V) kernel matrix, mm², largest first; each is
            the variance of the deformation along its eigenvector, per coordinate.
        eigenvectors: (V, r) orthonormal eigenvectors. The GP's deformation is
            ``u = eigenvectors @ diag(sqrt(eigenvalues)) @ B`` with (r, 3) ``B ~ N(0, I)``.
    """

    eigenvalues: torch.Tensor
    eigenvectors: torch.Tensor


def kl_basis(
    vertices: Any,
    kernel: DeformationKernel | None = None,
    rank: int = 100,
    regions: Mapping[str, Any] | None = None,
    method: str = "nystrom",
    n_inducing: int | None = None,
    amplitudes: Any = None,
    chunk: int = 2048,
) -> KLBasis:
    """The leading eigenpairs of the kernel on a template's vertices (its discrete KL basis).

    Args:
        vertices: (V, 3) template vertices, millimetres.
        kernel: the :class:`DeformationKernel` (default one when None).
        rank: r, the number of scalar eigenpairs kept (the 3-D model has 3r components).
        regions: region name → vertex ids, for the per-region amplitudes.
        method: "nystrom" (eigendecomposition on ``n_inducing`` evenly spread vertices, extended
            to all and re-orthonormalised; exact when ``n_inducing`` = V) or "lanczos" (ARPACK
            on the (V, V) kernel through a chunked product; exact up to ARPACK's tolerance,
            slower: each product costs S·V² exponentials).
        n_inducing: Nyström subsample size; default ``min(V, max(4 r, 1000))``.
        amplitudes: (S, V) amplitudes overriding ``kernel.vertex_amplitudes``.
        chunk: rows of the kernel formed at a time.

    Returns:
        :class:`KLBasis` with r eigenpairs (fewer if the kernel's numerical rank is lower).

    Example:
        >>> basis = kl_basis(tpl.vertices, DeformationKernel(), rank=10, regions=tpl.regions,
        ...                  n_inducing=100)
        >>> basis.eigenvectors.shape
        torch.Size([1423, 10])
    """
    v = _as_points(vertices, "vertices").double()
    nv = v.shape[0]
    kernel = DeformationKernel() if kernel is None else kernel
    if isinstance(rank, bool) or not isinstance(rank, int) or not 1 <= rank <= nv:
        raise ParameterError(f"rank: expected an integer in [1, {nv}], got {rank!r}")
    a = _amplitudes(kernel, v, regions, amplitudes)
    sig = torch.tensor(kernel.scales, dtype=torch.float64)
    if method == "nystrom":
        m = min(nv, max(4 * rank, 1000)) if n_inducing is None else int(n_inducing)
        if not rank <= m <= nv:
            raise ParameterError(f"n_inducing: expected an integer in [{rank}, {nv}], got {m}")
        return _nystrom(v, sig, a, rank, m, chunk)
    if method == "lanczos":
        return _lanczos(v, sig, a, rank, chunk)
    raise ParameterError(f"method: expected 'nystrom' or 'lanczos', got {method!r}")


def _nystrom(
    v: torch.Tensor, sig: torch.Tensor, a: torch.Tensor, rank: int, m: int, chunk: int
) -> KLBasis:
    # K ≈ K_nm K_mm⁻¹ K_mn = B Bᵀ with B = K_nm U Λ^-1/2; the eigenpairs of B Bᵀ come from the
    # small Gram matrix Bᵀ B = W S² Wᵀ (eigenvectors B W S⁻¹), accumulated chunk by chunk.
    sub = farthest_points(v, m) if m < v.shape[0] else torch.arange(v.shape[0])
    kmm = scalar_kernel(v[sub], v[sub], sig, a[:, sub], a[:, sub])
    lam, u = torch.linalg.eigh(kmm)
    keep = lam > lam.max() * 1e-12
    proj = u[:, keep] / lam[keep].sqrt()  # (m, m')
    gram = torch.zeros(proj.shape[1], proj.shape[1], dtype=v.dtype)
    for lo in range(0, v.shape[0], chunk):
        b = _kernel_apply(v[lo : lo + chunk], v[sub], sig, a[:, lo : lo + chunk], a[:, sub], proj)
        gram += b.T @ b
    s2, w = torch.linalg.eigh(gram)
    order = s2.argsort(descending=True)[:rank]
    s2, w = s2[order], w[:, order]
    good = s2 > s2[0] * 1e-12
    s2, w = s2[good], w[:, good]
    coef = proj @ (w / s2.sqrt())  # (m, r): eigenvectors = K_nm @ coef
    vecs = _kernel_apply(v, v[sub], sig, a, a[:, sub], coef, chunk)
    # One re-orthonormalisation removes the round-off of the Gram route.
    q, r = torch.linalg.qr(vecs)
    q = q * torch.sign(torch.diagonal(r))[None, :]
    return KLBasis(s2, q)


def _lanczos(v: torch.Tensor, sig: torch.Tensor, a: torch.Tensor, rank: int, chunk: int) -> KLBasis:
    import numpy as np
    from scipy.sparse.linalg import LinearOperator, eigsh

    nv = v.shape[0]
    if rank >= nv - 1:
        raise ParameterError(f"rank: method='lanczos' needs rank < V - 1 = {nv - 1}, got {rank}")

    def matmat(x: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.asarray(x, dtype=np.float64).reshape(nv, -1))
        return _kernel_apply(v, v, sig, a, a, x, chunk).numpy()

    op = LinearOperator((nv, nv), matvec=matmat, matmat=matmat, dtype=np.float64)
    x0 = np.ones(nv) / math.sqrt(nv)  # a fixed start: reproducible results
    lam, vecs = eigsh(op, k=rank, which="LA", v0=x0, tol=1e-10)
    order = np.argsort(lam)[::-1]
    lam, vecs = torch.from_numpy(lam[order].copy()), torch.from_numpy(vecs[:, order].copy())
    return KLBasis(lam.clamp_min(0.0), vecs)


class GPPosterior(NamedTuple):
    """The posterior of a low-rank GP given noisy displacements at some vertices.

    With prior deformation ``u = Φ D B`` (Φ the (V, r) eigenvectors, D = diag(sqrt λ),
    (r, 3) ``B ~ N(0, I)``), the coefficients' posterior is ``B ~ N(coeff_mean, coeff_cov ⊗ I_3)``.

    Attributes:
        mean: (V, 3) posterior mean deformation, millimetres (``Φ D coeff_mean``).
        coeff_mean: (r, 3) posterior mean of the coefficients (prior standard deviations).
        coeff_cov: (r, r) posterior covariance of the coefficients (shared by x, y and z).
        eigenvalues: (r,) eigenvalues of the posterior deformation covariance ``Φ D C D Φᵀ``
            (per coordinate, mm²), largest first.
        eigenvectors: (V, r) its orthonormal eigenvectors (``Φ Q`` with ``D C D = Q Λ Qᵀ``).
    """

    mean: torch.Tensor
    coeff_mean: torch.Tensor
    coeff_cov: torch.Tensor
    eigenvalues: torch.Tensor
    eigenvectors: torch.Tensor


def _noise(noise: Any, n: int, dtype: torch.dtype) -> torch.Tensor:
    nz = torch.as_tensor(noise, dtype=dtype)
    nz = nz.expand(n) if nz.dim() == 0 else nz
    if nz.shape != (n,) or not bool(torch.isfinite(nz).all()) or bool((nz <= 0).any()):
        raise ParameterError(
            f"noise: expected a positive variance (mm²) or ({n},) of them, got {noise!r}"
        )
    return nz


def gp_posterior(
    eigenvectors: Any, eigenvalues: Any, vertex_ids: Any, displacements: Any, noise: Any = 1.0
) -> GPPosterior:
    """Closed-form posterior of the low-rank GP given noisy displacements (thesis eq. 4.2).

    Observations ``y_l = u(x_l) + ε_l``, ``ε_l ~ N(0, noise_l I_3)``. With Φ_L the rows of the
    observed vertices and D = diag(sqrt λ), the coefficients' posterior is

        C = (I + D Φ_Lᵀ N⁻¹ Φ_L D)⁻¹,       M = C D Φ_Lᵀ N⁻¹ Y,

    which is exact Gaussian conditioning of the GP whose kernel is ``Φ diag(λ) Φᵀ``.

    Args:
        eigenvectors: (V, r) orthonormal basis (:class:`KLBasis`).
        eigenvalues: (r,) its variances, mm².
        vertex_ids: (L,) int64 observed vertices.
        displacements: (L, 3) observed displacements, millimetres.
        noise: observation noise variance, mm², a number or (L,) per observation.

    Returns:
        :class:`GPPosterior`.

    Example:
        >>> basis = kl_basis(v, DeformationKernel(), rank=10, regions=tpl.regions, n_inducing=100)
        >>> names = list(scan.landmarks)
        >>> ids = torch.tensor([tpl.landmarks[n] for n in names])
        >>> targets = torch.stack([scan.landmarks[n] for n in names])
        >>> post = gp_posterior(basis.eigenvectors, basis.eigenvalues, ids, targets - v[ids])
        >>> adapted = v + post.mean
        >>> adapted.shape
        torch.Size([1423, 3])
    """
    phi = as_tensor(eigenvectors, "eigenvectors")
    phi = phi if phi.is_floating_point() else phi.double()
    lam = as_tensor(eigenvalues, "eigenvalues", dtype=phi.dtype)
    if phi.dim() != 2 or lam.shape != (phi.shape[1],):
        raise ShapeError(
            f"eigenvectors, eigenvalues: expected (V, r) and (r,), got {tuple(phi.shape)} and "
            f"{tuple(lam.shape)}"
        )
    ids = check_indices(vertex_ids, phi.shape[0], "vertex_ids")
    y = as_tensor(displacements, "displacements", dtype=phi.dtype)
    if y.shape != (ids.numel(), 3):
        raise ShapeError(f"displacements: expected ({ids.numel()}, 3), got {tuple(y.shape)}")
    check_finite(y, "displacements")
    nz = _noise(noise, ids.numel(), phi.dtype)
    d = lam.clamp_min(0).sqrt()
    a = phi[ids] * d[None, :] / nz.sqrt()[:, None]  # N^-1/2 Φ_L D, (L, r)
    r = phi.shape[1]
    prec = torch.eye(r, dtype=phi.dtype) + a.T @ a
    chol = torch.linalg.cholesky(prec)
    cov = torch.cholesky_inverse(chol)
    mean_c = torch.cholesky_solve(a.T @ (y / nz.sqrt()[:, None]), chol)
    dcd = d[:, None] * cov * d[None, :]
    ev, q = torch.linalg.eigh(0.5 * (dcd + dcd.T))
    order = ev.argsort(descending=True)
    return GPPosterior(
        phi @ (d[:, None] * mean_c), mean_c, cov, ev[order].clamp_min(0), phi @ q[:, order]
    )


def gp_regression(
    vertices: Any,
    vertex_ids: Any,
    displacements: Any,
    kernel: DeformationKernel | None = None,
    regions: Mapping[str, Any] | None = None,
    noise: Any = 1.0,
    amplitudes: Any = None,
) -> torch.Tensor:
    """Exact posterior mean deformation of the full GP given a few noisy displacements.

    ``E[u] = K_{·L} (K_LL + N)⁻¹ Y`` (thesis eq. 4.2): only the (V, L) cross-kernel is formed.

    Args:
        vertices: (V, 3) template vertices, millimetres (where the kernel is evaluated).
        vertex_ids: (L,) int64 observed vertices.
        displacements: (L, 3) observed displacements, millimetres.
        kernel: the :class:`DeformationKernel` (default one when None).
        regions: region name → vertex ids, for the per-region amplitudes.
        noise: observation noise variance, mm², a number or (L,).
        amplitudes: (S, V) amplitudes overriding ``kernel.vertex_amplitudes``.

    Returns:
        (V, 3) posterior mean deformation, millimetres (exactly 0 far from every observation).

    Example:
        >>> names = list(scan.landmarks)
        >>> lm_ids = torch.tensor([tpl.landmarks[n] for n in names])
        >>> scan_lm = torch.stack([scan.landmarks[n] for n in names])
        >>> adapted = v + gp_regression(v, lm_ids, scan_lm - v[lm_ids], regions=tpl.regions)
        >>> adapted.shape
        torch.Size([1423, 3])
    """
    v = _as_points(vertices, "vertices")
    kernel = DeformationKernel() if kernel is None else kernel
    ids = check_indices(vertex_ids, v.shape[0], "vertex_ids")
    y = as_tensor(displacements, "displacements", dtype=v.dtype)
    if y.shape != (ids.numel(), 3):
        raise ShapeError(f"displacements: expected ({ids.numel()}, 3), got {tuple(y.shape)}")
    check_finite(y, "displacements")
    nz = _noise(noise, ids.numel(), v.dtype)
    a = _amplitudes(kernel, v, regions, amplitudes)
    sig = torch.tensor(kernel.scales, dtype=v.dtype)
    kll = scalar_kernel(v[ids], v[ids], sig, a[:, ids], a[:, ids]) + torch.diag(nz)
    alpha = torch.linalg.solve(kll, y)
    return _kernel_apply(v, v[ids], sig, a, a[:, ids], alpha)


class GPFit(NamedTuple):
    """Result of :func:`gp_fit`.

    Attributes:
        vertices: (V, 3) fitted vertices, millimetres (``start + Φ D coefficients``).
        coefficients: (r, 3) coefficients in prior standard deviations.
        iterations: iterations run.
        residual: mean distance of the kept closest-point pairs at the last iteration, mm.
    """

    vertices: torch.Tensor
    coefficients: torch.Tensor
    iterations: int
    residual: float


def gp_fit(
    start: Any,
    points: Any,
    basis: KLBasis,
    landmark_ids: Any = None,
    landmarks: Any = None,
    noise: float = 16.0,
    landmark_noise: float = 0.25,
    iterations: int = 10,
    trim: float | None = 2.5,
    max_points: int | None = 5000,
    seed: int = 0,
) -> GPFit:
    """Fit a GP deformation of ``start`` to a scan.

    Regularised least squares on robust closest points, iterated (in the manner of Scalismo's GPMM
    registration).

    Each iteration pairs every vertex with its nearest scan point and (a subsample of) the scan
    points with their nearest vertices, both ways so that tips and rims are reached; pairs longer
    than ``trim`` × their median are left out (holes, outliers). The coefficients then solve

        min_B  Σ_pairs ‖(Φ D B)_v + start_v - y‖² / noise + Σ_l ‖…‖² / landmark_noise + ‖B‖²,

    the MAP estimate under the prior ``B ~ N(0, I)``: the deformation stays as smooth and small as
    the kernel says, which holds smooth regions where closest points alone would let them slide.

    Args:
        start: (V, 3) the template in the scan's frame (e.g. the adaptive template), millimetres.
        points: (N, 3) scan points, millimetres.
        basis: :class:`KLBasis` of the kernel on the template (Φ, λ).
        landmark_ids: optional (L,) int64 template vertex ids of landmarks.
        landmarks: optional (L, 3) their scan positions, millimetres.
        noise: variance of a closest-point pair, mm². Closest points are biased (they pull
            along the surface as well as onto it), so they are trusted little: 16 mm² fitted
            better than 1 or 4 on synthetic subjects (seeds 3000-3002, no test or benchmark
            uses them).
        landmark_noise: variance of a landmark, mm².
        iterations: closest-point / least-squares iterations.
        trim: pairs longer than this × the median pair are dropped; None keeps all.
        max_points: scan points used for the scan → template pairs (random subsample).
        seed: seed of that subsample.

    Returns:
        :class:`GPFit`.
    """
    from torchcranio.geometry.neighbours import NearestNeighbourIndex, nearest_neighbours

    x0 = _as_points(start, "start").double()
    pts = _as_points(points, "points").double()
    phi = basis.eigenvectors.to(x0.dtype)
    if phi.shape[0] != x0.shape[0]:
        raise ShapeError(f"basis: expected {x0.shape[0]} rows, got {tuple(phi.shape)}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ParameterError(f"iterations: expected an integer ≥ 1, got {iterations!r}")
    for name, val in (("noise", noise), ("landmark_noise", landmark_noise)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise ParameterError(f"{name}: expected a positive variance (mm²), got {val!r}")
    psi = phi * basis.eigenvalues.to(x0.dtype).clamp_min(0).sqrt()[None, :]  # Φ D, (V, r)
    r = psi.shape[1]
    lm_rows = lm_rhs = None
    if landmark_ids is not None:
        ids = check_indices(landmark_ids, x0.shape[0], "landmark_ids")
        lm = as_tensor(landmarks, "landmarks", dtype=x0.dtype)
        if lm.shape != (ids.numel(), 3):
            raise ShapeError(f"landmarks: expected ({ids.numel()}, 3), got {tuple(lm.shape)}")
        lm_rows = psi[ids] / math.sqrt(landmark_noise)
        lm_rhs = (lm - x0[ids]) / math.sqrt(landmark_noise)
    g = torch.Generator().manual_seed(seed)
    sub = pts
    if max_points is not None and pts.shape[0] > max_points:
        sub = pts[torch.randperm(pts.shape[0], generator=g)[:max_points]]
    index = NearestNeighbourIndex(pts)
    coeff = torch.zeros(r, 3, dtype=x0.dtype)
    cur = x0
    residual = float("nan")
    for _ in range(iterations):
        d1, j1 = index.query(cur)
        d2, i2 = nearest_neighbours(sub, cur)
        rows = torch.cat([torch.arange(x0.shape[0]), i2])
        tgt = torch.cat([pts[j1], sub])
        dist = torch.cat([d1, d2])
        keep = torch.ones_like(dist, dtype=torch.bool)
        if trim is not None:
            keep = dist <= trim * dist.median().clamp_min(1e-9)
        rows, tgt = rows[keep], tgt[keep]
        residual = float(dist[keep].mean())
        a = psi[rows] / math.sqrt(noise)
        rhs = (tgt - x0[rows]) / math.sqrt(noise)
        if lm_rows is not None:
            a, rhs = torch.cat([a, lm_rows]), torch.cat([rhs, lm_rhs])
        lhs = torch.eye(r, dtype=x0.dtype) + a.T @ a
        coeff = torch.linalg.solve(lhs, a.T @ rhs)
        cur = x0 + psi @ coeff
    return GPFit(cur, coeff, iterations, residual)


_BASIS_CACHE: dict[tuple, KLBasis] = {}


def template_basis(
    vertices: torch.Tensor,
    regions: Mapping[str, Any] | None = None,
    kernel: DeformationKernel | None = None,
    rank: int = 100,
) -> KLBasis:
    """:func:`kl_basis` (Nyström) of a template, cached on its vertices, regions and kernel.

    Registering a batch of scans to one template computes it once.
    """
    kernel = DeformationKernel() if kernel is None else kernel
    v = _as_points(vertices, "vertices").double().contiguous()
    reg = tuple(sorted((k, tuple(torch.as_tensor(i).tolist())) for k, i in (regions or {}).items()))
    key = (
        hash(v.numpy().tobytes()), hash(reg), kernel.scales, kernel.amplitudes,
        tuple(sorted((k, tuple(w)) for k, w in kernel.region_weights.items())), kernel.blend,
        min(rank, v.shape[0]),
    )  # fmt: skip
    if key not in _BASIS_CACHE:
        if len(_BASIS_CACHE) >= 4:
            _BASIS_CACHE.pop(next(iter(_BASIS_CACHE)))
        _BASIS_CACHE[key] = kl_basis(v, kernel, min(rank, v.shape[0]), regions)
    return _BASIS_CACHE[key]
