"""Dense model fitting to whole scans: ICP with the model as the deformable template.

Each iteration pairs every scan point with its nearest vertex of the current model instance
(Besl & McKay, "A method for registration of 3-D shapes", TPAMI 1992), drops the worst
``trim`` fraction of the pairs (trimmed ICP, Chetverikov et al., "The trimmed iterative
closest point algorithm", ICPR 2002), and takes Levenberg-Marquardt steps on similarity and
shape for

    E = Σ_{kept pairs (j, v)} ||s · X_v(c) @ R.T + t − p_j||² + prior · ||c||²,

the point-to-point ICP energy plus the Gaussian prior of the model (``prior`` is the noise
variance in mm²; the MAP shape of §4.4.2's reconstruction with unknown correspondences). Pairs
sharing a vertex are merged into one weighted target (their weighted mean), which leaves the
energy unchanged up to a constant, so the solve is the 3D landmark problem on the paired
vertices. Scans of different sizes are batched by padding with a mask.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_shape
from torchcranio._progress import progress_bar
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.fitting import _solver
from torchcranio.fitting._solver import Pose
from torchcranio.fitting.landmarks import _check_model, _int_param, fit_landmarks_3d

__all__ = ["DenseFit", "fit_dense", "pad_scans"]


class DenseFit(NamedTuple):
    """Result of :func:`fit_dense`.

    Attributes:
        coeffs: (B, k) shape coefficients (SD units).
        R, s, t: (B, 3, 3), (B,), (B, 3): the similarity taking the model into each scan's
            frame, ``vertices = s · model(coeffs) @ R.T + t``.
        vertices: (B, N, 3) the fitted model instances in the scans' frames.
        rms_error: (B,) root mean square distance of the kept scan points to their vertex.
        inliers: (B, M) bool, the scan points kept by the last trimming (padding is False).
        converged: (B,) bool, the RMS error changed by less than ``tol`` (relative).
        iterations: ICP iterations run.
    """

    coeffs: torch.Tensor
    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    vertices: torch.Tensor
    rms_error: torch.Tensor
    inliers: torch.Tensor
    converged: torch.Tensor
    iterations: int


def pad_scans(scans: Any, dtype: torch.dtype | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack point sets of different sizes into ``(points (B, M, 3), mask (B, M) bool)``.

    Args:
        scans: a sequence of (M_b, 3) point sets (tensors, arrays or objects with
            ``.vertices`` such as :class:`~torchcranio.Mesh`), or one (B, M, 3) tensor.
        dtype: floating dtype of the result (default: that of the first scan).
    """
    if isinstance(scans, torch.Tensor) and scans.dim() == 3:
        pts = scans if dtype is None else scans.to(dtype)
        check_finite(pts, "scans")
        return pts, torch.ones(pts.shape[:2], dtype=torch.bool, device=pts.device)
    if isinstance(scans, torch.Tensor) or not isinstance(scans, Sequence) or len(scans) == 0:
        raise ShapeError(
            "scans: expected a non-empty sequence of (M, 3) point sets or a (B, M, 3) tensor, "
            f"got {type(scans).__name__}"
        )
    sets = []
    for i, sc in enumerate(scans):
        v = as_tensor(getattr(sc, "vertices", sc), f"scans[{i}]")
        check_shape(v, f"scans[{i}]", ["M", 3])
        if v.shape[0] == 0:
            raise ShapeError(f"scans[{i}]: expected (M, 3) points with M ≥ 1, got {tuple(v.shape)}")
        if not v.is_floating_point():
            v = v.to(torch.get_default_dtype())
        check_finite(v, f"scans[{i}]")
        sets.append(v)
    dtype = dtype or sets[0].dtype
    m = max(v.shape[0] for v in sets)
    pts = sets[0].new_zeros(len(sets), m, 3, dtype=dtype)
    mask = torch.zeros(len(sets), m, dtype=torch.bool, device=pts.device)
    for i, v in enumerate(sets):
        pts[i, : v.shape[0]] = v.to(dtype=dtype, device=pts.device)
        mask[i, : v.shape[0]] = True
    return pts, mask


