"""An ear model from few meshes and many 2D landmark sets by data augmentation (thesis §6.1).

Fig. 6.3 of the thesis, batched over all images:

0. **Initial model** (eq. 6.1): GPA without reflection (rigid, sizes kept) and PCA of the few
   meshes.
1. For every landmark set, with the current model:

   (A) **SOP fit** of shape and camera (eq. 6.2-6.4): the landmark fit passed in as ``fit``
       (normally :func:`torchcranio.fitting.fit_landmarks_2d`; building sits below fitting in
       the package layering, so the fit is handed in, see :func:`torchcranio.build_ear_model`),
       one call for the whole batch.

   (B) **Denoise** (§6.1.2): non-rigid CPD from the model mean to the fitted mesh with the
       known one-to-one correspondence, then the LB-regularised projection. With the
       correspondence known, CPD's E-step is the identity (no search, no outliers), so its EM
       reduces to the M-step ``(G + λσ² I) W = X − Y``, ``T = Y + G W`` alternated with the
       σ² update; here ``G`` is a Nyström approximation of the Gaussian kernel on the mean
       (its eigenbasis is computed once per round and shared by all images, so the step is a
       spectral filter of the displacement field, batched). The LB projection
       ``[λL; I] X = [λ L Y; T]`` is linear in ``T − Y``, which lies in the kernel's
       eigenbasis, so it is applied once to that basis (:func:`denoise_operator`).

   (C) **LB mesh editing to the 2D landmarks** (eq. 6.5): the denoised mesh is posed in the
       image frame by its fitted ``s, R, t`` and ``[λ L ; G S] X = [λ L X₀ ; x]`` is solved:
       x and y of the landmark vertices are constrained, z only by an anchor row, the mean z
       of the landmark vertices, kept at its posed value. Because ``L₃ = I₃ ⊗ L`` does not
       couple coordinates, z is then exactly the posed z: editing moves the mesh in the image
       plane only. x and y are ``X₀ + H (x − S X₀)`` with ``H = (λ²LᵀL + SᵀS)⁻¹ Sᵀ``
       (:func:`edit_operator`: one factorisation, M right-hand sides, shared by all images).
       The mesh is posed back by the inverse similarity.

2. **Build** (§6.1.4): GPA with scale removed (images carry no scale) and PCA of the augmented
   meshes; the original meshes stay in the set by default (``keep_originals``).
3. **Bootstrap** (§6.1.5): rounds repeat 1-2 with the new model, more shape components in (A)
   and a smaller λ in (C); the default schedules are K = 10, 20, 40 and λ = 1, 0.3, 0.1 (the
   issue's example, kept because each round's training error fell with them). The loop stops
   when the training landmark error of (A) changes by less than ``tol`` (1 %) or after
   ``max_rounds``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_indices
from torchcranio.building.pca import pca
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry import SparseLeastSquares, cotangent_laplacian
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.models.linear import LinearModel

__all__ = [
    "EarRound",
    "EarModelResult",
    "initial_ear_model",
    "DenoiseOperator",
    "denoise_operator",
    "denoise_ears",
    "edit_operator",
    "edit_to_landmarks",
    "pose_meshes",
    "AugmentedSets",
    "augment_landmark_sets",
    "unpose_meshes",
    "augment_ear_model",
]


@dataclass
class EarRound:
    """One bootstrap round of :func:`augment_ear_model`.

    Attributes:
        round: 1-based round number.
        n_components: shape components used by the fit (A).
        stiffness: λ of the editing (C).
        fit_error_px: mean over the sets of the mean 2D landmark distance after (A), pixels.
        denoised_error_px: the same after (B). edited_error_px: the same after (C).
        n_samples: meshes in the model built at the end of the round.
        seconds: wall time of the round (fit, denoise, edit, build).
        change: relative change of ``fit_error_px`` from the previous round (None first).
        step_seconds: wall time of each step, ``{"fit", "denoise", "edit", "build"}``.
    """

    round: int
    n_components: int
    stiffness: float
    fit_error_px: float
    denoised_error_px: float
    edited_error_px: float
    n_samples: int
    seconds: float
    change: float | None = None
    step_seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class EarModelResult:
    """Result of :func:`augment_ear_model`.

    ``model`` (the ear :class:`LinearModel`, the 55 landmark vertex ids in
    ``metadata["landmark_ids"]``), ``history`` (one :class:`EarRound` per round), ``initial`` (the
    model of the meshes alone) and ``augmented`` ((B, N, 3) the last round's edited meshes, model
    frame).
    """

    model: LinearModel
    history: list[EarRound]
    initial: LinearModel
    augmented: torch.Tensor = field(repr=False)


def _model(
    shapes: torch.Tensor,
    triangles: torch.Tensor,
    landmark_ids: torch.Tensor,
    scale: bool,
    names: Sequence[str] | None,
    meta: dict[str, Any],
) -> LinearModel:
    gpa = generalized_procrustes(shapes, scale=scale)
    res = pca(gpa.aligned)
    landmarks = {}
    if names is not None:
        landmarks = {n: int(i) for n, i in zip(names, landmark_ids.tolist())}
    metadata = {
        "landmark_ids": [int(i) for i in landmark_ids],
        "n_samples": res.n_samples,
        "total_variance": float(res.total_variance),
    }
    metadata.update(meta)
    return LinearModel(
        res.mean,
        res.components,
        res.stddev,
        triangles=triangles,
        landmarks=landmarks,
        metadata=metadata,
        dtype=shapes.dtype,
    )


def initial_ear_model(
    meshes: Any,
    triangles: Any,
    landmark_ids: Any,
    landmark_names: Sequence[str] | None = None,
) -> LinearModel:
    """The initial ear model of eq. 6.1: rigid GPA (no reflection, sizes kept) and PCA.

    Args:
        meshes: (S, N, 3) ears in correspondence (canonical right ears), millimetres, S ≥ 2.
        triangles: (F, 3) int64.
        landmark_ids: (55,) vertex of each landmark.
        landmark_names: optional names of the landmarks (stored in ``model.landmarks``).

    Returns:
        :class:`LinearModel` (S − 1 components at most) with ``metadata["landmark_ids"]``.
    """
    x, f, ids = _check_meshes(meshes, triangles, landmark_ids)
    return _model(x, f, ids, False, landmark_names, {"kind": "ear", "stage": "initial"})


def _check_meshes(
    meshes: Any, triangles: Any, landmark_ids: Any
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = as_tensor(meshes, "meshes")
    if not x.is_floating_point():
        x = x.double()
    if x.dim() != 3 or x.shape[-1] != 3 or x.shape[0] < 2:
        raise ShapeError(f"meshes: expected (S, N, 3) with S >= 2, got {tuple(x.shape)}")
    check_finite(x, "meshes")
    f = as_tensor(triangles, "triangles").long()
    if f.dim() != 2 or f.shape[1] != 3:
        raise ShapeError(f"triangles: expected (F, 3), got {tuple(f.shape)}")
    check_indices(f.reshape(-1), x.shape[1], "triangles")
    ids = check_indices(landmark_ids, x.shape[1], "landmark_ids")
    if ids.dim() != 1 or ids.numel() < 4:
        raise ShapeError(f"landmark_ids: expected (M,) with M >= 4, got {tuple(ids.shape)}")
    return x, f, ids


def pose_meshes(X: torch.Tensor, R: torch.Tensor, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) meshes in the image frame of their SOP cameras.

    ``s · X @ R.T + (t, 0)``, so that the first two coordinates are the projections (eq. 6.3) and z
    is the scaled depth.
    """
    t3 = torch.cat([t, t.new_zeros(t.shape[0], 1)], -1)
    return s[:, None, None] * (X @ R.transpose(1, 2)) + t3[:, None]


