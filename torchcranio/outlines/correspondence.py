"""Profile correspondence by template deformation: thin-plate splines and 2D CPD (thesis §3.1.2).

Besides subdivision (:func:`~torchcranio.outlines.resampling.resample_profile`), the thesis forms
a template -- the mean of the subdivided, aligned profiles -- and deforms it onto every subject;
the deformed templates are then in correspondence. Two deformations are provided:

- Thin-plate splines (Bookstein 1989): the template is brought onto the subject by the similarity
  that best maps its landmarks onto the subject's (eq. 3.4, in closed form), then warped by the
  TPS interpolating those landmarks (``scipy.interpolate.RBFInterpolator``), and finally every
  point is moved to the nearest point of the subject's outline.
- Coherent Point Drift (Myronenko and Song 2010): the similarity-aligned template drifts
  non-rigidly onto the densely sampled subject outline (:func:`torchcranio.registration.cpd.
  nonrigid`), with the landmarks as known correspondences, and is again snapped to the outline.

The control points are the layout's landmarks plus a few cranial ray points ("anchors", placed by
subdivision), since the cranium carries no anatomical landmark in a profile.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from scipy.interpolate import RBFInterpolator
from scipy.spatial import cKDTree

from torchcranio._checks import check_point_set
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.outlines.extraction import _canonical_order, _even_spacing
from torchcranio.outlines.resampling import ProfileLayout, resample_profile

__all__ = ["control_indices", "tps_correspondence", "cpd_correspondence"]


def control_indices(layout: ProfileLayout, n_anchors: int = 4) -> np.ndarray:
    """Indices of the control points.

    The layout's landmarks and ``n_anchors`` cranial rays at evenly spread positions of the ray
    sweep.
    """
    cranial = np.asarray(layout.cranial)
    picks = np.linspace(0, len(cranial), n_anchors + 2)[1:-1].round().astype(int)
    ids = set(layout.landmarks.values()) | {int(cranial[min(p, len(cranial) - 1)]) for p in picks}
    return np.array(sorted(ids))


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    """Umeyama's least-squares similarity ``dst ≈ s src R^T + t`` (2D, no reflection)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    u, sig, vt = np.linalg.svd(b.T @ a)
    d = np.sign(np.linalg.det(u @ vt))
    r = u @ np.diag([1.0, d]) @ vt
    s = float((sig * [1.0, d]).sum() / (a * a).sum())
    return r, s, md - s * ms @ r.T


def _prepare(outline: Any, template: Any, layout: ProfileLayout):
    out = check_point_set(outline, "outline", dims=(2,), min_points=16)[None]
    tpl = check_point_set(template, "template", dims=(2,))[None]
    if tpl.shape[1] != layout.n_points:
        raise ShapeError(
            f"template: expected {layout.n_points} points (the layout), got {tuple(tpl.shape[1:])}"
        )
    return out[0], tpl[0].detach().cpu().double().numpy()


def _align_template(
    pts: torch.Tensor,
    tpl: np.ndarray,
    layout: ProfileLayout,
    landmarks: Mapping[str, Any] | None,
    n_anchors: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The template's control indices (C,) and their subdivided targets (C, 2) on the outline.

    Also the (N, 2) template moved onto those targets by the best similarity.
    """
    ctrl = control_indices(layout, n_anchors)
    target = resample_profile(pts, landmarks, view=layout.view, layout=layout)
    dst = target.detach().cpu().double().numpy()[ctrl]
    r, s, t = _similarity(tpl[ctrl], dst)
    return ctrl, dst, s * tpl @ r.T + t


def _dense_outline(pts: torch.Tensor, spacing: float) -> np.ndarray:
    """The outline in canonical order, resampled every ``spacing`` mm."""
    return _even_spacing(_canonical_order(pts.detach().cpu().double().numpy()), spacing)


def _snap(points: np.ndarray, dense: np.ndarray) -> np.ndarray:
    """Move each point to the nearest point of a densely sampled outline."""
    _, idx = cKDTree(dense).query(points)
    return dense[idx]


def tps_correspondence(
    outline: Any,
    template: Any,
    layout: ProfileLayout,
    landmarks: Mapping[str, Any] | None = None,
    *,
    n_anchors: int = 4,
    smoothing: float = 0.0,
    spacing: float = 0.25,
) -> torch.Tensor:
    """The template profile warped onto a subject's outline by thin-plate splines (§3.1.2).

    Args:
        outline: (P, 2) the subject's closed outline, millimetres, view coordinates.
        template: (N, 2) the template profile (e.g. a profile model's mean) in ``layout``.
        layout: the template's :class:`ProfileLayout`.
        landmarks: the subject's landmark points (side view; None → found automatically).
        n_anchors: cranial control points added to the landmarks.
        smoothing: TPS smoothing (0 interpolates the control points exactly).
        spacing: step (mm) of the dense outline the warped points are snapped to.

    Returns:
        (N, 2) points on the subject's outline in correspondence with the template.
    """
    pts, tpl = _prepare(outline, template, layout)
    if not smoothing >= 0:
        raise ParameterError(f"smoothing: expected >= 0, got {smoothing}")
    ctrl, dst, moved = _align_template(pts, tpl, layout, landmarks, n_anchors)
    warp = RBFInterpolator(moved[ctrl], dst, kernel="thin_plate_spline", smoothing=smoothing)
    warped = warp(moved)
    out = _snap(warped, _dense_outline(pts, spacing))
    out[ctrl] = dst  # the control points stay exactly where subdivision put them
    return torch.from_numpy(out).to(pts.dtype)


def cpd_correspondence(
    outline: Any,
    template: Any,
    layout: ProfileLayout,
    landmarks: Mapping[str, Any] | None = None,
    *,
    beta: float = 0.3,
    lam: float = 2.0,
    n_anchors: int = 4,
    spacing: float = 1.0,
    max_iter: int = 60,
) -> torch.Tensor:
    """The template profile moved onto a subject's outline by non-rigid 2D CPD (§3.1.2).

    Args:
        outline: as for :func:`tps_correspondence`.
        template: as for :func:`tps_correspondence`.
        layout: as for :func:`tps_correspondence`.
        landmarks: as for :func:`tps_correspondence`.
        beta: CPD kernel width (normalised units).
        lam: CPD smoothness weight.
        n_anchors: cranial control points used, with the landmarks, for the initial similarity
            and as known correspondences.
        spacing: step (mm) of the densely sampled outline CPD fits.
        max_iter: EM iterations.

    Returns:
        (N, 2) points on the subject's outline in correspondence with the template.
    """
    from torchcranio.registration.cpd import nonrigid

    pts, tpl = _prepare(outline, template, layout)
    ctrl, dst, moved = _align_template(pts, tpl, layout, landmarks, n_anchors)
    dense = _dense_outline(pts, spacing)
    _, hit = cKDTree(dense).query(dst)
    res = nonrigid(
        torch.from_numpy(moved),
        torch.from_numpy(dense),
        beta=beta,
        lam=lam,
        max_iter=max_iter,
        prior=(torch.from_numpy(ctrl), torch.from_numpy(hit)),
    )
    out = _snap(res.points.detach().double().numpy(), _even_spacing(dense, 0.25))
    return torch.from_numpy(out).to(pts.dtype)
