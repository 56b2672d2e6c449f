"""Fitting a linear model to 2D or 3D landmarks, batched and differentiable.

2D (thesis §6.1.1, eq. 6.2-6.4): the model's landmark vertices, seen through a scaled
orthographic camera, should land on the observed image landmarks. The fit starts linearly, the
way eos does (Huber et al., VISAPP 2016): an affine camera by least squares on the current
shape, made the nearest scaled orthographic camera, then the linear least-squares shape for
that camera; the two alternate ``n_alternations`` times. A joint Levenberg-Marquardt
refinement of rotation (axis-angle increments), scale, translation and shape then minimises
eq. 6.4 plus the Gaussian prior exactly (the thesis uses Matlab's trust-region ``lsqnonlin``
for the same problem); it reuses the linear start's factorisation of the shape block for
cheap chord steps (see ``torchcranio/fitting/_solver.py``) and stops when every fit of the
batch has converged.

3D: the same with a similarity (Umeyama's Procrustes for the linear start) instead of the
camera.

Every step is a tensor operation on the whole batch, so thousands of fits run in one call, and
gradients flow from the results back to the landmarks (and the model) through the unrolled
iterations. The energy is

    E = Σ_i w_i ||x_i − SOP(X_i(c); R, t, s)||² + prior · ||c||²,

``prior`` being the variance of the landmark noise (image units² in 2D, model units² in 3D):
the result is the MAP estimate under the model's N(0, I) prior on the coefficients. eos's
``fit_shape_to_landmarks_linear(..., lambda=λ, detector_standard_deviation=σ)`` minimises the
same energy with ``prior = λ σ²``.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_indices, check_shape
from torchcranio._deprecation import renamed_arguments
from torchcranio.camera.estimation import affine_camera_unchecked, nearest_sop_unchecked
from torchcranio.errors import (
    DegenerateInputError,
    ModelError,
    NonFiniteError,
    ParameterError,
    ShapeError,
)
from torchcranio.fitting import _solver
from torchcranio.fitting._solver import Pose

__all__ = ["LandmarkFit", "fit_landmarks_2d", "fit_landmarks_3d"]


class LandmarkFit(NamedTuple):
    """Result of :func:`fit_landmarks_2d` or :func:`fit_landmarks_3d`.

    Attributes:
        coeffs: (B, k) shape coefficients in standard deviations.
        R: (B, 3, 3) rotation.
        s: (B,) scale.
        t: (B, 2) image translation (2D) or (B, 3) translation (3D); the fitted landmarks are
            ``s · (vertices @ R.T)[:, :2] + t`` (2D) or ``s · vertices @ R.T + t`` (3D).
        reprojection_error: (B,) root mean square over the observed landmarks (weighted by
            ``weights``) of the distance between observed and fitted positions, in the
            landmarks' units.
        converged: (B,) bool, the refinement's (actual or predicted) relative energy decrease
            fell below ``ftol``, or the next step would move the points by a negligible amount.
        energy: (B,) final value of the minimised energy.
        points: (B, L, 2) or (B, L, 3) fitted landmark positions.
        iterations: refinement iterations run.

    Unbatched inputs give the same fields without the batch dimension.
    """

    coeffs: torch.Tensor
    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    reprojection_error: torch.Tensor
    converged: torch.Tensor
    energy: torch.Tensor
    points: torch.Tensor
    iterations: int

    @property
    def rms_error(self) -> torch.Tensor:
        """Alias of ``reprojection_error`` (the natural name for 3D fits)."""
        return self.reprojection_error


def _check_model(model: Any) -> None:
    for attr in ("mean", "components", "stddev"):
        if not isinstance(getattr(model, attr, None), torch.Tensor):
            raise ModelError(
                f"model: expected a LinearModel (mean, components, stddev), got "
                f"{type(model).__name__} without .{attr}"
            )
    if model.mean.dim() != 2 or model.mean.shape[1] != 3:
        raise ModelError(
            f"model: expected a 3D shape model, mean of shape (N, 3), got {tuple(model.mean.shape)}"
        )


def _int_param(value: Any, name: str, low: int) -> int:
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, torch.Tensor))
        and not (isinstance(value, float) and value.is_integer())
    ):
        raise ParameterError(f"{name}: expected an integer ≥ {low}, got {value!r}")
    v = int(value)
    if v < low:
        raise ParameterError(f"{name}: expected an integer ≥ {low}, got {v}")
    return v


def _check_inputs(
    model: Any,
    points: Any,
    vertex_ids: Any,
    weights: Any,
    n_components: Any,
    prior: Any,
    dim: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, int, float, bool]:
    """Validate the public arguments; returns trusted (B, L, dim) points, ids, weights, k, λ."""
    _check_model(model)
    dtype, device = model.mean.dtype, model.mean.device
    name = "landmarks"
    x = as_tensor(points, name)
    if not x.is_floating_point():
        x = x.to(dtype)
    check_shape(x, name, ["B?", "L", dim])
    batched = x.dim() == 3
    x = (x if batched else x.unsqueeze(0)).to(dtype=dtype, device=device)
    b, n_lm = x.shape[:2]
    if b == 0 or n_lm == 0:
        raise ShapeError(f"{name}: expected at least one landmark set, got {tuple(x.shape)}")
    ids = check_indices(vertex_ids, model.mean.shape[0], "landmark_ids").to(device)
    dims = {"B": b, "L": n_lm}
    check_shape(ids, "landmark_ids", ["L"], dims=dims)
    w = None
    if weights is not None:
        w = as_tensor(weights, "weights").to(dtype=dtype, device=device)
        check_shape(w, "weights", ["B?", "L"], dims=dims)
        if not bool(torch.isfinite(w).all()) or bool((w < 0).any()):
            raise ParameterError("weights: expected finite, non-negative weights (0 = missing)")
    # Missing landmarks may be NaN as long as their weight is 0.
    bad = ~torch.isfinite(x).all(-1)  # (B, L)
    if bool(bad.any()):
        if w is None or bool((w.expand(b, n_lm)[bad] != 0).any()):
            raise NonFiniteError(
                f"{name}: {int(bad.sum())} landmarks hold NaN or Inf; mark missing landmarks with "
                "weight 0 (weights=...)"
            )
        x = torch.where(bad[..., None], torch.zeros_like(x), x)
    n_total = model.components.shape[0]
    k = n_total if n_components is None else _int_param(n_components, "n_components", 1)
    if k > n_total:
        raise ParameterError(f"n_components: the model has {n_total} components, got {k}")
    try:
        lam = float(prior)
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"prior: expected a number ≥ 0, got {prior!r}") from exc
    if not math.isfinite(lam) or lam < 0:
        raise ParameterError(f"prior: expected a finite number ≥ 0, got {prior!r}")
    n_obs = (w > 0).sum(-1).expand(b) if w is not None else torch.full((b,), n_lm, device=x.device)
    need = 4 if dim == 2 else 3
    if bool((n_obs < need).any()):
        raise DegenerateInputError(
            f"{name}: a fit needs at least {need} observed landmarks, got {int(n_obs.min())} "
            f"in batch element {int(n_obs.argmin())}"
        )
    n_pose = 6 if dim == 2 else 7
    if lam == 0 and bool((dim * n_obs < k + n_pose).any()):
        raise DegenerateInputError(
            f"{name}: {int(n_obs.min())} observed landmarks give {dim * int(n_obs.min())} "
            f"equations for {k} shape and {n_pose} pose unknowns; use prior > 0 or fewer "
            "n_components"
        )
    return x, ids, w, k, lam, batched


class _Frame(NamedTuple):
    """The normalisation of a landmark problem (float64 constants, no gradient).

    Targets ``(x − centre) / scale`` per batch element, model points ``(X − model_centre) /
    model_scale`` (``model_centre`` is zero today; kept so the inverse stays general).
    """

    centre: torch.Tensor  # (B, q)
    scale: float
    model_centre: torch.Tensor  # (3,)
    model_scale: float


def _spread(points: torch.Tensor, observed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centroids (B, q) and RMS radii (B,) of the observed points (B, L, q), in float64."""
    x = points.detach().double()
    m = observed.double()
    n = m.sum(-1).clamp_min(1.0)
    centre = (x * m[..., None]).sum(1) / n[:, None]
    radius = (((x - centre[:, None]).square().sum(-1) * m).sum(-1) / n).sqrt()
    return centre, radius


