"""Symmetry-plane estimation and alignment in closed form (thesis §5.4.2, eq. 5.24–5.25).

Eq. 5.25 asks for the plane (unit normal n, offset d) whose reflection best maps every vertex
p_i onto its partner q_i = p_sym(i). With the pair midpoints m_i = (p_i + q_i) / 2 and
differences u_i = p_i − q_i, the reflection residual expands to

    Σ ‖p_i − 2 (n·p_i − d) n − q_i‖² = Σ ‖u_i‖² − Σ (n·u_i)² + 4 Σ (n·m_i − d)²,

so d = n·m̄ (the plane passes through the midpoints' centroid) and n is the eigenvector of
smallest eigenvalue of ``4 C_m − C_u`` (C_m the midpoints' scatter, C_u the differences'). The
thesis' recipe (PCA of the midpoints, least-variance direction) is this with the C_u term
dropped; keeping it is still closed form and is exact for eq. 5.25 — on a wide, shallow surface
the midpoints alone leave the rotation about the vertical axis poorly determined. The alignment is
the smallest rotation taking n to +x, then a translation along x putting the plane at x = 0.
"""

from __future__ import annotations

from typing import Any

import torch

from torchcranio._checks import as_tensor, check_points, check_shape
from torchcranio.errors import DegenerateInputError, ShapeError
from torchcranio.symmetry.topology import SymmetricTopology, symmetric_topology

__all__ = [
    "symmetry_plane",
    "plane_alignment",
    "align_symmetry_plane",
    "align_symmetry_plane_unchecked",
]


def _check_weights(weights: Any, n: int, like: torch.Tensor) -> torch.Tensor | None:
    if weights is None:
        return None
    w = as_tensor(weights, "weights", dtype=like.dtype, device=like.device)
    check_shape(w, "weights", ["N"], dims={"N": n})
    if bool((w < 0).any()) or float(w.sum()) <= 0:
        raise DegenerateInputError("weights: expected non-negative weights with a positive sum")
    return w


