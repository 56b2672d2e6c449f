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
       eigenbasis, so it is applied once to that basis (:func:`denoise_operator`; the step is
       :mod:`torchcranio.building.ear_denoise`).

   (C) **LB mesh editing to the 2D landmarks** (eq. 6.5): the denoised mesh is posed in the
       image frame by its fitted ``s, R, t`` and ``[λ L ; G S] X = [λ L X₀ ; x]`` is solved:
       x and y of the landmark vertices are constrained, z only by an anchor row, the mean z
       of the landmark vertices, kept at its posed value. Because ``L₃ = I₃ ⊗ L`` does not
       couple coordinates, z is then exactly the posed z: editing moves the mesh in the image
       plane only. x and y are ``X₀ + H (x − S X₀)`` with ``H = (λ²LᵀL + SᵀS)⁻¹ Sᵀ``
       (:func:`edit_operator`: one factorisation, M right-hand sides, shared by all images).
       The mesh is posed back by the inverse similarity (the step is
       :mod:`torchcranio.building.ear_edit`).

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
from torchcranio.building.ear_denoise import DenoiseOperator, denoise_ears, denoise_operator
from torchcranio.building.ear_denoise import _nystrom_basis as _nystrom_basis
from torchcranio.building.ear_edit import (
    edit_operator,
    edit_to_landmarks,
    pose_meshes,
    unpose_meshes,
)
from torchcranio.building.pca import pca
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry import cotangent_laplacian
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


def _landmark_error(points: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(B,) mean 2D distance between (B, M, 2) points and landmarks."""
    return (points - x).norm(dim=-1).mean(-1)


def _schedule(values: Any, name: str, rounds: int, cast: type) -> list:
    vals = [cast(v) for v in (values if isinstance(values, (list, tuple)) else [values])]
    if not vals:
        raise ParameterError(f"{name}: expected at least one value")
    return [vals[min(i, len(vals) - 1)] for i in range(rounds)]


def _schedules(
    max_rounds: int, n_components: Sequence[int] | int, stiffness: Sequence[float] | float
) -> tuple[list[int], list[float]]:
    """Checked per-round K and λ for ``max_rounds`` rounds (the last value repeats)."""
    if isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 1:
        raise ParameterError(f"max_rounds: expected an integer >= 1, got {max_rounds!r}")
    ks = _schedule(n_components, "n_components", max_rounds, int)
    lams = _schedule(stiffness, "stiffness", max_rounds, float)
    if any(k < 1 for k in ks) or any(not lam > 0 for lam in lams):
        raise ParameterError("n_components and stiffness: expected K >= 1 and λ > 0")
    return ks, lams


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
    ks, lams = _schedules(max_rounds, n_components, stiffness)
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
