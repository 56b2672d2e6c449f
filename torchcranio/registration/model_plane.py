"""A shape model's fit to a scan, point to plane, with its rigid pose (thesis §4.4; §4.3's eq. 4.3).

A :class:`~torchcranio.models.linear.LinearModel` on the template's topology says where a head's
vertices lie as a whole: its modes tie the cranium and neck to the face. Fitted to a scan by
its pairs' distances along the scan's normals, the model places the smooth, featureless parts
(cranium, neck) where the face, the landmarks and the head's outline put them in the training
population, not wherever closest points dragged them. The shape ``y(c) = m + Σ_k c_k σ_k U_k``
(coefficients ``c`` in units of standard deviations) is posed rigidly, ``x = y Rᵀ + t``, and
each iteration pairs every vertex with its closest point ``q_i`` on the scan and takes one
Gauss-Newton step in the coefficients and the six rigid motions on

    Σ_i (n_iᵀ (x_i − q_i))² / σ²  +  Σ_l ‖x_l − p_l‖² / σ_l²  +  ‖c‖²

(``n_i`` the scan's normal at ``q_i``, ``p_l`` the landmarks). It is the model counterpart of
:mod:`~torchcranio.registration.gp_plane`, whose prior is a generic smooth deformation; the
fine stage (:mod:`~torchcranio.registration.fine`, ``model_prior=True``) starts from this fit
and keeps its deformation from it smooth.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
import torch

from torchcranio._checks import (
    as_tensor,
    check_point_set,
    check_triangles,
    check_vertex_mask,
)
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.registration.gp_plane import _check_landmark_pairs, _check_variances

__all__ = ["ModelPlaneFit", "model_plane_fit"]


class ModelPlaneFit(NamedTuple):
    """Result of :func:`model_plane_fit`.

    Attributes:
        vertices: (V, 3) the posed model instance in the scan's frame, millimetres.
        coefficients: (K,) the MAP coefficients, units of standard deviations.
        rotation: (3, 3) and ``translation`` (3,), the pose:
            ``vertices = instance @ rotation.T + translation``.
        residual: mean point-to-plane distance of the kept pairs in the last iteration, mm.
    """

    vertices: torch.Tensor
    coefficients: torch.Tensor
    rotation: torch.Tensor
    translation: torch.Tensor
    residual: float


def _rotation(rotvec: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rotvec).as_matrix()


def model_plane_fit(
    model: Any,
    start: Any,
    scan_points: Any,
    scan_triangles: Any,
    landmark_ids: Any = None,
    landmarks: Any = None,
    *,
    triangles: Any = None,
    observed: Any = None,
    noise: float = 4.0,
    landmark_noise: float = 0.25,
    iterations: int = 10,
    max_angle: float = 60.0,
) -> ModelPlaneFit:
    """Fit a shape model, posed rigidly, to a scan's surface point to plane (see the module text).

    Args:
        model: a :class:`~torchcranio.models.linear.LinearModel` of (V, 3) shapes, millimetres,
            with triangles (for the normals).
        start: (V, 3) float tensor, millimetres: the template roughly on the scan (e.g. aligned
            to the landmarks); the first pose is the rigid Procrustes of the model's mean onto it.
        scan_points: (N, 3) float tensor, millimetres.
        scan_triangles: (F', 3) int64 scan triangles (closest points on the surface).
        landmark_ids: optional (L,) int64 vertex ids.
        landmarks: (L, 3) float tensor, millimetres, their scan positions.
        triangles: (F, 3) int64 triangles of the model's topology; default ``model.triangles``.
        observed: optional (V,) bool, the vertices the scan supports: only they are paired
            with the scan (the model places the rest). None: every vertex.
        noise: variance of a point-to-plane pair, mm².
        landmark_noise: variance of a landmark, mm².
        iterations: closest-point / Gauss-Newton iterations.
        max_angle: pairs whose normals differ by more than this (degrees) are dropped, and so
            are pairs further than three times the median pair distance (at least 2 mm).

    Returns:
        :class:`ModelPlaneFit` ``(vertices, coefficients, rotation, translation, residual)``.

    Raises:
        ShapeError / ParameterError: inputs of the wrong shape, a bad variance, no triangles.

    Example:
        >>> fit = model_plane_fit(model, tpl.vertices, scan.vertices, scan.triangles)
        >>> fit.vertices.shape, fit.coefficients.shape
        (torch.Size([1423, 3]), torch.Size([10]))
    """
    from torchcranio.geometry.procrustes import procrustes
    from torchcranio.registration._fine_system import SurfaceIndex, _unit, _vertex_normals

    _check_variances(noise, landmark_noise, iterations)
    mean = as_tensor(model.mean, "model.mean", dtype=torch.float64).reshape(-1, 3)
    n_v = mean.shape[0]
    x0 = check_point_set(start, "start", dims=(3,)).double()
    if x0.shape[0] != n_v:
        raise ShapeError(f"start: expected ({n_v}, 3) to match the model, got {tuple(x0.shape)}")
    if triangles is None:
        triangles = getattr(model, "triangles", None)
    if triangles is None:
        raise ParameterError("triangles: the model has none; give the topology's triangles")
    f = check_triangles(triangles, n_v, "triangles").numpy()
    support = np.ones(n_v, bool)
    if observed is not None:
        support = check_vertex_mask(observed, n_v, "observed").numpy()
    sv = check_point_set(scan_points, "scan_points", dims=(3,)).double().numpy()
    st = check_triangles(scan_triangles, sv.shape[0], "scan_triangles").numpy()
    comps = as_tensor(model.components, "model.components", dtype=torch.float64)
    sd = as_tensor(model.stddev, "model.stddev", dtype=torch.float64)
    psi = (comps.reshape(comps.shape[0], n_v, 3) * sd[:, None, None]).numpy()  # (K, V, 3)
    k = psi.shape[0]
    ids, lm = _check_landmark_pairs(landmark_ids, landmarks, n_v)
    R, _, t = procrustes(mean, x0, scale=False)
    R, t = R.double().numpy(), t.double().numpy()
    m = mean.numpy()
    coeff = np.zeros(k)
    index = SurfaceIndex(sv, st)
    scan_n = _vertex_normals(sv, st)
    cos_max = math.cos(math.radians(float(max_angle)))
    residual = float("nan")
    eye = np.eye(3)
    for _ in range(iterations):
        shape = m + np.tensordot(coeff, psi, 1)
        cur = shape @ R.T + t
        dist, q, tri, bary = index.query(cur)
        n = _unit((scan_n[st[tri]] * bary[:, :, None]).sum(1))
        ok = (
            (dist <= max(3.0 * float(np.median(dist)), 2.0))
            & ((n * _vertex_normals(cur, f)).sum(1) >= cos_max)
            & support
        )
        centre = cur.mean(0)
        # d x_i / d(c, ω, τ): (V, K + 6, 3); the rigid motions act about the centroid.
        rel = cur - centre
        jac = np.concatenate(
            [
                np.einsum("kvj,ij->vki", psi, R),
                np.stack([np.cross(eye[a], rel) for a in range(3)], 1),
                np.broadcast_to(eye, (n_v, 3, 3)),
            ],
            1,
        )
        rows = [np.einsum("vpj,vj->vp", jac[ok], n[ok]) / math.sqrt(noise)]
        rhs = [((q[ok] - cur[ok]) * n[ok]).sum(1) / math.sqrt(noise)]
        if ids is not None:
            rows.append(jac[ids].transpose(0, 2, 1).reshape(-1, k + 6) / math.sqrt(landmark_noise))
            rhs.append((lm - cur[ids]).reshape(-1) / math.sqrt(landmark_noise))
        a, b = np.concatenate(rows), np.concatenate(rhs)
        lhs = a.T @ a
        lhs[:k, :k] += np.eye(k)
        grad = a.T @ b
        grad[:k] -= coeff
        step = np.linalg.solve(lhs + 1e-9 * np.trace(lhs) / lhs.shape[0] * np.eye(k + 6), grad)
        coeff = coeff + step[:k]
        turn = _rotation(step[k : k + 3])
        R, t = turn @ R, (t - centre) @ turn.T + centre + step[k + 3 :]
        residual = float(np.abs(rows[0] @ step - rhs[0]).mean()) * math.sqrt(noise)
    cur = (m + np.tensordot(coeff, psi, 1)) @ R.T + t
    dtype = as_tensor(start, "start").dtype
    return ModelPlaneFit(
        torch.from_numpy(np.ascontiguousarray(cur)).to(dtype),
        torch.from_numpy(coeff),
        torch.from_numpy(R),
        torch.from_numpy(t),
        residual,
    )