def unpose_meshes(
    Y: torch.Tensor, R: torch.Tensor, s: torch.Tensor, t: torch.Tensor
) -> torch.Tensor:
    """Inverse of :func:`pose_meshes`."""
    t3 = torch.cat([t, t.new_zeros(t.shape[0], 1)], -1)
    return ((Y - t3[:, None]) / s[:, None, None]) @ R


def _nystrom_basis(
    y: torch.Tensor, beta: float, n_landmarks: int, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenpairs of a Nyström approximation of the Gaussian kernel on points.

    The kernel is ``exp(−|y_i − y_j|² / (2β²))``, approximated from ``n_landmarks`` random
    points.

    Args:
        y: (N, 3) points, millimetres.
        beta: kernel width, millimetres.
        n_landmarks: Nyström points.
        seed: seed of the point choice.

    Returns:
        (N, k) orthonormal eigenvectors and their (k,) eigenvalues.
    """
    n = y.shape[0]
    g = torch.Generator().manual_seed(seed)
    m = min(n, n_landmarks)
    pick = torch.randperm(n, generator=g)[:m]
    C = torch.exp(-torch.cdist(y, y[pick]).square() / (2 * beta * beta))  # (N, m)
    W = C[pick]
    ew, ev = torch.linalg.eigh(W)
    keep = ew > 1e-10 * ew.max()
    w_isqrt = ev[:, keep] / ew[keep].sqrt()  # W^{-1/2} on its range
    M = w_isqrt.T @ (C.T @ C) @ w_isqrt
    lam, U = torch.linalg.eigh(M)
    keep2 = lam > 1e-10 * lam.max()
    lam, U = lam[keep2], U[:, keep2]
    Q = C @ w_isqrt @ U / lam.sqrt()
    return Q, lam


class DenoiseOperator(NamedTuple):
    """What step (B) shares across a batch: everything that depends on the mean only.

    Attributes:
        mean: (N, 3) the model mean Y, millimetres.
        basis: (N, k) orthonormal eigenvectors Q of the (Nyström) CPD kernel on the mean.
        eigenvalues: (k,) their kernel eigenvalues g.
        projected: (N, k) ``(λ²LᵀL + I)⁻¹ Q``, the LB projection applied to the basis.
        gram: (k, k) ``QᵀQ`` (the identity up to rounding; kept so that the σ² update is
            exact for the computed basis).
    """

    mean: torch.Tensor
    basis: torch.Tensor
    eigenvalues: torch.Tensor
    projected: torch.Tensor
    gram: torch.Tensor


def denoise_operator(
    mean: torch.Tensor,
    triangles: torch.Tensor,
    beta: float = 6.0,
    stiffness: float = 1.0,
    n_landmarks: int = 400,
    seed: int = 0,
    laplacian: torch.Tensor | None = None,
) -> DenoiseOperator:
    """Factorise step (B) once for a batch (:func:`denoise_ears`).

    The CPD kernel's eigenbasis is computed once on the mean, and the LB projection
    ``(λ²LᵀL + I)⁻¹`` is applied to that basis (k right-hand sides of one factorisation)
    instead of to every image's mesh (3B right-hand sides).

    Args:
        mean: (N, 3) the model mean, millimetres.
        triangles: (F, 3) int64.
        beta: width of CPD's Gaussian kernel, millimetres.
        stiffness: λ of the LB projection.
        n_landmarks: Nyström points of the kernel approximation.
        seed: seed of the Nyström points.
        laplacian: optional (N, N) Laplacian of the mean (default: cotangent).

    Returns:
        :class:`DenoiseOperator`.
    """
    y = mean.detach().double()
    Q, g = _nystrom_basis(y, float(beta), n_landmarks, seed)
    L = cotangent_laplacian(y, triangles) if laplacian is None else laplacian
    n = y.shape[0]
    solver = SparseLeastSquares(L, torch.arange(n), lam=float(stiffness))
    return DenoiseOperator(y, Q, g, solver.solve_normal(Q), Q.T @ Q)


def denoise_ears(
    mean: torch.Tensor,
    fitted: torch.Tensor,
    triangles: torch.Tensor,
    beta: float = 6.0,
    lam: float = 2.0,
    stiffness: float = 1.0,
    n_iter: int = 5,
    n_landmarks: int = 400,
    seed: int = 0,
    operator: DenoiseOperator | None = None,
) -> torch.Tensor:
    """Step (B), §6.1.2: CPD from the mean to every fitted mesh, then the LB projection.

    CPD is non-rigid with the known one-to-one correspondence, so its E-step is the identity
    and EM reduces to the M-step ``(G + λσ² I) W = X − Y``, ``T = Y + G W``, alternated with
    the σ² update. With ``G = Q diag(g) Qᵀ`` (Nyström, orthonormal Q) the M-step is the
    spectral filter ``G W = Q diag(g / (g + λσ²)) Qᵀ (X − Y)`` and the σ² update needs only
    the coefficients ``c = Qᵀ (X − Y)``: ``|X − Y − Q a|² = |X − Y|² − 2 cᵀa + aᵀ QᵀQ a``
    with ``a = c ∘ filter``, so the EM loop runs on (B, k, 3) coefficients. The LB projection
    ``[λL; I] X = [λ L Y; T]`` gives
    ``X = Y + (λ²LᵀL + I)⁻¹ (T − Y)``, linear in ``T − Y``, hence
    ``X = Y + P diag(filter) Qᵀ (X − Y)`` with ``P`` from :func:`denoise_operator`.

    Args:
        mean: (N, 3) the model mean Y, millimetres.
        fitted: (B, N, 3) the fitted meshes X.
        triangles: (F, 3).
        beta: width of CPD's Gaussian kernel, millimetres.
        lam: CPD's λ (motion coherence).
        stiffness: λ of the LB projection ``[λL; I] X = [λ L Y; T]``.
        n_iter: EM iterations (M-step and σ² update; the E-step is the identity).
        n_landmarks: Nyström points of the kernel approximation.
        seed: seed of the Nyström points.
        operator: a :func:`denoise_operator` of this mean (then ``beta``, ``stiffness``,
            ``n_landmarks`` and ``seed`` are its own); built here when None.

    Returns:
        (B, N, 3) denoised meshes.
    """
    if operator is None:
        operator = denoise_operator(mean, triangles, beta, stiffness, n_landmarks, seed)
    y, Q, g, P, gram = operator
    b, n = fitted.shape[:2]
    d = fitted.double() - y  # (B, N, 3) displacements X − Y
    cols = d.permute(1, 0, 2).reshape(n, -1)  # (N, 3B): one matrix product for the batch
    k = Q.shape[1]
    coef = (Q.T @ cols).reshape(k, b, 3).permute(1, 0, 2)  # (B, k, 3)
    d2 = d.square().sum((1, 2))
    sigma2 = d2 / (3 * n)  # (B,)
    for _ in range(max(1, n_iter)):
        filt = g[None] / (g[None] + float(lam) * sigma2[:, None])  # (B, k)
        kept = coef * filt[..., None]
        # |d − Q a|² = |d|² − 2 cᵀa + aᵀ QᵀQ a, a = c ∘ f
        cols_k = kept.permute(1, 0, 2).reshape(k, -1)  # (k, 3B): one product for the batch
        quad = (cols_k * (gram @ cols_k)).reshape(k, b, 3).sum((0, 2))
        sigma2 = (d2 - 2 * (coef * kept).sum((1, 2)) + quad).clamp_min(0) / (3 * n)
        sigma2 = sigma2.clamp_min(1e-12)
    moved = P @ kept.permute(1, 0, 2).reshape(-1, 3 * b)  # (N, 3B)
    return (y + moved.reshape(n, b, 3).permute(1, 0, 2)).to(fitted.dtype)


def edit_operator(
    laplacian: torch.Tensor, landmark_ids: torch.Tensor, stiffness: float
) -> torch.Tensor:
    """Factorise step (C) once for a batch (:func:`edit_to_landmarks`).

    For one coordinate, ``[λL; S] X = [λ L X₀; x]`` has the normal equations
    ``(λ²LᵀL + SᵀS) X = λ²LᵀL X₀ + Sᵀ x``, so ``X = X₀ + H (x − S X₀)`` with
    ``H = (λ²LᵀL + SᵀS)⁻¹ Sᵀ``: M right-hand sides of one factorisation serve every image.

    Args:
        laplacian: (N, N) Laplacian.
        landmark_ids: (M,) constrained vertices.
        stiffness: λ > 0.

    Returns:
        (N, M) the influence matrix H.

    Raises:
        ParameterError: λ is not positive.
    """
    if not float(stiffness) > 0:
        raise ParameterError(f"stiffness: expected λ > 0, got {stiffness!r}")
    n, m = laplacian.shape[0], landmark_ids.numel()
    solver = SparseLeastSquares(laplacian, landmark_ids, lam=float(stiffness))
    St = torch.zeros(n, m, dtype=torch.float64)
    St.index_put_((landmark_ids, torch.arange(m)), torch.ones(m, dtype=torch.float64), True)
    return solver.solve_normal(St)


def edit_to_landmarks(
    posed: torch.Tensor,
    triangles: torch.Tensor,
    landmark_ids: torch.Tensor,
    landmarks_2d: torch.Tensor,
    stiffness: float,
    laplacian: torch.Tensor | None = None,
    influence: torch.Tensor | None = None,
) -> torch.Tensor:
    """Step (C), eq. 6.5: ``[λ L ; G S] X = [λ L X₀ ; x]`` for meshes posed in the image frame.

    ``G S`` selects x and y of the landmark vertices; z is anchored by one row holding the mean
    z of the landmark vertices at its value in ``posed``. L acts on each coordinate alone, so
    z's system ``[λL; a] z = [λ L z₀; a z₀]`` is solved exactly by ``z = z₀``: z is returned
    unchanged (no solve), and x and y are ``X₀ + H (x − S X₀)`` with the influence matrix ``H``
    of :func:`edit_operator`. As λ → 0 the landmark vertices' x, y meet the 2D landmarks.

    Args:
        posed: (B, N, 3) meshes in the image frame (:func:`pose_meshes`), pixels.
        triangles: (F, 3).
        landmark_ids: (M,) vertices.
        landmarks_2d: (B, M, 2) pixels.
        stiffness: λ > 0.
        laplacian: optional (N, N) Laplacian (default: cotangent Laplacian of ``posed[0]``;
            cotangents are similarity invariant, so that of the model mean serves every pose).
        influence: optional (N, M) :func:`edit_operator` of this Laplacian, ids and λ.

    Returns:
        (B, N, 3) edited meshes, image frame.

    Raises:
        ParameterError: λ is not positive.
    """
    if not float(stiffness) > 0:
        raise ParameterError(f"stiffness: expected λ > 0, got {stiffness!r}")
    if influence is None:
        L = cotangent_laplacian(posed[0].double(), triangles) if laplacian is None else laplacian
        influence = edit_operator(L, landmark_ids, stiffness)
    b, n = posed.shape[:2]
    H = influence.to(posed.dtype)
    r = landmarks_2d.to(posed.dtype) - posed[:, landmark_ids, :2]  # (B, M, 2)
    step = H @ r.permute(1, 0, 2).reshape(r.shape[1], -1)  # (N, 2B)
    xy = posed[..., :2] + step.reshape(n, b, 2).permute(1, 0, 2)
    return torch.cat([xy, posed[..., 2:]], -1)


def _landmark_error(points: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(B,) mean 2D distance between (B, M, 2) points and landmarks."""
    return (points - x).norm(dim=-1).mean(-1)


def _schedule(values: Any, name: str, rounds: int, cast: type) -> list:
    vals = [cast(v) for v in (values if isinstance(values, (list, tuple)) else [values])]
    if not vals:
        raise ParameterError(f"{name}: expected at least one value")
    return [vals[min(i, len(vals) - 1)] for i in range(rounds)]


def augment_ear_model(
    meshes: Any,
    landmarks_2d: Any,
    triangles: Any,
    landmark_ids: Any,
    *,
    fit: Callable[..., Any],
    max_rounds: int = 3,
    n_components: Sequence[int] | int = (10, 20, 40),
    stiffness: Sequence[float] | float = (1.0, 0.3, 0.1),
    tol: float = 0.01,
    prior: float = 2.25,
    denoise: bool = True,
    denoise_beta: float = 6.0,
    denoise_lam: float = 2.0,
    denoise_stiffness: float = 1.0,
    keep_originals: bool = True,
    landmark_names: Sequence[str] | None = None,
) -> EarModelResult:
    """Grow an ear model from few meshes and many 2D landmark sets (thesis §6.1, Fig. 6.3).

    Args:
        meshes: (S, N, 3) ears in correspondence (canonical right ears), millimetres.
        landmarks_2d: (B, M, 2) landmark sets, pixels (other people's ears).
        triangles: (F, 3).
        landmark_ids: (M,) vertex of each landmark.
        fit: the batched SOP landmark fit, called as ``fit(model, landmarks, ids,
            n_components=k, prior=prior)`` and returning ``coeffs, R, s, t`` fields
            (:func:`torchcranio.fitting.fit_landmarks_2d`).
        max_rounds: bootstrap rounds (1: a single pass).
        n_components: K per round (the last value repeats; capped by the model's size).
        stiffness: λ of the editing (C) per round (the last value repeats).
        tol: stop when the training fit error changes by less than this fraction.
        prior: landmark noise variance of the fit, pixels².
        denoise: run step (B) (False: edit the fitted meshes directly).
        denoise_beta: see :func:`denoise_ears`.
        denoise_lam: see :func:`denoise_ears`.
        denoise_stiffness: see :func:`denoise_ears`.
        keep_originals: the S meshes stay in every augmented set (default True).
        landmark_names: optional names stored in the model's ``landmarks``.

    Returns:
        :class:`EarModelResult`.
    """
    x_meshes, f, ids = _check_meshes(meshes, triangles, landmark_ids)
    x2d = as_tensor(landmarks_2d, "landmarks_2d").to(x_meshes.dtype)
    if x2d.dim() != 3 or x2d.shape[1:] != (ids.numel(), 2):
        raise ShapeError(f"landmarks_2d: expected (B, {ids.numel()}, 2), got {tuple(x2d.shape)}")
    check_finite(x2d, "landmarks_2d")
    if isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 1:
        raise ParameterError(f"max_rounds: expected an integer >= 1, got {max_rounds!r}")
    ks = _schedule(n_components, "n_components", max_rounds, int)
    lams = _schedule(stiffness, "stiffness", max_rounds, float)
    if any(k < 1 for k in ks) or any(not lam > 0 for lam in lams):
        raise ParameterError("n_components and stiffness: expected K >= 1 and λ > 0")
    initial = initial_ear_model(x_meshes, f, ids, landmark_names)
    model = initial
    history: list[EarRound] = []
    edited = x_meshes.new_zeros(0)
    for r in range(max_rounds):
        t0 = time.perf_counter()
        k = min(ks[r], model.n_components)
        out = augment_landmark_sets(
            model,
            x2d,
            ids,
            fit=fit,
            n_components=k,
            stiffness=lams[r],
            prior=prior,
            denoise=denoise,
            denoise_args=(denoise_beta, denoise_lam, denoise_stiffness),
        )
        edited = out.meshes
        errors = [float(e.mean()) for e in (out.fit_error, out.denoised_error, out.edited_error)]
        t1 = time.perf_counter()
        train = torch.cat([x_meshes, edited]) if keep_originals else edited
        meta = {"kind": "ear", "stage": f"round {r + 1}", "keep_originals": keep_originals}
        model = _model(train, f, ids, True, landmark_names, meta)
        steps = dict(out.seconds or {})
        steps["build"] = time.perf_counter() - t1
        change = None
        if history:
            prev = history[-1].fit_error_px
            change = abs(errors[0] - prev) / max(prev, 1e-12)
        dt = time.perf_counter() - t0
        history.append(EarRound(r + 1, k, lams[r], *errors, train.shape[0], dt, change, steps))
        if change is not None and change < tol:
            break
    return EarModelResult(model, history, initial, edited)


class AugmentedSets(NamedTuple):
    """Result of :func:`augment_landmark_sets`.

    Attributes:
        meshes: (B, N, 3) reconstructed ears, model frame (the fit posed back by its camera).
        R: (B, 3, 3), s: (B,), t: (B, 2): the fitted SOP cameras (eq. 6.3).
        fit_error, denoised_error, edited_error: (B,) mean 2D landmark distance (pixels)
            after (A), (B) and (C) (equal when a step is skipped).
        seconds: wall time of each step, ``{"fit", "denoise", "edit"}``.
    """

    meshes: torch.Tensor
    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    fit_error: torch.Tensor
    denoised_error: torch.Tensor
    edited_error: torch.Tensor
    seconds: dict[str, float] | None = None


def augment_landmark_sets(
    model: LinearModel,
    landmarks_2d: torch.Tensor,
    landmark_ids: torch.Tensor,
    *,
    fit: Callable[..., Any],
    n_components: int,
    stiffness: float = 1.0,
    prior: float = 2.25,
    denoise: bool = True,
    edit: bool = True,
    denoise_args: tuple[float, float, float] = (6.0, 2.0, 1.0),
) -> AugmentedSets:
    """Steps (A)-(C) of §6.1 for a batch of landmark sets with one model.

    Args:
        model: the ear :class:`LinearModel` (triangles needed for (B) and (C)).
        landmarks_2d: (B, M, 2) pixels.
        landmark_ids: (M,).
        fit: the batched SOP fit (see :func:`augment_ear_model`).
        n_components: K of (A).
        stiffness: λ of (C).
        prior: noise variance of (A), pixels².
        denoise: run step (B).
        edit: run step (C).
        denoise_args: ``(beta, lam, stiffness)`` of :func:`denoise_ears`.

    Returns:
        :class:`AugmentedSets`.
    """
    x2d = landmarks_2d
    ids = landmark_ids
    f = model.triangles
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    res = fit(model, x2d, ids, n_components=n_components, prior=prior)
    R, s, t = res.R.to(x2d.dtype), res.s.to(x2d.dtype), res.t.to(x2d.dtype)
    with torch.no_grad():
        fitted = model(res.coeffs.to(model.dtype)).to(x2d.dtype)  # (B, N, 3)
    e_fit = _landmark_error(pose_meshes(fitted[:, ids], R, s, t)[..., :2], x2d)
    t1 = time.perf_counter()
    seconds["fit"] = t1 - t0
    mean = model.mean.detach().to(x2d.dtype)
    L = cotangent_laplacian(mean.double(), f) if (denoise or edit) else None
    X0 = fitted
    if denoise:
        beta, cpd_lam, stiff = denoise_args
        op = denoise_operator(mean, f, beta=beta, stiffness=stiff, laplacian=L)
        X0 = denoise_ears(mean, fitted, f, lam=cpd_lam, operator=op)
    posed = pose_meshes(X0, R, s, t)
    e_den = _landmark_error(posed[:, ids, :2], x2d)
    t2 = time.perf_counter()
    seconds["denoise"] = t2 - t1
    if edit:
        H = edit_operator(L, ids, stiffness)  # type: ignore[arg-type]
        posed = edit_to_landmarks(posed, f, ids, x2d, stiffness, influence=H)
    e_edit = _landmark_error(posed[:, ids, :2], x2d)
    meshes = unpose_meshes(posed, R, s, t)
    seconds["edit"] = time.perf_counter() - t2
    return AugmentedSets(meshes, R, s, t, e_fit, e_den, e_edit, seconds)
