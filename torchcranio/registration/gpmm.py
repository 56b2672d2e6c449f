"""Gaussian-process deformation models over a template (GPMM; thesis §2.8, §4.3.1 eq. 4.2-4.3).

A deformation field ``u`` on the template's vertices is modelled as a Gaussian process with zero
mean and the multi-scale, per-region kernel of :mod:`torchcranio.registration.gp_kernel`
(:class:`DeformationKernel`, whose low-rank Karhunen-Loève basis :func:`kl_basis` computes).
This module conditions that process on data, as pure functions on tensors:

- :func:`gp_posterior`: the posterior of the low-rank GP given noisy displacements at a few
  vertices, in closed form, as a mean and a covariance in the low-rank basis;
- :func:`gp_regression`: the exact posterior mean of the full GP given a few displacements
  (eq. 4.2; the adaptive template of eq. 4.3 is the template plus this mean);
- :func:`gp_fit`: a registration stage that fits the basis' coefficients to a scan from robust
  closest points, regularised by the prior (as in Scalismo's GPMM registration).

The kernel's names are importable from here too. ``torchcranio.models.gpmm`` wraps the basis as
a :class:`~torchcranio.models.LinearModel`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_indices, check_shape
from torchcranio.errors import ParameterError
from torchcranio.registration.gp_kernel import (
    DEFAULT_REGION_WEIGHTS,
    DeformationKernel,
    KLBasis,
    _amplitudes,
    _as_points,
    _kernel_apply,
    kernel_matrix,
    kl_basis,
    scalar_kernel,
)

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
    dims = check_shape(phi, "eigenvectors", ["V", "r"])
    check_shape(lam, "eigenvalues", ["r"], dims=dims)
    ids = check_indices(vertex_ids, phi.shape[0], "vertex_ids")
    y = as_tensor(displacements, "displacements", dtype=phi.dtype)
    check_shape(y, "displacements", ["L", 3], dims={"L": ids.numel()})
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
    check_shape(y, "displacements", ["L", 3], dims={"L": ids.numel()})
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


def _closest_pairs(
    index: Any, pts: torch.Tensor, sub: torch.Tensor, cur: torch.Tensor, trim: float | None
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Vertex rows, their scan targets and the mean kept distance of one closest-point pass.

    Every vertex of ``cur`` (V, 3) is paired with its nearest scan point (``index`` over the
    (N, 3) ``pts``) and every point of ``sub`` (M, 3) with its nearest vertex, both ways so that
    tips and rims are reached; pairs longer than ``trim`` × their median are dropped.
    """
    from torchcranio.geometry.neighbours import nearest_neighbours

    d1, j1 = index.query(cur)
    d2, i2 = nearest_neighbours(sub, cur)
    rows = torch.cat([torch.arange(cur.shape[0]), i2])
    tgt = torch.cat([pts[j1], sub])
    dist = torch.cat([d1, d2])
    keep = torch.ones_like(dist, dtype=torch.bool)
    if trim is not None:
        keep = dist <= trim * dist.median().clamp_min(1e-9)
    return rows[keep], tgt[keep], float(dist[keep].mean())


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
    from torchcranio.geometry.neighbours import NearestNeighbourIndex

    x0 = _as_points(start, "start").double()
    pts = _as_points(points, "points").double()
    phi = basis.eigenvectors.to(x0.dtype)
    check_shape(phi, "basis.eigenvectors", ["V", "r"], dims={"V": x0.shape[0]})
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
        check_shape(lm, "landmarks", ["L", 3], dims={"L": ids.numel()})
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
        rows, tgt, residual = _closest_pairs(index, pts, sub, cur, trim)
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