def _landmark_problem(
    model: Any,
    ids: torch.Tensor,
    k: int,
    x: torch.Tensor,
    w: torch.Tensor | None,
    lam: float,
    name: str,
    common_scale: bool = False,
) -> tuple[_solver.Problem, _Frame]:
    """The fitting problem, centred and scaled to unit size on both sides.

    The minimiser is equivariant under that normalisation (the prior is divided by the square
    of the targets' scale), so the result is the same in exact arithmetic, and coordinates of
    1e8 or 1e-6 are solved as well as millimetres. The constants are computed in float64 and
    carry no gradient: the fit does not depend on them, so the gradients are unchanged.
    Degenerate targets (all observed landmarks at one place) and model landmarks raise
    :class:`DegenerateInputError` naming the argument.
    """
    b, n_lm, _ = x.shape
    observed = torch.ones(b, n_lm, dtype=torch.bool, device=x.device)
    if w is not None:
        observed = (w > 0).expand(b, n_lm)
    centre, radius = _spread(x, observed)
    magnitude = (x.detach().double().abs() * observed[..., None]).amax((1, 2))
    tiny = 4.0 * torch.finfo(x.dtype).eps
    flat = ~(radius > tiny * magnitude) | ~(radius > 0)
    if bool(flat.any()):
        e = int(flat.nonzero()[0, 0])
        raise DegenerateInputError(
            f"{name}: all {int(observed[e].sum())} observed landmarks of batch element {e} lie at "
            "one place; neither pose nor shape is defined"
        )
    lm = model.mean.detach()[ids].double()[None]
    m_centre, m_radius = _spread(lm, torch.ones(1, n_lm, dtype=torch.bool, device=lm.device))
    if not float(m_radius[0]) > float(tiny * lm.abs().max()):
        raise DegenerateInputError(
            "landmark_ids: the model's landmark vertices lie at one place; no pose is defined"
        )
    scale = float(radius.square().mean().sqrt())
    model_scale = scale if common_scale else float(m_radius[0])
    # The model is scaled but not moved: eos's linear start keeps the affine camera's
    # translation, which is equivariant under scaling and target shifts only.
    frame = _Frame(centre, scale, torch.zeros_like(m_centre[0]), model_scale)
    dt = x.dtype
    mean = (model.mean[ids] - frame.model_centre.to(dt)) / model_scale  # (L, 3)
    basis = (model.components[:k, ids] * model.stddev[:k, None, None]).permute(1, 2, 0)
    targets = (x - centre.to(dt)[:, None]) / scale
    problem = _solver.make_problem(
        mean, (basis / model_scale).contiguous(), targets, w, lam / scale**2
    )
    return problem, frame


