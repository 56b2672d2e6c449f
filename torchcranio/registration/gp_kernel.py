"""Multi-scale Gaussian deformation kernels and their low-rank KL bases (thesis §2.8, §4.3.1).

The kernel of the GP deformation models of :mod:`torchcranio.registration.gpmm`, in the manner
of the Basel Open Framework (Gerig et al. 2018): Gaussian kernels at several scales whose
amplitudes vary over the template's regions,

    k(x, y) = Σ_s a_s(x) a_s(y) exp(-‖x - y‖² / σ_s²) · I_3.

``a_s(x)`` is the standard deviation (millimetres) that scale ``s`` contributes at vertex ``x``:
a global amplitude times a per-region weight, blended across region borders so that samples have
no seams. A product ``a(x) a(y) g(x, y)`` of a positive-definite ``g`` stays positive definite, so
any weights give a valid kernel. Because the kernel is a scalar times ``I_3``, the three
coordinates are independent and share one scalar kernel on the V vertices: every computation
here works with that (V, V) kernel, and the (3V, 3V) one is its Kronecker product with ``I_3``.

- :func:`kernel_matrix` / :func:`scalar_kernel`: the kernel between two point sets (small sets);
- :func:`kl_basis`: a low-rank Karhunen-Loève basis of the kernel on the template, by Nyström
  (on a subsample) or Lanczos (ARPACK with a chunked product); the (V, V) kernel is never formed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_indices, check_shape
from torchcranio.errors import ParameterError

__all__ = [
    "DEFAULT_REGION_WEIGHTS",
    "DeformationKernel",
    "KLBasis",
    "farthest_points",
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
    check_shape(p, name, ["N", 3])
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
    dims = {"S": sig.numel(), "N": x.shape[0], "M": y.shape[0]}
    check_shape(ax, "ax", ["S", "N"], dims=dims)
    check_shape(ay, "ay", ["S", "M"], dims=dims)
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
    check_shape(a, "amplitudes", ["S", "V"], dims={"S": kernel.n_scales, "V": v.shape[0]})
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
