"""Rigid alignment of an ear to a head's ear region (thesis §6.2.2).

Two rigid fits of point sets that have no known correspondence: the trimmed point-to-point ICP
that places the ear template on the head's hole when the joint template is made, and the
thesis' trimmed point-to-plane ICP of a sample's ear onto its head's ear region
(:func:`point_to_plane_icp`). The closed-form step of each point-to-point iteration is
:func:`torchcranio.geometry.procrustes.procrustes` (rigid).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from scipy.spatial import cKDTree

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry.procrustes import procrustes

__all__ = ["point_to_plane_icp", "point_to_point_icp"]


def point_to_point_icp(
    source: Any, target: Any, *, n_iter: int = 30, trim: float = 0.9
) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-point ICP: the rigid motion moving points ``source`` onto ``target``.

    Each iteration pairs every source point with its nearest target point, keeps the pairs
    within the ``trim`` quantile of their distances, and composes the closed-form rigid fit of
    those pairs (Umeyama 1991, no scale); it stops when a step moves less than 1e-10.

    Args:
        source: (P, 3) points to move, millimetres (start from a rough alignment).
        target: (Q, 3) points.
        n_iter: maximum iterations.
        trim: quantile of the pair distances kept each iteration, in (0, 1].

    Returns:
        ``R`` (3, 3) and ``t`` (3,), float64 arrays, with ``source @ R.T + t`` on the target.

    Raises:
        ShapeError: the point sets are not (P, 3) and (Q, 3).
        ParameterError: ``trim`` is not in (0, 1] or ``n_iter`` < 1.
    """
    src = np.asarray(torch.as_tensor(source).double())
    dst = np.asarray(torch.as_tensor(target).double())
    if src.ndim != 2 or src.shape[-1] != 3 or dst.ndim != 2 or dst.shape[-1] != 3:
        raise ShapeError(
            f"source, target: expected (P, 3) and (Q, 3), got {src.shape} and {dst.shape}"
        )
    if not 0 < float(trim) <= 1 or int(n_iter) < 1:
        raise ParameterError(f"trim, n_iter: expected (0, 1] and >= 1, got {trim}, {n_iter}")
    tree = cKDTree(dst)
    R, t = np.eye(3), np.zeros(3)
    for _ in range(int(n_iter)):
        p = src @ R.T + t
        d, j = tree.query(p)
        keep = d <= np.quantile(d, trim)
        fit = procrustes(torch.from_numpy(p[keep]), torch.from_numpy(dst[j[keep]]), scale=False)
        dR, dt = fit.R.numpy(), fit.t.numpy()
        R, t = dR @ R, dR @ t + dt
        if np.linalg.norm(dR - np.eye(3)) < 1e-10 and np.linalg.norm(dt) < 1e-10:
            break
    return R, t


def _axis_angle(w: np.ndarray) -> np.ndarray:
    """(B, 3, 3) rotations exp([w]×) of (B, 3) axis-angle vectors (Rodrigues)."""
    theta = np.linalg.norm(w, axis=-1)[:, None, None]
    K = _skew(w / np.maximum(theta[..., 0], 1e-300))
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * (K @ K)


def _skew(a: np.ndarray) -> np.ndarray:
    """(..., 3, 3) cross-product matrices ``[a]×`` of (..., 3) vectors."""
    K = np.zeros(a.shape + (3,))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    return K - np.swapaxes(K, -1, -2)