def _to_caller(fit: LandmarkFit, frame: _Frame) -> LandmarkFit:
    """A batched fit of the normalised problem in the caller's units (inverse of the frame)."""
    dt = fit.points.dtype
    c = frame.centre.to(dt)
    ratio = frame.scale / frame.model_scale
    s = fit.s * ratio
    q = c.shape[-1]
    moved_centre = (fit.R @ frame.model_centre.to(dt))[:, :q]  # (B, q): R m
    t = fit.t * frame.scale + c - s[:, None] * moved_centre
    return fit._replace(
        s=s,
        t=t,
        reprojection_error=fit.reprojection_error * frame.scale,
        energy=fit.energy * frame.scale**2,
        points=fit.points * frame.scale + c[:, None],
    )


def _rms(p: _solver.Problem, r: torch.Tensor) -> torch.Tensor:
    if p.weights is None:
        return r.square().sum(-1).mean(-1).sqrt()
    w = p.weights.expand(r.shape[:2])
    return (_solver.data_energy(p, r) / w.sum(-1)).sqrt()


def _finish(
    p: _solver.Problem, pose: Pose, c: torch.Tensor, state: _solver.LMState | None, batched: bool
) -> LandmarkFit:
    X = _solver.shapes(p, c)
    r = _solver.residuals(p, X, pose)
    fitted = r + p.targets
    e = _solver.energy(p, r, c)
    if state is None:
        conv, its = torch.zeros_like(e, dtype=torch.bool), 0
    else:
        conv, its = state.converged, state.iterations
    res = LandmarkFit(c, pose.R, pose.s, pose.t, _rms(p, r), conv, e, fitted, its)
    if batched:
        return res
    return LandmarkFit(*(v[0] for v in res[:-1]), its)


