"""Generalised Procrustes Analysis: align a collection of shapes to their common mean.

Gower, "Generalized Procrustes analysis", Psychometrika 40, 1975; thesis §4.4 (the deformed
templates are aligned by GPA before PCA). Each iteration fits every shape to the current mean by
Procrustes (batched), then re-estimates the mean. The mean is anchored rigidly to the first shape
at every step, so the result stays in the input frame (head frame: x left, y up, z forward).
Scale is kept by default (head size carries age); ``scale=True`` also removes it, the mean then
keeping the average centroid size of the inputs so that units stay millimetres.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite, check_points, check_shape
from torchcranio._deprecation import renamed_arguments
from torchcranio.errors import ConvergenceError, DegenerateInputError, ParameterError
from torchcranio.geometry.procrustes import _similarity

__all__ = ["GPAResult", "generalized_procrustes"]


class GPAResult(NamedTuple):
    """Result of :func:`generalized_procrustes`.

    Attributes:
        aligned: (S, N, D) shapes after alignment, ``s * shapes @ R.T + t``.
        mean: (N, D) the (weighted) mean of the aligned shapes.
        R: (S, D, D) rotations; s: (S,) scales (ones unless ``scale=True``); t: (S, D).
        iterations: iterations run.
        converged: whether the mean moved less than the tolerance.
    """

    aligned: torch.Tensor
    mean: torch.Tensor
    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    iterations: int
    converged: bool


def _centroid_size(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted RMS distance from the centroid: (..., N, D), weights (N,) summing to 1 → (...)."""
    c = (w[:, None] * x).sum(-2, keepdim=True)
    return ((x - c).square().sum(-1) * w).sum(-1).sqrt()


def _fit_to_mean(x: torch.Tensor, mean: torch.Tensor, w: torch.Tensor, scale: bool) -> tuple:
    """Umeyama fits of every shape (S, N, D) onto one target (N, D), weights (N,) summing to 1.

    The same result as :func:`~torchcranio.geometry.procrustes._similarity` with the target
    expanded, in fewer passes over the shapes: the target's centring is done once, and the
    cross-covariance ``Σ w (y − ȳ) xᵀ`` needs no centred copy of x (the weights sum to 1).
    """
    mx = torch.einsum("n,snd->sd", w, x)  # (S, D)
    my = w @ mean
    yc = mean - my
    var_x = torch.einsum("n,snd->s", w, x.square()) - mx.square().sum(-1)
    if bool((var_x <= 1e-300).any()):
        raise DegenerateInputError(
            "shapes: a shape has all its (weighted) points at one place; no rotation is defined"
        )
    cov = torch.einsum("nd,sne->sde", w[:, None] * yc, x)  # (S, D, D)
    u, sig, vh = torch.linalg.svd(cov)
    d = torch.sign(torch.linalg.det(u @ vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    flip = torch.ones_like(sig)
    flip[:, -1] = d
    rot = (u * flip[:, None, :]) @ vh
    s = (sig * flip).sum(-1) / var_x if scale else torch.ones_like(var_x)
    t = my - s[:, None] * (rot @ mx[..., None])[..., 0]
    return rot, s, t


def _apply(x: torch.Tensor, r: torch.Tensor, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``s · x @ Rᵀ + t`` for (S, N, D) shapes, scale folded into the rotation."""
    return torch.baddbmm(t[:, None, :], x, (s[:, None, None] * r).transpose(1, 2))


@renamed_arguments(shapes="meshes")
def generalized_procrustes(
    meshes: Any,
    scale: bool = False,
    weights: Any = None,
    max_iter: int = 100,
    tol: float = 1e-7,
    strict: bool = False,
) -> GPAResult:
    """Align shapes (S, N, D) to their common mean by rigid or similarity motions.

    Args:
        meshes: (S, N, D) vertex sets in correspondence, S ≥ 1, D ≥ 2 (millimetres;
            ``shapes`` before, a deprecated alias).
        scale: also normalise size (similarity GPA); False keeps each shape's size.
        weights: (N,) non-negative per-vertex weights (e.g. the triangle-area mass), or None.
        max_iter: maximum number of iterations.
        tol: stop when the mean moves less than ``tol`` times its centroid size (RMS).
        strict: raise :class:`ConvergenceError` when ``max_iter`` is reached first.

    Returns:
        :class:`GPAResult`. Computed in float64, returned in the input dtype.

    Example:
        >>> res = generalized_procrustes(torch.randn(5, 20, 3))
        >>> res.aligned.shape, res.mean.shape
        (torch.Size([5, 20, 3]), torch.Size([20, 3]))
    """
    x = as_tensor(meshes, "meshes")
    check_shape(x, "meshes", ["S", "N", "D"])
    x, _ = check_points(x, "meshes", dims=range(2, 16))
    if int(max_iter) < 1 or not tol > 0:
        raise ParameterError(f"max_iter, tol: expected ≥ 1 and > 0, got {max_iter}, {tol}")
    s_count, n, _ = x.shape
    x64 = x.double()
    if weights is None:
        w = torch.full((n,), 1.0 / n, dtype=torch.float64, device=x.device)
    else:
        w = as_tensor(weights, "weights").to(dtype=torch.float64, device=x.device)
        check_shape(w, "weights", ["N"], dims={"N": n})
        check_finite(w, "weights")
        if bool((w < 0).any()) or float(w.sum()) <= 0:
            raise ParameterError("weights: expected non-negative weights with a positive sum")
        w = w / w.sum()

    reference = x64[0]
    target_size = _centroid_size(x64, w).mean()
    mean = reference
    converged = False
    iterations = 0
    for iterations in range(1, int(max_iter) + 1):  # noqa: B007 - reported after the loop
        r, s, t = _fit_to_mean(x64, mean, w, scale)
        new_mean = _apply(x64, r, s, t).mean(0)
        # Fix the gauge: anchor the mean rigidly to the first shape, and its size when
        # scale is removed (otherwise similarity GPA shrinks towards a point).
        ra, _, ta = _similarity(new_mean[None], reference[None], w[None], False)
        new_mean = new_mean @ ra[0].T + ta[0]
        if scale:
            c = (w[:, None] * new_mean).sum(0)
            new_mean = c + (new_mean - c) * (target_size / _centroid_size(new_mean, w))
        shift = ((new_mean - mean).square().sum(-1) * w).sum().sqrt()
        mean = new_mean
        if float(shift) <= tol * float(target_size.clamp_min(1e-300)):
            converged = True
            break
    if not converged and strict:
        raise ConvergenceError(f"generalized_procrustes: no convergence in {max_iter} iterations")
    # Final fit of every shape to the converged mean.
    r, s, t = _fit_to_mean(x64, mean, w, scale)
    aligned = _apply(x64, r, s, t)
    dt = x.dtype
    return GPAResult(
        aligned.to(dt), aligned.mean(0).to(dt), r.to(dt), s.to(dt), t.to(dt), iterations, converged
    )