def point_to_plane_icp(
    source: Any,
    target: Any,
    target_normals: Any,
    *,
    n_iter: int = 30,
    trim: float = 0.8,
    point_weight: float = 0.1,
    tol: float = 1e-10,
) -> tuple[np.ndarray, np.ndarray]:
    """Trimmed point-to-plane ICP: the rigid motion moving each source onto its target surface.

    Each iteration pairs every source point with its nearest target point, keeps the ``trim``
    fraction of pairs with the smallest distances (trimmed ICP: outliers and parts with no
    counterpart drop out), and takes the Gauss-Newton step of
    ``Σ (n_jᵀ (R p_i + t − q_j))² + μ |R p_i + t − q_j|²`` linearised in a small rotation about
    the kept points' centroid (point-to-plane, Chen & Medioni 1992; the small point-to-point
    weight μ fixes the motions a near-planar target leaves free, such as sliding along it).
    Batched over B independent problems (one k-d tree query per problem and iteration).

    Args:
        source: (B, P, 3) points to move, millimetres (start from a rough alignment).
        target: (B, Q, 3) target surface points (e.g. mesh vertices).
        target_normals: (B, Q, 3) unit normals at the target points.
        n_iter: maximum iterations.
        trim: fraction of pairs kept each iteration, in (0, 1].
        point_weight: μ ≥ 0 of the point-to-point term.
        tol: stop when every step's rotation (radians) and translation (mm) are below it.

    Returns:
        ``R`` (B, 3, 3) and ``t`` (B, 3), float64 arrays, with ``R @ p + t`` on the target.

    Raises:
        ShapeError: the point sets do not have the shapes above.
        ParameterError: ``trim`` is not in (0, 1], ``n_iter`` < 1 or μ < 0.
    """
    p0 = np.asarray(torch.as_tensor(source).double())
    q = np.asarray(torch.as_tensor(target).double())
    nq = np.asarray(torch.as_tensor(target_normals).double())
    if p0.ndim != 3 or p0.shape[-1] != 3 or q.ndim != 3 or q.shape[0] != p0.shape[0]:
        raise ShapeError(
            f"source, target: expected (B, P, 3) and (B, Q, 3), got {p0.shape} and {q.shape}"
        )
    if nq.shape != q.shape:
        raise ShapeError(f"target_normals: expected {q.shape}, got {nq.shape}")
    if not 0 < float(trim) <= 1 or int(n_iter) < 1 or not float(point_weight) >= 0:
        raise ParameterError(
            f"trim, n_iter, point_weight: expected (0, 1], >= 1, >= 0, got {trim}, {n_iter}, "
            f"{point_weight}"
        )
    b, n_pts = p0.shape[:2]
    keep = max(6, int(round(float(trim) * n_pts)))
    trees = [cKDTree(x) for x in q]
    R = np.repeat(np.eye(3)[None], b, 0)
    t = np.zeros((b, 3))
    rows = np.arange(b)[:, None]
    mu = float(point_weight)
    for _ in range(int(n_iter)):
        p = p0 @ R.transpose(0, 2, 1) + t[:, None]
        found = [tree.query(x) for tree, x in zip(trees, p)]
        d = np.stack([f[0] for f in found])
        j = np.stack([f[1] for f in found])
        order = np.argsort(d, axis=-1)[:, :keep]  # (B, keep) the closest pairs
        pk, jk = p[rows, order], j[rows, order]
        qk, nk = q[rows, jk], nq[rows, jk]
        c = pk.mean(1)
        a = pk - c[:, None]
        J = np.concatenate([np.cross(a, nk), nk], -1)  # (B, keep, 6) plane rows
        r = ((pk - qk) * nk).sum(-1)
        A = np.einsum("bki,bkj->bij", J, J)
        g = np.einsum("bki,bk->bi", J, r)
        if mu > 0:
            # Point rows: p + ω × a + τ − q, i.e. [−[a]×, I] (ω, τ).
            S = _skew(a)  # (B, keep, 3, 3)
            StS = np.einsum("bkji,bkjl->bil", S, S)
            Ssum = S.sum(1)
            A[:, :3, :3] += mu * StS
            A[:, :3, 3:] += mu * Ssum  # (−[a]×)ᵀ = [a]×
            A[:, 3:, :3] += mu * np.swapaxes(Ssum, 1, 2)
            A[:, 3:, 3:] += mu * keep * np.eye(3)
            e = pk - qk
            g[:, :3] += mu * np.einsum("bkij,bkj->bi", S, e)
            g[:, 3:] += mu * e.sum(1)
        A += 1e-12 * np.trace(A, axis1=1, axis2=2)[:, None, None] * np.eye(6)
        x = -np.linalg.solve(A, g[..., None])[..., 0]
        dR = _axis_angle(x[:, :3])
        # p ↦ dR (p − c) + c + τ composed with p ↦ R p + t.
        R = dR @ R
        t = (dR @ (t - c)[..., None])[..., 0] + c + x[:, 3:]
        if np.abs(x).max() < tol:
            break
    return R, t