def _camera_2d(p: _solver.Problem, X: torch.Tensor) -> Pose:
    w = None if p.weights is None else p.weights.expand(X.shape[:2])
    M, t, _ = affine_camera_unchecked(p.targets, X, w)
    cam = nearest_sop_unchecked(M, t)
    return Pose(cam.R, cam.s, cam.t)


@renamed_arguments(vertex_ids="landmark_ids", n_iter="max_iter")
def fit_landmarks_2d(
    model: Any,
    landmarks: Any,
    landmark_ids: Any,
    weights: Any = None,
    n_components: int | None = None,
    prior: float = 1.0,
    max_iter: int = 5,
    n_alternations: int = 1,
    ftol: float = 1e-6,
) -> LandmarkFit:
    """Fit shape and a scaled orthographic camera to 2D landmarks (thesis §6.1.1, eq. 6.4).

    Args:
        model: a 3D :class:`~torchcranio.LinearModel` (N vertices, K components).
        landmarks: (B, L, 2) or (L, 2) float tensor, image units (pixels). Missing landmarks
            may be NaN if their weight is 0.
        landmark_ids: (L,) int, the model vertex of each landmark (``vertex_ids`` before;
            deprecated alias).
        weights: None, (L,) or (B, L) non-negative weights; 0 marks a missing landmark.
        n_components: number k ≤ K of leading components fitted (default all).
        prior: variance of the landmark noise in image units² (weight of ``||c||²``); 0 for
            plain least squares.
        max_iter: maximum Levenberg-Marquardt iterations (0: the linear start only); fits
            usually converge in 2-4 (``n_iter`` before; deprecated alias).
        n_alternations: camera / shape alternations of the linear start (≥ 1). One is enough
            to start the refinement; more reproduce eos's alternation (and its result, with
            ``max_iter=0``).
        ftol: relative energy decrease below which an element counts as converged.

    Returns:
        :class:`LandmarkFit` with ``landmarks ≈ s · (model(coeffs)[:, landmark_ids] @ R.T)[..., :2]
        + t``.

    Raises:
        ShapeError, ParameterError, NonFiniteError, ModelError: bad arguments.
        DegenerateInputError: fewer than 4 observed landmarks, coplanar model landmarks, or
            more unknowns than equations with ``prior=0``.

    Example:
        >>> ids = model.landmark_indices()                    # (L,) vertex indices
        >>> heads = model(torch.randn(3, model.n_components))  # (3, N, 3)
        >>> landmarks_2d = 2.0 * heads[:, ids, :2] + 100.0    # frontal views, 2 px per mm
        >>> fit = fit_landmarks_2d(model, landmarks_2d, ids)
        >>> fit.coeffs.shape, fit.R.shape, fit.reprojection_error.shape
        (torch.Size([3, 10]), torch.Size([3, 3, 3]), torch.Size([3]))
    """
    x, ids, w, k, lam, batched = _check_inputs(
        model, landmarks, landmark_ids, weights, n_components, prior, dim=2
    )
    n_iter = _int_param(max_iter, "max_iter", 0)
    n_alternations = _int_param(n_alternations, "n_alternations", 1)
    p, frame = _landmark_problem(model, ids, k, x, w, lam, "landmarks")
    if _flat(p, p.mean[None]):
        raise DegenerateInputError(
            "landmark_ids: the model's landmarks lie on a plane or a line; the camera is "
            "undetermined"
        )
    fit = _chunked(p, True, lambda q: _fit_2d(q, n_iter, n_alternations, float(ftol)))
    return _unbatched(_to_caller(fit, frame), batched)


