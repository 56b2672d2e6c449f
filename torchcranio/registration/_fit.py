"""Small closed-form fits and subsampling shared by the correspondence methods.

``fit_affine`` is the least-squares affine map between two point sets in known correspondence:
the update of ICPD (thesis Algorithm 1, step 7) and the incremental global deformation that
SA-CPD separates from a CPD-nonrigid displacement (§5.2.3). The subsampling helpers keep CPD's
E-step affordable on full-resolution templates and scans: CPD runs on a subset and its
transformation is then applied to every vertex.
"""

from __future__ import annotations

import torch

from torchcranio.errors import DegenerateInputError

__all__ = [
    "fit_affine",
    "random_subset",
    "area_subset",
    "facing_subset",
    "vertex_areas",
    "as_float",
]


def as_float(x: torch.Tensor) -> torch.Tensor:
    """Integer tensors as the default float dtype; float tensors unchanged."""
    return x if x.is_floating_point() else x.to(torch.get_default_dtype())


def fit_affine(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares affine map ``target ≈ source @ B.T + t`` between corresponding points.

    Args:
        source: (M, D) float tensor.
        target: (M, D) float tensor, row i corresponding to ``source[i]``.
        weights: optional (M,) non-negative weights per correspondence.

    Returns:
        ``(B, t)``: (D, D) and (D,) tensors.

    Raises:
        DegenerateInputError: the (weighted) source points do not span D dimensions.
    """
    d = source.shape[1]
    w = torch.ones_like(source[:, 0]) if weights is None else weights.to(source.dtype)
    total = w.sum()
    if not total > 0:
        raise DegenerateInputError("fit_affine: all correspondence weights are zero")
    mu_s = (w[:, None] * source).sum(0) / total
    mu_t = (w[:, None] * target).sum(0) / total
    a = source - mu_s
    b = target - mu_t
    # Normal equations of the centred problem: (Aᵀ W A) Bᵀ = Aᵀ W B.
    ata = a.T @ (w[:, None] * a)
    atb = a.T @ (w[:, None] * b)
    scale = torch.diagonal(ata).sum() / d
    if not scale > 0 or torch.linalg.matrix_rank(ata / scale, rtol=1e-9) < d:
        raise DegenerateInputError(
            f"fit_affine: the source points do not span {d} dimensions (coplanar or coincident)"
        )
    bt = torch.linalg.solve(ata, atb)
    bmat = bt.T
    return bmat, mu_t - mu_s @ bt


def random_subset(n: int, k: int | None, generator: torch.Generator) -> torch.Tensor | None:
    """``k`` distinct indices out of ``n``, sorted, or None when no subsampling is needed."""
    if k is None or k >= n:
        return None
    return torch.randperm(n, generator=generator)[:k].sort().values


def vertex_areas(vertices: torch.Tensor, triangles: torch.Tensor | None) -> torch.Tensor | None:
    """(V,) barycentric vertex areas (a third of the adjacent triangles' areas), or None."""
    if triangles is None or triangles.numel() == 0:
        return None
    from torchcranio.geometry import mass_matrix

    m = mass_matrix(vertices.double(), triangles).coalesce()
    out = torch.zeros(vertices.shape[0], dtype=torch.float64)
    out.index_add_(0, m.indices()[0], m.values())
    return out


def area_subset(
    n: int, k: int | None, areas: torch.Tensor | None, generator: torch.Generator
) -> torch.Tensor | None:
    """``k`` distinct indices out of ``n`` drawn with probability proportional to ``areas``.

    Drawing each vertex with a probability proportional to the surface area it stands for gives
    a subset of uniform density over the surface, whatever the mesh's own sampling (the template
    is denser on the face and ears than on the cranium). Without areas the draw is uniform.
    """
    if k is None or k >= n:
        return None
    if areas is None:
        return random_subset(n, k, generator)
    w = areas.double().clamp_min(0) + 1e-12 * float(areas.max())
    return torch.multinomial(w, k, replacement=False, generator=generator).sort().values


def facing_subset(query: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Sorted distinct indices of the points nearest to each query point.

    CPD needs its two point sets at similar densities: a sparse subset of the template against
    an equally sparse but *independent* subset of a scan leaves the mixture at a large variance
    whose bias shrinks the fit. The scan points facing the template subset have the template
    subset's density and cover the same part of the surface.
    """
    from torchcranio.geometry import nearest_neighbours

    return torch.unique(nearest_neighbours(query, points).index)
