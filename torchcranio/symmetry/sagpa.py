"""Symmetry-plane aware generalised Procrustes analysis, SA-GPA (thesis §5.4.4, eq. 5.29–5.30).

Once every mesh has its symmetry plane at x = 0, the only similarity motions that keep it there
are a rotation about the x axis, a translation in y and z, and a uniform scale. SA-GPA aligns a
collection with those alone: remove the (weighted) y, z centre of mass (eq. 5.29–5.30), rotate
each mesh about x by the closed-form angle θ = atan2(F1, F2) that best matches the current mean,
optionally rescale, recompute the mean and iterate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from torchcranio._checks import check_points, check_shape
from torchcranio._deprecation import renamed_arguments
from torchcranio.errors import ConvergenceError, ParameterError, ShapeError
from torchcranio.symmetry.plane import _check_weights

__all__ = ["SAGPAResult", "rotation_x", "x_rotation_angle", "sa_gpa", "sa_gpa_unchecked"]


@dataclass
class SAGPAResult:
    """Output of :func:`sa_gpa`.

    Attributes:
        aligned: (S, N, 3) aligned meshes, ``s_k * X_k @ R_x(θ_k).T + t_k``.
        mean: (N, 3) mean of the aligned meshes.
        theta: (S,) rotation angles about x, radians.
        scale: (S,) scale factors (ones when ``scale=False``).
        translation: (S, 3) translations (x component 0).
        iterations: number of mean updates performed.
        converged: whether the relative change of the mean fell below ``tol``.
    """

    aligned: torch.Tensor
    mean: torch.Tensor
    theta: torch.Tensor
    scale: torch.Tensor
    translation: torch.Tensor
    iterations: int
    converged: bool

    @property
    def rotation(self) -> torch.Tensor:
        """(S, 3, 3) rotation matrices ``R_x(θ_k)``."""
        return rotation_x(self.theta)


def rotation_x(theta: torch.Tensor) -> torch.Tensor:
    """Rotation matrices about the x axis, (..., 3, 3), for angles ``theta`` (...,) in radians."""
    c, s = torch.cos(theta), torch.sin(theta)
    one, zero = torch.ones_like(theta), torch.zeros_like(theta)
    rows = [
        torch.stack([one, zero, zero], -1),
        torch.stack([zero, c, -s], -1),
        torch.stack([zero, s, c], -1),
    ]
    return torch.stack(rows, -2)


def x_rotation_angle(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Closed-form angle θ minimising ``Σ w_i ‖R_x(θ) p_i − q_i‖²`` (thesis §5.4.4).

    ``F1 = Σ w (y z̄ − z ȳ)``, ``F2 = Σ w (y ȳ + z z̄)``, ``θ = atan2(F1, F2)``, where (y, z) are
    the source's and (ȳ, z̄) the target's coordinates; both are assumed to have their y, z centre
    of mass at 0 (the x coordinates play no part).

    Args:
        source: (B, N, 3) points, millimetres.
        target: (B, N, 3) or (N, 3) points, millimetres.
        weights: optional (N,) weights.

    Returns:
        (B,) angles in radians.
    """
    dims = check_shape(source, "source", ["B", "N", 3])
    check_shape(target, "target", ["B?", "N", 3], dims=dims)
    if weights is not None:
        check_shape(weights, "weights", ["N"], dims=dims)
    y, z = source[..., 1], source[..., 2]
    if target.dim() == 2:
        # One target for the batch: two matrix-vector products per term, no (B, N) temporaries.
        yb, zb = target[:, 1], target[:, 2]
        if weights is not None:
            yb, zb = yb * weights, zb * weights
        return torch.atan2(y @ zb - z @ yb, y @ yb + z @ zb)
    yb, zb = target[..., 1], target[..., 2]
    f1 = y * zb - z * yb
    f2 = y * yb + z * zb
    if weights is not None:
        f1, f2 = f1 * weights, f2 * weights
    return torch.atan2(f1.sum(-1), f2.sum(-1))