def _nearest_vertex(points: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Index (B, M) of the nearest vertex to every scan point."""
    try:
        from torchcranio.geometry.neighbours import nearest_neighbours
    except ImportError:  # pragma: no cover - the geometry module ships with the package
        return _nearest_vertex_kdtree(points, vertices)
    return nearest_neighbours(points.detach(), vertices.detach()).index


def _nearest_vertex_kdtree(points: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    from scipy.spatial import cKDTree

    out = []
    for p, v in zip(points.detach().cpu().double().numpy(), vertices.detach().cpu().double()):
        out.append(torch.from_numpy(cKDTree(v.numpy()).query(p)[1]))
    return torch.stack(out).to(points.device)


def _trim(dist: torch.Tensor, mask: torch.Tensor, trim: float) -> torch.Tensor:
    """Keep the ``1 − trim`` fraction of each scan's valid pairs with the smallest distance."""
    d = torch.where(mask, dist, torch.full_like(dist, math.inf))
    n_valid = mask.sum(1)
    n_keep = torch.ceil((1.0 - trim) * n_valid).long().clamp(1, None)
    sorted_d = d.sort(dim=1).values
    thr = sorted_d.gather(1, (n_keep - 1)[:, None])
    return mask & (d <= thr)


def fit_dense(
    model: Any,
    scans: Any,
    mask: Any = None,
    n_components: int | None = None,
    prior: float = 1.0,
    n_iter: int = 30,
    trim: float = 0.1,
    scale: bool = True,
    landmarks: Any = None,
    landmark_ids: Any = None,
    inner_iter: int = 2,
    tol: float = 1e-5,
    progress: bool | None = None,
) -> DenseFit:
    """Fit a linear model to whole scans by trimmed ICP with a shape prior.

    Args:
        model: a 3D :class:`~torchcranio.LinearModel`.
        scans: sequence of (M_b, 3) point sets (or meshes), or a (B, M, 3) tensor, millimetres,
            roughly in the model's frame unless ``landmarks`` are given.
        mask: (B, M) bool validity of the points of a (B, M, 3) tensor, or None.
        n_components: leading components fitted (default all).
        prior: noise variance in mm², weight of ``||c||²``.
        n_iter: maximum ICP iterations.
        inner_iter: LM steps per correspondence update.
        trim: fraction in [0, 1) of each scan's pairs dropped as outliers (largest distances).
        scale: fit a similarity (True) or a rigid motion (False).
        landmarks: optional (B, L, 3) scan landmarks to start from (with ``landmark_ids``,
            the model vertices they mark): the start is :func:`fit_landmarks_3d`. Without
            them the start is the mean shape translated onto each scan's centroid.
        landmark_ids: (L,) model vertices marked by ``landmarks``.
        tol: relative change of the RMS error that counts as converged.
        progress: a progress bar over the ICP iterations (tqdm on stderr): None shows it when
            stderr is a terminal, False never.

    Returns:
        :class:`DenseFit`.

    Example:
        >>> fit = fit_dense(model, [scan.vertices, pop.vertices[1]], trim=0.1, n_iter=5)
        >>> fit.vertices.shape
        torch.Size([2, 1423, 3])
    """
    _check_model(model)
    dtype, device = model.mean.dtype, model.mean.device
    pts, valid = pad_scans(scans, dtype)
    pts, valid = pts.to(device), valid.to(device)
    if mask is not None:
        mk = as_tensor(mask, "mask").to(device)
        if mk.dtype != torch.bool or mk.shape != valid.shape:
            raise ShapeError(
                f"mask: expected a bool tensor of shape {tuple(valid.shape)}, got "
                f"{tuple(mk.shape)} of dtype {mk.dtype}"
            )
        valid = valid & mk
    b = pts.shape[0]
    if bool((valid.sum(1) < 3).any()):
        raise ShapeError("scans: every scan needs at least 3 valid points")
    if not 0.0 <= float(trim) < 1.0:
        raise ParameterError(f"trim: expected a fraction in [0, 1), got {trim}")
    lam = float(prior)
    if not math.isfinite(lam) or lam < 0:
        raise ParameterError(f"prior: expected a finite number ≥ 0, got {prior!r}")
    n_total = model.components.shape[0]
    k = n_total if n_components is None else _int_param(n_components, "n_components", 1)
    if k > n_total:
        raise ParameterError(f"n_components: the model has {n_total} components, got {k}")
    n_iter = _int_param(n_iter, "n_iter", 1)
    inner_iter = _int_param(inner_iter, "inner_iter", 1)

    mean = model.mean
    basis_all = (model.components[:k] * model.stddev[:k, None, None]).permute(1, 2, 0)
    if landmarks is not None:
        if landmark_ids is None:
            raise ParameterError("landmark_ids: required with landmarks")
        init = fit_landmarks_3d(
            model, landmarks, landmark_ids, n_components=k, prior=lam, scale=scale
        )
        if init.coeffs.dim() == 1:
            init = init._replace(**{f: getattr(init, f)[None] for f in ("coeffs", "R", "s", "t")})
        if init.coeffs.shape[0] != b:
            raise ShapeError(f"landmarks: expected {b} landmark sets, one per scan")
        pose, c = Pose(init.R, init.s, init.t), init.coeffs
    else:
        w = valid.to(dtype)
        centroid = (pts * w[..., None]).sum(1) / w.sum(1, keepdim=True)
        eye = torch.eye(3, dtype=dtype, device=device).expand(b, 3, 3)
        pose = Pose(eye, pts.new_ones(b), centroid - mean.mean(0))
        c = pts.new_zeros(b, k)

    rms_prev = None
    converged = torch.zeros(b, dtype=torch.bool, device=device)
    keep = valid
    rms = pts.new_zeros(b)
    it = 0
    bar = progress_bar(n_iter, "fit_dense", "iter", progress)
    for it in range(1, n_iter + 1):  # noqa: B007 - the count is returned
        bar.update()
        verts = _instance(mean, basis_all, pose, c)
        idx = _nearest_vertex(pts, verts)
        paired = verts.gather(1, idx[..., None].expand(-1, -1, 3))
        dist = (paired - pts).norm(dim=-1)
        keep = _trim(dist.detach(), valid, float(trim)) if trim > 0 else valid
        wk = keep.to(dtype)
        rms = ((dist.square() * wk).sum(1) / wk.sum(1)).sqrt()
        if rms_prev is not None:
            converged = (rms_prev - rms).abs() <= tol * rms_prev.clamp_min(1e-30)
            if bool(converged.all()):
                break
        rms_prev = rms.detach()
        bar.set_postfix_str(f"rms {float(rms.detach().max()):.2f} mm")
        # Merge the pairs of each vertex into one weighted target.
        n = mean.shape[0]
        weight = wk.new_zeros(b, n).scatter_add(1, idx, wk)
        target = pts.new_zeros(b, n, 3).scatter_add(
            1, idx[..., None].expand(-1, -1, 3), pts * wk[..., None]
        )
        active = (weight > 0).any(0).nonzero()[:, 0]
        wa = weight[:, active]
        ta = target[:, active] / wa.clamp_min(1e-30)[..., None]
        p = _solver.make_problem(mean[active], basis_all[active].contiguous(), ta, wa, lam)
        state = _solver.levenberg_marquardt(p, pose, c, inner_iter, ftol=0.0, fix_scale=not scale)
        pose, c = state.pose, state.coeffs
    bar.close()
    verts = _instance(mean, basis_all, pose, c)
    return DenseFit(c, pose.R, pose.s, pose.t, verts, rms, keep, converged, it)


def _instance(mean: torch.Tensor, basis: torch.Tensor, pose: Pose, c: torch.Tensor) -> torch.Tensor:
    """``s · (mean + basis c) @ R.T + t`` for all vertices: (B, N, 3)."""
    n = mean.shape[0]
    X = torch.addmm(mean.reshape(1, 3 * n), c, basis.reshape(3 * n, -1).T).reshape(-1, n, 3)
    return pose.s[:, None, None] * (X @ pose.R.transpose(1, 2)) + pose.t[:, None, :]
