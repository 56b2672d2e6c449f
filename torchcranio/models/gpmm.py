"""Gaussian-process morphable models as :class:`LinearModel` s of deformations (thesis §4.3.1).

The kernel, its Karhunen-Loève basis and the closed-form posterior live in
:mod:`torchcranio.registration.gpmm` (pure functions on tensors). This module packs them as a
:class:`LinearModel` whose mean is the template's vertices and whose components are the KL basis,
so that sampling, projection and partial reconstruction work as for a PCA model:

    x = template + Σ_j b_j sqrt(λ_j) ψ_j,       b ~ N(0, I).

Each scalar eigenvector φ_j of the kernel gives three components, φ_j e_x, φ_j e_y, φ_j e_z, with
the same standard deviation sqrt(λ_j) (the kernel is a scalar times I_3).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_indices, check_shape
from torchcranio.errors import ModelError
from torchcranio.models.linear import LinearModel
from torchcranio.registration.gpmm import DeformationKernel, KLBasis, gp_posterior, kl_basis

__all__ = ["basis_of", "gaussian_process_model", "linear_model_from_basis", "posterior_model"]


def linear_model_from_basis(
    mean: Any,
    basis: KLBasis,
    triangles: Any = None,
    landmarks: Mapping[str, int] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> LinearModel:
    """A :class:`LinearModel` from a mean shape and a scalar KL basis.

    Args:
        mean: (V, 3) mean shape, millimetres.
        basis: :class:`KLBasis` with (V, r) eigenvectors and (r,) eigenvalues.
        triangles: passed to :class:`LinearModel`.
        landmarks: passed to :class:`LinearModel`.
        metadata: passed to :class:`LinearModel`.

    Returns:
        A float64 :class:`LinearModel` with 3r components, ordered by standard deviation.
    """
    m = as_tensor(mean, "mean", dtype=torch.float64)
    phi = basis.eigenvectors.to(torch.float64)
    check_shape(phi, "basis.eigenvectors", ["V", "r"], dims=check_shape(m, "mean", ["V", 3]))
    r = phi.shape[1]
    comps = torch.zeros(r, 3, m.shape[0], 3, dtype=torch.float64)
    for c in range(3):
        comps[:, c, :, c] = phi.T
    sd = basis.eigenvalues.to(torch.float64).clamp_min(0).sqrt().repeat_interleave(3)
    return LinearModel(
        m, comps.reshape(3 * r, m.shape[0], 3), sd, triangles, landmarks, None, metadata,
        dtype=torch.float64,
    )  # fmt: skip


def basis_of(model: LinearModel) -> KLBasis:
    """The scalar KL basis of a model made by :func:`linear_model_from_basis` (inverse of it).

    Raises:
        ModelError: the components are not the x/y/z copies of one scalar basis.
    """
    comps = model.components.detach().to(torch.float64)
    k, n, d = comps.shape
    if d != 3 or k % 3:
        raise ModelError(f"model: expected 3r components on (V, 3), got {tuple(comps.shape)}")
    phi = comps[0::3, :, 0].T.contiguous()
    for c in range(3):
        expect = torch.zeros(k // 3, n, 3, dtype=torch.float64)
        expect[:, :, c] = phi.T
        if not torch.allclose(comps[c::3], expect, atol=1e-10):
            raise ModelError("model: its components are not the x/y/z copies of a scalar basis")
    sd = model.stddev.detach().to(torch.float64)
    if not (torch.equal(sd[0::3], sd[1::3]) and torch.equal(sd[0::3], sd[2::3])):
        raise ModelError("model: the x/y/z copies of a scalar basis need equal stddev")
    lam = sd[0::3].square()
    return KLBasis(lam, phi)


def gaussian_process_model(
    template: Any,
    kernel: DeformationKernel | None = None,
    rank: int = 100,
    method: str = "nystrom",
    n_inducing: int | None = None,
) -> LinearModel:
    """The GPMM of a template: its deformation GP's KL basis as a :class:`LinearModel`.

    Args:
        template: a :class:`~torchcranio.Mesh` (its ``.regions`` set the per-region weights, its
            triangles and landmarks are kept) or a (V, 3) vertex tensor, millimetres.
        kernel: the :class:`DeformationKernel` (default one when None).
        rank: scalar eigenpairs kept; the model has 3·rank components.
        method: as :func:`torchcranio.registration.gpmm.kl_basis`.
        n_inducing: as :func:`torchcranio.registration.gpmm.kl_basis`.

    Returns:
        A float64 :class:`LinearModel` with mean = the template's vertices.

    Example:
        >>> from torchcranio.synthetic import head_template
        >>> gpmm = gaussian_process_model(head_template(10), rank=10, n_inducing=100)
        >>> gpmm
        LinearModel(n_vertices=990, dim=3, n_components=30)
        >>> gpmm.sample(4).shape
        torch.Size([4, 990, 3])
    """
    kernel = DeformationKernel() if kernel is None else kernel
    if hasattr(template, "vertices"):
        v, tri = template.vertices, getattr(template, "triangles", None)
        lms, regions = getattr(template, "landmarks", None), getattr(template, "regions", None)
    else:
        v, tri, lms, regions = template, None, None, None
    v = as_tensor(v, "template", dtype=torch.float64)
    basis = kl_basis(v, kernel, rank, regions, method, n_inducing)
    meta = {
        "kind": "gpmm",
        "scales": list(kernel.scales),
        "amplitudes": list(kernel.amplitudes),
        "region_weights": {k: list(w) for k, w in kernel.region_weights.items()},
        "blend": kernel.blend,
        "method": method,
    }
    return linear_model_from_basis(v, basis, tri, lms, meta)


def posterior_model(
    model: LinearModel, vertex_ids: Any, targets: Any, noise: Any = 1.0
) -> LinearModel:
    """The posterior GPMM given target positions of some vertices (thesis eq. 4.2-4.3).

    Args:
        model: a GPMM from :func:`gaussian_process_model`.
        vertex_ids: (L,) int64 vertices whose positions are observed.
        targets: (L, 3) their observed positions, millimetres.
        noise: observation noise variance, mm², a number or (L,).

    Returns:
        A :class:`LinearModel`: mean = the posterior mean shape (the adaptive template of
        eq. 4.3), components and standard deviations = the posterior covariance's eigenpairs.

    Example:
        >>> gpmm = gaussian_process_model(tpl, rank=10, n_inducing=100)
        >>> names = list(scan.landmarks)
        >>> lm_ids = torch.tensor([tpl.landmarks[n] for n in names])
        >>> scan_landmarks = torch.stack([scan.landmarks[n] for n in names])
        >>> post = posterior_model(gpmm, lm_ids, scan_landmarks, noise=1.0)
        >>> adapted = post.mean
        >>> adapted.shape
        torch.Size([1423, 3])
    """
    basis = basis_of(model)
    mean = model.mean.detach().to(torch.float64)
    ids = check_indices(vertex_ids, mean.shape[0], "vertex_ids")
    y = as_tensor(targets, "targets", dtype=torch.float64)
    check_shape(y, "targets", ["L", 3], dims={"L": ids.numel()})
    post = gp_posterior(basis.eigenvectors, basis.eigenvalues, ids, y - mean[ids], noise)
    meta = dict(model.metadata)
    meta["posterior_of"] = int(ids.numel())
    return linear_model_from_basis(
        mean + post.mean,
        KLBasis(post.eigenvalues, post.eigenvectors),
        model.triangles,
        model.landmarks,
        meta,
    )