def _unbatched(fit: LandmarkFit, batched: bool) -> LandmarkFit:
    return fit if batched else LandmarkFit(*(v[0] for v in fit[:-1]), fit.iterations)


def _fit_2d(p: _solver.Problem, n_iter: int, n_alternations: int, ftol: float) -> LandmarkFit:
    b, k = p.targets.shape[0], p.flat.shape[1]
    c = p.targets.new_zeros(b, k)
    pose = _camera_2d(p, p.mean[None].expand(b, -1, -1))
    for i in range(n_alternations):
        c, factor = _solver.shape_given_camera(p, pose)
        if i + 1 < n_alternations:
            pose = _camera_2d(p, _solver.shapes(p, c))
    state = None
    if n_iter > 0:
        state = _solver.levenberg_marquardt(p, pose, c, n_iter, ftol, factor=factor)
        pose, c = state.pose, state.coeffs
    return _finish(p, pose, c, state, True)


# Batch elements are independent: solving them in chunks keeps the (chunk, k, k) normal
# matrices in cache, and the chunks run on a small thread pool because torch factorises a batch
# of matrices one after the other on a single core (the LAPACK calls release the GIL).
_CHUNK = 256


def _chunked(p: _solver.Problem, batched: bool, fit) -> LandmarkFit:
    b = p.targets.shape[0]
    if b <= _CHUNK:
        res = fit(p)
    else:
        chunks = []
        for i in range(0, b, _CHUNK):
            w = p.weights
            if w is not None and w.dim() == 2:
                w = w[i : i + _CHUNK]
            chunks.append(p._replace(targets=p.targets[i : i + _CHUNK], weights=w))
        threads = torch.get_num_threads()
        workers = min(threads, len(chunks))
        if workers > 1:
            grad = torch.is_grad_enabled()

            def run(q: _solver.Problem) -> LandmarkFit:
                with torch.set_grad_enabled(grad):  # grad mode is thread-local
                    return fit(q)

            # One intra-op thread per worker: the chunks are the parallelism, and nested
            # OpenMP teams would oversubscribe the cores.
            torch.set_num_threads(1)
            try:
                with ThreadPoolExecutor(workers) as pool:
                    parts = list(pool.map(run, chunks))
            finally:
                torch.set_num_threads(threads)
        else:
            parts = [fit(q) for q in chunks]
        fields = [torch.cat([getattr(r, f) for r in parts]) for f in LandmarkFit._fields[:-1]]
        res = LandmarkFit(*fields, max(r.iterations for r in parts))
    if batched:
        return res
    return LandmarkFit(*(v[0] for v in res[:-1]), res.iterations)


def _flat(p: _solver.Problem, X: torch.Tensor) -> bool:
    """True when the mean landmarks (with positive weight) are (nearly) coplanar."""
    X0 = X[0].detach().double()
    if p.weights is not None:
        keep = p.weights > 0 if p.weights.dim() == 1 else (p.weights > 0).all(0)
        X0 = X0[keep] if int(keep.sum()) >= 4 else X0
    sv = torch.linalg.svdvals(X0 - X0.mean(0))
    return bool(sv[2] <= 1e-6 * sv[0])


