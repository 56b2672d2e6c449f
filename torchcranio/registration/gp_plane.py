"""A Gaussian-process fit of the template to a scan, point to plane (thesis §4.3, eq. 4.2-4.3).

The deformation ``u`` of a template is the low-rank Gaussian process of
:func:`~torchcranio.registration.gpmm.template_basis` (``u = Ψ B``, ``Ψ = Φ D`` with the
Karhunen-Loève basis Φ and the square roots D of its eigenvalues, ``B ~ N(0, I)``). Each
iteration pairs every vertex with its closest point ``c_i`` on the scan and solves for the MAP
coefficients of

    Σ_i (n_iᵀ (x_i + (Ψ B)_i − c_i))² / σ²  +  Σ_l ‖x_l + (Ψ B)_l − p_l‖² / σ_l²  +  ‖B‖²

with ``n_i`` the scan's normal at ``c_i`` and ``p_l`` the landmarks. Only the distance along the
normal counts, so the closest points exert no pull along the surface: where the scan's surface
says nothing (a smooth cranium or neck), the tangential part of the deformation is the prior's,
smooth in space over the whole head, rather than wherever a closest point happened to drag it.
This is the Gaussian-process registration of Scalismo (Lüthi et al. 2018) with point-to-plane
pairs. The fine stage (:mod:`torchcranio.registration.fine`) uses its result as the reference
whose smooth deformation it seeks.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch

from torchcranio._checks import as_tensor, check_indices, check_point_set, check_triangles
from torchcranio.errors import ParameterError, ShapeError

__all__ = ["GPPlaneFit", "gp_plane_fit"]


class GPPlaneFit(NamedTuple):
    """Result of :func:`gp_plane_fit`.

    Attributes:
        vertices: (V, 3) the fitted template, millimetres.
        coefficients: (r, 3) the MAP coefficients B.
        residual: mean point-to-plane distance of the kept pairs in the last iteration, mm.
    """

    vertices: torch.Tensor
    coefficients: torch.Tensor
    residual: float


def _check_variances(noise: float, landmark_noise: float, iterations: int) -> None:
    for name, val in (("noise", noise), ("landmark_noise", landmark_noise)):
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ParameterError(f"{name}: expected a positive variance (mm²), got {val!r}")
        if not (math.isfinite(val) and val > 0):
            raise ParameterError(f"{name}: expected a positive variance (mm²), got {val!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise ParameterError(f"iterations: expected an integer >= 1, got {iterations!r}")


def _check_landmark_pairs(
    landmark_ids: Any, landmarks: Any, n_v: int
) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """Optional (L,) vertex ids and their (L, 3) float64 scan positions, both or neither."""
    if (landmark_ids is None) != (landmarks is None):
        raise ParameterError("landmark_ids and landmarks: give both or neither")
    if landmark_ids is None:
        return None, None
    ids = check_indices(landmark_ids, n_v, "landmark_ids").numpy()
    lm = as_tensor(landmarks, "landmarks", dtype=torch.float64).numpy()
    if lm.shape != (ids.size, 3):
        raise ShapeError(f"landmarks: expected ({ids.size}, 3), got {tuple(lm.shape)}")
    return ids, lm


def gp_plane_fit(
    mean: Any,
    triangles: Any,
    scan_points: Any,
    scan_triangles: Any,
    basis: Any,
    landmark_ids: Any = None,
    landmarks: Any = None,
    *,
    noise: float = 4.0,
    landmark_noise: float = 0.25,
    iterations: int = 8,
    max_angle: float = 60.0,
) -> GPPlaneFit:
    """Fit a GP deformation of ``mean`` to a scan's surface, point to plane (see the module text).

    Args:
        mean: (V, 3) float tensor, millimetres: the prior mean in the scan's frame (e.g. the
            landmark posterior of :func:`~torchcranio.registration.adaptive_template.
            posterior_template`).
        triangles: (F, 3) int64 template triangles (for its normals).
        scan_points: (N, 3) float tensor, millimetres.
        scan_triangles: (F', 3) int64 scan triangles (closest points on the surface).
        basis: the :class:`~torchcranio.registration.gpmm.KLBasis` of the deformation GP on the
            template (V rows).
        landmark_ids: optional (L,) int64 template vertex ids.
        landmarks: (L, 3) float tensor, millimetres, their scan positions.
        noise: variance of a point-to-plane pair, mm². Tuned on synthetic subjects (seeds
            3000-3019, used by no test nor reported figure) as the fine stage's start: median /
            worst subject's true correspondence error after the fine stage 0.97 / 1.45 mm with
            4, 1.03 / 1.41 with 2, 1.00 / 1.55 with 16, 1.01 / 1.68 with 64.
        landmark_noise: variance of a landmark, mm².
        iterations: closest-point / least-squares iterations.
        max_angle: pairs whose normals differ by more than this (degrees) are dropped, and so
            are pairs further than three times the median pair distance (at least 2 mm).

    Returns:
        :class:`GPPlaneFit` ``(vertices, coefficients, residual)``.

    Raises:
        ShapeError / ParameterError: inputs of the wrong shape, a bad variance.

    Example:
        >>> from torchcranio.registration.gpmm import template_basis
        >>> basis = template_basis(tpl.vertices, tpl.regions, rank=20)
        >>> out = gp_plane_fit(tpl.vertices, tpl.triangles, scan.vertices, scan.triangles, basis)
        >>> out.vertices.shape, out.coefficients.shape
        (torch.Size([1423, 3]), torch.Size([20, 3]))
    """
    from torchcranio.registration._fine_system import SurfaceIndex, _unit, _vertex_normals

    x0t = check_point_set(mean, "mean", dims=(3,)).double()
    n_v = x0t.shape[0]
    f = check_triangles(triangles, n_v).numpy()
    sv = check_point_set(scan_points, "scan_points", dims=(3,)).double().numpy()
    st = check_triangles(scan_triangles, sv.shape[0], "scan_triangles").numpy()
    _check_variances(noise, landmark_noise, iterations)
    phi = as_tensor(basis.eigenvectors, "basis.eigenvectors", dtype=torch.float64)
    if phi.shape[0] != n_v:
        raise ShapeError(f"basis: expected {n_v} rows, got {tuple(phi.shape)}")
    lam = as_tensor(basis.eigenvalues, "basis.eigenvalues", dtype=torch.float64)
    psi = (phi * lam.clamp_min(0).sqrt()[None, :]).numpy()  # Ψ = Φ D, (V, r)
    r = psi.shape[1]
    x0 = x0t.numpy()
    rows_l = rhs_l = None
    ids, lm = _check_landmark_pairs(landmark_ids, landmarks, n_v)
    if ids is not None:
        # Row (l, j) of coordinate j of landmark l; columns (k, j) of B's flattening.
        rows_l = np.kron(psi[ids], np.eye(3)) / math.sqrt(landmark_noise)
        rhs_l = (lm - x0[ids]).reshape(-1) / math.sqrt(landmark_noise)
    index = SurfaceIndex(sv, st)
    scan_n = _vertex_normals(sv, st)
    cos_max = math.cos(math.radians(float(max_angle)))
    coeff = np.zeros(3 * r)
    cur, residual = x0, float("nan")
    for _ in range(iterations):
        dist, c, tri, bary = index.query(cur)
        n = _unit((scan_n[st[tri]] * bary[:, :, None]).sum(1))
        ok = (dist <= max(3.0 * float(np.median(dist)), 2.0)) & (
            (n * _vertex_normals(cur, f)).sum(1) >= cos_max
        )
        nk = n[ok]
        # Row i: Σ_k Ψ_ik n_iᵀ B_k, over the flattened (k, j) coefficients.
        a = (psi[ok][:, :, None] * nk[:, None, :]).reshape(nk.shape[0], 3 * r)
        b = ((c[ok] - x0[ok]) * nk).sum(1)
        lhs = np.eye(3 * r) + a.T @ a / noise
        rhs = a.T @ b / noise
        if rows_l is not None:
            lhs += rows_l.T @ rows_l
            rhs += rows_l.T @ rhs_l
        coeff = np.linalg.solve(lhs, rhs)
        cur = x0 + psi @ coeff.reshape(r, 3)
        residual = float(np.abs(a @ coeff - b).mean()) if b.size else float("nan")
    dtype = as_tensor(mean, "mean").dtype
    out = torch.from_numpy(np.ascontiguousarray(cur)).to(dtype)
    return GPPlaneFit(out, torch.from_numpy(coeff.reshape(r, 3)), residual)
