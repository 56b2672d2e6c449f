"""Step (C) of the ear augmentation (thesis §6.1, eq. 6.5): LB mesh editing to 2D landmarks.

Meshes are posed in the image frame of their scaled orthographic cameras
(:func:`pose_meshes`), edited so that their landmark vertices meet the 2D landmarks while the
Laplacian keeps the surface's shape (:func:`edit_to_landmarks`, one factorisation shared by
every image: :func:`edit_operator`), and posed back (:func:`unpose_meshes`).
:mod:`torchcranio.building.ear` runs the loop.
"""

from __future__ import annotations

import torch

from torchcranio.errors import ParameterError
from torchcranio.geometry import SparseLeastSquares, cotangent_laplacian

__all__ = ["pose_meshes", "unpose_meshes", "edit_operator", "edit_to_landmarks"]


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