@renamed_arguments(points="landmarks", vertex_ids="landmark_ids", n_iter="max_iter")
def fit_landmarks_3d(
    model: Any,
    landmarks: Any,
    landmark_ids: Any,
    weights: Any = None,
    n_components: int | None = None,
    prior: float = 1.0,
    max_iter: int = 5,
    n_alternations: int = 2,
    scale: bool = True,
    ftol: float = 1e-6,
) -> LandmarkFit:
    """Fit shape and a similarity (or rigid motion) to 3D landmarks.

    Minimises ``Σ_i w_i ||s · X_i(c) @ R.T + t − p_i||² + prior · ||c||²``: Procrustes
    (Umeyama) on the current shape alternated with the linear shape solve, then a joint
    Levenberg-Marquardt refinement, as in :func:`fit_landmarks_2d`.

    Args:
        model: a 3D :class:`~torchcranio.LinearModel`.
        landmarks: (B, L, 3) or (L, 3) float tensor, model units (millimetres); missing ones
            may be NaN if their weight is 0 (``points`` before; deprecated alias).
        landmark_ids: (L,) model vertex of each landmark (``vertex_ids`` before; deprecated
            alias).
        weights: None, (L,) or (B, L) non-negative weights (0 = missing).
        n_components: number of leading components fitted (default all).
        prior: variance of the point noise, model units²; 0 for plain least squares.
        max_iter: maximum refinement iterations (``n_iter`` before; deprecated alias).
        n_alternations: linear-start alternations.
        scale: fit a similarity (True) or a rigid motion (False, s = 1).
        ftol: relative energy decrease that counts as converged.

    Returns:
        :class:`LandmarkFit` with ``landmarks ≈ s · model(coeffs)[:, landmark_ids] @ R.T + t``;
        ``reprojection_error`` (alias ``rms_error``) is the RMS 3D distance.
    """
    x, ids, w, k, lam, batched = _check_inputs(
        model, landmarks, landmark_ids, weights, n_components, prior, dim=3
    )
    n_iter = _int_param(max_iter, "max_iter", 0)
    n_alternations = _int_param(n_alternations, "n_alternations", 1)
    # A rigid fit keeps s = 1: both sides then share one length unit.
    p, frame = _landmark_problem(model, ids, k, x, w, lam, "landmarks", common_scale=not scale)
    fit = _chunked(p, True, lambda q: _fit_3d(q, n_iter, n_alternations, bool(scale), float(ftol)))
    return _unbatched(_to_caller(fit, frame), batched)


def _similarity(p: _solver.Problem, X: torch.Tensor, scale: bool) -> Pose:
    from torchcranio.geometry.procrustes import procrustes

    w = None if p.weights is None else p.weights.expand(X.shape[:2])
    R, s, t = procrustes(X, p.targets, scale=scale, weights=w)
    return Pose(R, s, t)


def _fit_3d(
    p: _solver.Problem,
    n_iter: int,
    n_alternations: int,
    scale: bool,
    ftol: float,
    pose: Pose | None = None,
    c: torch.Tensor | None = None,
) -> LandmarkFit:
    b, k = p.targets.shape[0], p.flat.shape[1]
    if c is None:
        c = p.targets.new_zeros(b, k)
    if pose is None:
        pose = _similarity(p, _solver.shapes(p, c), scale)
    for i in range(n_alternations):
        c, factor = _solver.shape_given_camera(p, pose)
        if i + 1 < n_alternations:
            pose = _similarity(p, _solver.shapes(p, c), scale)
    state = None
    if n_iter > 0:
        state = _solver.levenberg_marquardt(
            p, pose, c, n_iter, ftol, fix_scale=not scale, factor=factor
        )
        pose, c = state.pose, state.coeffs
    return _finish(p, pose, c, state, True)