def symmetry_plane(
    vertices: Any, sym: Any, weights: Any = None, midpoints_only: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Best-fit symmetry plane of a mesh with symmetric topology (thesis §5.4.2, eq. 5.25).

    The exact minimiser of eq. 5.25 (module docstring): through the centroid of the pair
    midpoints, normal the least eigenvector of ``4 C_mid − C_diff``. Set ``midpoints_only=True``
    for the thesis' midpoint-PCA approximation. The normal's sign is chosen so that it points
    along +x as far as possible (``normal[0] >= 0``).

    Args:
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres.
        sym: (N,) symmetric-partner permutation or a SymmetricTopology.
        weights: optional (N,) non-negative per-vertex weights.
        midpoints_only: ignore the pair differences (PCA of the midpoints alone).

    Returns:
        ``(normal, centre)``: unit normals (B, 3) and points on the planes (B, 3) (unbatched
        (3,), (3,) for unbatched input); the plane is ``{p : normal · (p - centre) = 0}``.

    Raises:
        DegenerateInputError: the midpoints lie on a line or a point, so no unique plane exists.
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    topo = symmetric_topology(sym)
    if topo.n_vertices != v.shape[1]:
        raise ShapeError(f"sym: has {topo.n_vertices} entries but the mesh has {v.shape[1]}")
    w = _check_weights(weights, v.shape[1], v)
    normal, centre = _symmetry_plane(v, topo, w, midpoints_only)
    return (normal, centre) if batched else (normal[0], centre[0])


def _symmetry_plane(
    v: torch.Tensor, topo: SymmetricTopology, w: torch.Tensor | None, midpoints_only: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`symmetry_plane` on validated (B, N, 3) input → (B, 3), (B, 3)."""
    sym = topo.sym.to(v.device)
    if w is None:
        w = v.new_ones(v.shape[1])
    # A pair's weight is shared by its two (identical) midpoints; average the pair's weights.
    w = 0.5 * (w + w[sym])
    w = w / w.sum()
    # With pair-symmetric weights the midpoints' centre is the vertices' centre c, and with
    # a = v − c, b = partner − c the matrix of eq. 5.25 is Σ w [(a+b)(a+b)ᵀ − (a−b)(a−b)ᵀ]
    # = 2 (K + Kᵀ), K = Σ w a bᵀ = Σ w v partnerᵀ − c cᵀ: one gather and two small products.
    centre = torch.einsum("n,bnd->bd", w, v)
    weighted = v[:, sym].mul_(w[:, None])
    k = v.transpose(1, 2) @ weighted - centre[:, :, None] * centre[:, None, :]
    cov = 2.0 * (k + k.transpose(1, 2))
    if midpoints_only:
        # 4 Σ w (mid − c)(mid − c)ᵀ = 2 Σ w a aᵀ + K + Kᵀ.
        second = v.transpose(1, 2) @ (v * w[:, None]) - centre[:, :, None] * centre[:, None, :]
        cov = 2.0 * second + 0.5 * cov
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    scale = (evals[:, 2] - evals[:, 0]).clamp_min(torch.finfo(v.dtype).tiny)
    if bool((evals[:, 1] - evals[:, 0] <= 1e-10 * scale).any()):
        raise DegenerateInputError(
            "vertices: the pair midpoints are collinear (or coincide), so the symmetry plane is "
            "not determined"
        )
    normal = evecs[:, :, 0]
    return torch.where(normal[:, :1] < 0, -normal, normal), centre


def plane_alignment(normal: Any, centre: Any) -> tuple[torch.Tensor, torch.Tensor]:
    """The rigid motion ``p @ R.T + t`` taking the plane ``normal · (p - centre) = 0`` to x = 0.

    R is the smallest rotation taking ``normal`` to +x (Rodrigues' formula; never a reflection)
    and t moves along x only, so y and z are otherwise left where they were.

    Args:
        normal: (B, 3) or (3,) unit normals.
        centre: (B, 3) or (3,) points on the planes, millimetres.

    Returns:
        ``(R, t)`` of shapes (B, 3, 3) and (B, 3) (or (3, 3), (3,) unbatched).
    """
    n = as_tensor(normal, "normal")
    c = as_tensor(centre, "centre", dtype=n.dtype, device=n.device)
    batched = n.dim() == 2
    n, c = n.reshape(-1, 3), c.reshape(-1, 3)
    n = n / n.norm(dim=1, keepdim=True)
    # A normal pointing to -x is first flipped: it names the same plane.
    n = torch.where(n[:, :1] < 0, -n, n)
    ex = torch.zeros_like(n)
    ex[:, 0] = 1.0
    axis = torch.linalg.cross(n, ex)  # sin(angle) * unit axis
    cos = n[:, 0]
    k = torch.zeros(n.shape[0], 3, 3, dtype=n.dtype, device=n.device)
    k[:, 0, 1], k[:, 0, 2] = -axis[:, 2], axis[:, 1]
    k[:, 1, 0], k[:, 1, 2] = axis[:, 2], -axis[:, 0]
    k[:, 2, 0], k[:, 2, 1] = -axis[:, 1], axis[:, 0]
    eye = torch.eye(3, dtype=n.dtype, device=n.device).expand_as(k)
    r = eye + k + (k @ k) / (1.0 + cos)[:, None, None]
    t = torch.zeros_like(c)
    t[:, 0] = -(c * n).sum(dim=1)  # (R c)_x = n · c because R n = e_x
    return (r, t) if batched else (r[0], t[0])


def align_symmetry_plane(
    vertices: Any, sym: Any, weights: Any = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Move each mesh rigidly so that its best-fit symmetry plane becomes x = 0 (thesis §5.4.2).

    Args:
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres.
        sym: (N,) symmetric-partner permutation or a SymmetricTopology.
        weights: optional (N,) per-vertex weights.

    Returns:
        ``(aligned, R, t)`` with ``aligned = vertices @ R.T + t``: (B, N, 3), (B, 3, 3), (B, 3)
        (unbatched shapes for unbatched input).

    Example:
        >>> aligned, R, t = align_symmetry_plane(meshes, template.sym)
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    topo = symmetric_topology(sym)
    if topo.n_vertices != v.shape[1]:
        raise ShapeError(f"sym: has {topo.n_vertices} entries but the mesh has {v.shape[1]}")
    w = _check_weights(weights, v.shape[1], v)
    aligned, r, t = align_symmetry_plane_unchecked(v, topo, w)
    return (aligned, r, t) if batched else (aligned[0], r[0], t[0])


def align_symmetry_plane_unchecked(
    v: torch.Tensor, topo: SymmetricTopology, w: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`align_symmetry_plane` on validated (B, N, 3) input (no re-validation pass)."""
    normal, centre = _symmetry_plane(v, topo, w, False)
    r, t = plane_alignment(normal, centre)
    return torch.baddbmm(t[:, None].expand(-1, v.shape[1], -1), v, r.transpose(1, 2)), r, t