def _yz_centre(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Weighted centre of mass with its x component zeroed, (B, 3)."""
    c = torch.einsum("n,bnd->bd", w, x) / w.sum()
    c = c.clone()
    c[:, 0] = 0.0
    return c


def _fit_to_mean(
    xs: torch.Tensor,
    ys: torch.Tensor,
    zs: torch.Tensor,
    size2: torch.Tensor,
    mean: torch.Tensor,
    w: torch.Tensor,
    scale: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form θ (and scale) of each centred mesh (coordinate planes (S, N)) to ``mean``."""
    yb, zb = mean[:, 1] * w, mean[:, 2] * w
    pair = torch.stack([yb, zb], 1)
    yy, yz = (ys @ pair).unbind(1)
    zy, zz = (zs @ pair).unbind(1)
    theta = torch.atan2(yz - zy, yy + zz)  # F1 = Σ w (y z̄ − z ȳ), F2 = Σ w (y ȳ + z z̄)
    if not scale:
        return theta, torch.ones_like(theta)
    c, sn = torch.cos(theta), torch.sin(theta)
    num = xs @ (mean[:, 0] * w) + c * (yy + zz) + sn * (yz - zy)
    return theta, num / size2


@renamed_arguments(shapes="meshes")
def sa_gpa(
    meshes: Any,
    scale: bool = False,
    weights: Any = None,
    max_iter: int = 100,
    tol: float | None = None,
    strict: bool = False,
) -> SAGPAResult:
    """Align meshes whose symmetry planes are at x = 0 with SA-GPA (thesis §5.4.4, eq. 5.29–5.30).

    Each mesh is moved by ``s_k * X_k @ R_x(θ_k).T + t_k`` with t_k in the y, z directions only,
    so every symmetry plane stays at x = 0. The mean starts as the first (y, z-centred) mesh; each
    iteration aligns every mesh to it in closed form and recomputes it. The gauge (the mean's own
    rotation about x and, with ``scale=True``, its size) is pinned to the first mesh.

    Args:
        meshes: (S, N, 3) vertex sets in correspondence, millimetres, symmetry planes at x = 0
            (see :func:`torchcranio.symmetry.plane.align_symmetry_plane`; ``shapes`` before, a
            deprecated alias).
        scale: also solve for a uniform scale per mesh.
        weights: optional (N,) non-negative per-vertex weights.
        max_iter: maximum number of mean updates.
        tol: convergence threshold on the relative change of the mean (Frobenius norm);
            default 1e-9 for float64 and 1e-6 for float32 input.
        strict: raise :class:`ConvergenceError` instead of returning ``converged=False``.

    Returns:
        An :class:`SAGPAResult`.

    Example:
        >>> res = sa_gpa(meshes)
        >>> res.aligned.shape
        torch.Size([12, 1423, 3])
    """
    x, batched = check_points(meshes, "meshes", dims=(3,))
    if not batched:
        raise ShapeError(f"meshes: expected a batch (S, N, 3), got shape {tuple(x.shape[1:])}")
    if max_iter < 1:
        raise ParameterError(f"max_iter: expected a positive integer, got {max_iter}")
    if tol is None:
        tol = 1e-9 if x.dtype == torch.float64 else 1e-6
    if not tol > 0:
        raise ParameterError(f"tol: expected a positive tolerance, got {tol}")
    w = _check_weights(weights, x.shape[1], x)
    return sa_gpa_unchecked(x, scale, w, max_iter, tol, strict)


def sa_gpa_unchecked(
    x: torch.Tensor,
    scale: bool,
    w: torch.Tensor | None,
    max_iter: int = 100,
    tol: float | None = None,
    strict: bool = False,
) -> SAGPAResult:
    """:func:`sa_gpa` on validated (S, N, 3) input (no re-validation pass over the data)."""
    if tol is None:
        tol = 1e-9 if x.dtype == torch.float64 else 1e-6
    n_shapes, n = x.shape[0], x.shape[1]
    w = x.new_ones(n) if w is None else w

    # eq. 5.29–5.30: factor out translation in y and z.
    shift = -_yz_centre(x, w)
    centred = x + shift[:, None]
    # Start from the first mesh, as in ordinary GPA: an average of unaligned meshes is blurred.
    mean = centred[0].clone()
    reference = mean.clone()
    ref_size = torch.sqrt((w[:, None] * reference**2).sum())

    # The loop works on contiguous coordinate planes and matrix–vector products only: rotations
    # about x mix y and z, so every quantity it needs (the angles, the scales and the new mean)
    # is a small product of X, Y, Z with a few vectors; no rotated copy of the data per step.
    xs, ys, zs = (centred[..., c].contiguous() for c in range(3))
    size2 = xs.square() @ w + ys.square() @ w + zs.square() @ w  # Σ w |p|², rotation invariant
    theta = x.new_zeros(n_shapes)
    s = x.new_ones(n_shapes)
    converged = False
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 (reported after the loop)
        theta, s = _fit_to_mean(xs, ys, zs, size2, mean, w, scale)
        sc, ss = s * torch.cos(theta) / n_shapes, s * torch.sin(theta) / n_shapes
        new_mean = torch.stack([s @ xs / n_shapes, sc @ ys - ss @ zs, ss @ ys + sc @ zs], -1)
        # Pin the gauge: rotate the new mean back onto the reference (and restore its size).
        phi = x_rotation_angle(new_mean[None], reference[None], w)[0]
        new_mean = new_mean @ rotation_x(phi).T
        if scale:
            new_mean = new_mean * (ref_size / torch.sqrt((w[:, None] * new_mean**2).sum()))
        change = torch.linalg.norm(new_mean - mean) / torch.linalg.norm(mean).clamp_min(1e-30)
        mean = new_mean
        if float(change) < tol:
            converged = True
            break
    if not converged and strict:
        raise ConvergenceError(f"sa_gpa: mean still changing after {max_iter} iterations")

    # Align once more to the final mean so the outputs are consistent with it.
    theta, s = _fit_to_mean(xs, ys, zs, size2, mean, w, scale)
    rot = rotation_x(theta)
    aligned = torch.bmm(centred, rot.transpose(1, 2) * s[:, None, None])
    translation = s[:, None] * (shift[:, None] @ rot.transpose(1, 2))[:, 0]
    return SAGPAResult(aligned, aligned.mean(0), theta, s, translation, iterations, converged)
