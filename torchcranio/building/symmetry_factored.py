"""Building a symmetry-factored model (thesis §5.4, eq. 5.31–5.32).

Pipeline: symmetry-plane alignment of every mesh (§5.4.2) → point-set symmetrisation (§5.4.3) →
SA-GPA of the symmetrised meshes (§5.4.4; the same motion is applied to the originals) → PCA of
the reduced symmetric meshes (eq. 5.31) → mean-free PCA of the residuals x − T x_sym (eq. 5.32).

The symmetric PCA is computed in the metric of the full mesh: a left vertex stands for itself and
its mirror image, so its reduced coordinates carry weight 2 and the midline's y, z weight 1. Then
``T P_sym`` is orthonormal in R^{3N} and the symmetric and asymmetric variances are both in mm²
of the whole head, comparable with each other and with a plain PCA model.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

import torch

from torchcranio._checks import as_tensor, check_finite
from torchcranio.building.pca import pca
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError
from torchcranio.models.symmetry_factored import SymmetryFactoredModel, allocate_by_variance
from torchcranio.symmetry.plane import align_symmetry_plane_unchecked
from torchcranio.symmetry.sagpa import rotation_x, sa_gpa_unchecked
from torchcranio.symmetry.symmetrise import symmetrise_unchecked
from torchcranio.symmetry.topology import (
    SymmetricTopology,
    from_reduced,
    symmetric_topology,
    symmetrise_average,
    to_reduced,
)

__all__ = [
    "SymmetryFactoredData",
    "prepare_symmetry_factored",
    "fit_symmetry_factored",
    "build_symmetry_factored_model",
]


class SymmetryFactoredData(NamedTuple):
    """Aligned training data of a symmetry-factored model.

    Attributes:
        aligned: (S, N, 3) subjects after plane alignment and SA-GPA, millimetres.
        symmetric: (S, N, 3) their symmetrised versions, exactly symmetric, same frame.
    """

    aligned: torch.Tensor
    symmetric: torch.Tensor


def _read(meshes: Any) -> torch.Tensor:
    x = as_tensor(meshes, "meshes")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    if x.dim() != 3 or x.shape[2] != 3 or x.shape[0] < 2:
        raise ShapeError(f"meshes: expected shape (S, N, 3) with S ≥ 2, got {tuple(x.shape)}")
    check_finite(x, "meshes")
    return x


def prepare_symmetry_factored(
    meshes: Any,
    sym: Any,
    triangles: Any = None,
    symmetrisation: str = "laplacian",
    smoothness: float = 100.0,
    laplacian: str = "mean",
    scale: bool = False,
    align_plane: bool = True,
) -> SymmetryFactoredData:
    """Plane alignment → symmetrisation → SA-GPA (thesis §5.4.2–5.4.4).

    Args:
        meshes: (S, N, 3) subjects in correspondence, millimetres.
        sym: (N,) symmetric-partner permutation or a SymmetricTopology.
        triangles: (F, 3) triangles; required for ``symmetrisation="laplacian"``.
        symmetrisation: "laplacian" (position + LB distortion, §5.4.3) or "average" (linear
            averaging with the reflected partner).
        smoothness: λ of :func:`~torchcranio.symmetry.symmetrise.symmetrise`.
        laplacian: "mean" (one Laplacian, of the population mean, for all subjects: one
            factorisation) or "subject" (each subject's own, as in the thesis; slower).
        scale: let SA-GPA remove size too.
        align_plane: align each symmetry plane to x = 0 first (skip if already aligned).

    Returns:
        :class:`SymmetryFactoredData`.
    """
    x = _read(meshes)
    topo = symmetric_topology(sym)
    if topo.n_vertices != x.shape[1]:
        raise ShapeError(f"sym: has {topo.n_vertices} entries but meshes have {x.shape[1]}")
    if symmetrisation not in ("laplacian", "average"):
        raise ParameterError(
            f"symmetrisation: expected 'laplacian' or 'average', got {symmetrisation!r}"
        )
    if symmetrisation == "laplacian" and triangles is None:
        raise ParameterError("triangles: needed for symmetrisation='laplacian'")
    if not smoothness >= 0:
        raise ParameterError(f"smoothness: expected λ >= 0, got {smoothness}")
    if laplacian not in ("subject", "mean"):
        raise ParameterError(f"laplacian: expected 'subject' or 'mean', got {laplacian!r}")
    # The input was validated once above; the steps below skip their own validation passes.
    if align_plane:
        x = align_symmetry_plane_unchecked(x, topo)[0]
    if symmetrisation == "laplacian":
        symm = symmetrise_unchecked(x, topo, triangles, smoothness, True, laplacian)
    else:
        symm = symmetrise_average(x, topo)
    res = sa_gpa_unchecked(symm, scale, None)
    # Apply the symmetric meshes' motion to the originals too, so that x − T x_sym is the
    # asymmetry in the common frame.
    rot = rotation_x(res.theta).to(x.dtype) * res.scale[:, None, None].to(x.dtype)
    aligned = torch.baddbmm(res.translation[:, None].expand_as(x), x, rot.transpose(1, 2))
    return SymmetryFactoredData(aligned, res.aligned)


def _coordinate_weights(topo: SymmetricTopology, dtype: torch.dtype) -> torch.Tensor:
    """(3M + 2S,) weight of each reduced coordinate in the full-mesh metric: 2 pairs, 1 midline."""
    return torch.cat(
        [
            torch.full((3 * topo.n_pairs,), 2.0, dtype=dtype),
            torch.ones(2 * topo.n_self, dtype=dtype),
        ]
    )


def _uncentred_pca(
    data: torch.Tensor, n_components: int | None, rtol: float = 1e-10
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """PCA without a mean (eq. 5.32).

    (S, N, 3) displacements → basis (K, N, 3), stddev (K,), total variance; variances are the second
    moments ``λ / S``.
    """
    s = data.shape[0]
    flat = data.reshape(s, -1)
    gram = torch.zeros(s, s, dtype=torch.float64)
    block = max(1, (1 << 23) // s)
    for j in range(0, flat.shape[1], block):
        yb = flat[:, j : j + block].double()
        gram += yb @ yb.T
    evals, evecs = torch.linalg.eigh(gram)
    evals, evecs = evals.flip(0), evecs.flip(1)
    total = float(evals.clamp_min(0).sum()) / s
    if total <= 0:
        raise DegenerateInputError("meshes: every subject is exactly symmetric; no asymmetry")
    keep = max(1, int((evals > rtol * evals[0]).sum()))
    if n_components is not None:
        keep = min(keep, int(n_components))
    scaled = evecs[:, :keep] / evals[:keep].sqrt()
    comps = torch.empty(keep, flat.shape[1], dtype=data.dtype)
    for j in range(0, flat.shape[1], block):
        comps[:, j : j + block] = (scaled.T @ flat[:, j : j + block].double()).to(data.dtype)
    peak = comps.gather(1, comps.abs().argmax(1, keepdim=True))
    comps *= torch.where(peak < 0, -1.0, 1.0).to(comps.dtype)
    sd = (evals[:keep] / s).sqrt().to(data.dtype)
    return comps.reshape(keep, *data.shape[1:]), sd, total


def fit_symmetry_factored(
    data: SymmetryFactoredData,
    sym: Any,
    n_symmetric: int | None = None,
    n_asymmetric: int | None = None,
    triangles: Any = None,
    landmarks: Mapping[str, int] | None = None,
    metadata: Mapping[str, Any] | None = None,
    n_components: int | None = None,
) -> SymmetryFactoredModel:
    """The two PCAs of eq. 5.31–5.32 on prepared data → :class:`SymmetryFactoredModel`.

    ``n_components`` (a total, split by explained variance) and ``n_symmetric`` /
    ``n_asymmetric`` (a fixed split) exclude each other.
    """
    if n_components is not None and (n_symmetric is not None or n_asymmetric is not None):
        raise ParameterError(
            "n_components: give a total to allocate by variance, or n_symmetric / n_asymmetric "
            "for a fixed split, not both"
        )
    topo = symmetric_topology(sym)
    aligned, symm = data
    dtype = aligned.dtype
    x_sym = to_reduced(symm, topo)  # exact selection: the meshes are exactly symmetric
    root = _coordinate_weights(topo, dtype).sqrt()
    res = pca((x_sym * root)[..., None], n_components=n_symmetric)
    mean_sym = res.mean[:, 0] / root
    comps_sym = res.components[..., 0] / root
    resid = aligned - from_reduced(x_sym, topo)
    comps_asym, sd_asym, asym_total = _uncentred_pca(resid, n_asymmetric)
    sd_sym = res.stddev
    if n_components is not None:
        # Pool both parts' variances (mm² of the whole head) and keep the K largest.
        if isinstance(n_components, bool) or not isinstance(n_components, int) or n_components < 1:
            raise ParameterError(f"n_components: expected a positive integer, got {n_components!r}")
        total = int(sd_sym.numel() + sd_asym.numel())
        ks, ka = allocate_by_variance(sd_sym, sd_asym, min(n_components, total))
        comps_sym, sd_sym = comps_sym[:ks], sd_sym[:ks]
        comps_asym, sd_asym = comps_asym[:ka], sd_asym[:ka]
    # Σ‖x − x̄‖² = Σ‖x‖² − S‖x̄‖², accumulated in float64 without a centred copy.
    n_samples = aligned.shape[0]
    sum_sq = float(torch.linalg.vector_norm(aligned, dtype=torch.float64) ** 2)
    mean_sq = float(torch.linalg.vector_norm(aligned.sum(0, dtype=torch.float64)) ** 2)
    total = (sum_sq - mean_sq / n_samples) / (n_samples - 1)
    meta = {
        "builder": "build_symmetry_factored_model",
        "n_samples": int(aligned.shape[0]),
        "total_variance": total,
        "symmetric_variance": res.total_variance,
        "asymmetric_variance": asym_total,
        **dict(metadata or {}),
    }
    return SymmetryFactoredModel(
        mean_sym,
        comps_sym,
        sd_sym,
        comps_asym,
        sd_asym,
        sym=topo,
        triangles=triangles,
        landmarks=landmarks,
        metadata=meta,
        dtype=dtype,
    )


def build_symmetry_factored_model(
    meshes: Any,
    sym: Any,
    triangles: Any = None,
    n_symmetric: int | None = None,
    n_asymmetric: int | None = None,
    *,
    symmetrisation: str = "laplacian",
    smoothness: float = 100.0,
    laplacian: str = "mean",
    scale: bool = False,
    align_plane: bool = True,
    reference: Any = None,
    landmarks: Mapping[str, int] | None = None,
    metadata: Mapping[str, Any] | None = None,
    n_components: int | None = None,
) -> SymmetryFactoredModel:
    """Build a symmetry-factored model from subjects with symmetric topology (thesis §5.4).

    Plane alignment → symmetrisation → SA-GPA → PCA of the reduced symmetric meshes (eq. 5.31)
    → mean-free PCA of the residuals (eq. 5.32).

    Args:
        meshes: (S, N, 3) subjects in correspondence, millimetres (x towards the left).
        sym: (N,) symmetric-partner permutation (e.g. ``template.sym``) or a SymmetricTopology.
        triangles: (F, 3) triangles (needed for Laplacian symmetrisation; stored on the model).
        n_symmetric: keep at most this many symmetric modes (default all, ≤ S − 1).
        n_asymmetric: keep at most this many asymmetric modes (default all, ≤ S).
        n_components: instead of a fixed split, keep this many modes in all, allocated by
            explained variance across the two parts (the K largest pooled variances; see
            :func:`~torchcranio.models.symmetry_factored.allocate_by_variance`). Thesis §5.5.3
            compares K/2 + K/2 with PCA K; when asymmetry is a few percent of the variance that
            split spends half the budget on it.
        symmetrisation: "laplacian" or "average" (see :func:`prepare_symmetry_factored`).
        smoothness: λ of the Laplacian symmetrisation.
        laplacian: "mean" or "subject" Laplacian for the symmetrisation.
        scale: let SA-GPA remove size as well.
        align_plane: align symmetry planes to x = 0 first.
        reference: optional (N, 3) mesh whose x > 0 side becomes the "left" of the reduced
            representation (default: the first mesh of ``meshes``).
        landmarks: name → vertex index, stored on the model.
        metadata: extra provenance, stored on the model.

    Returns:
        :class:`~torchcranio.models.symmetry_factored.SymmetryFactoredModel`; its metadata holds
        ``total_variance``, ``symmetric_variance`` and ``asymmetric_variance`` (mm²).

    Example:
        >>> fm = build_symmetry_factored_model(meshes, template.sym, template.triangles, 4, 4)
        >>> fm.n_symmetric, fm.n_asymmetric
        (4, 4)
    """
    x = _read(meshes)
    if isinstance(sym, SymmetricTopology):
        topo = sym
    else:
        topo = symmetric_topology(sym, x[0] if reference is None else reference)
    data = prepare_symmetry_factored(
        x,
        topo,
        triangles,
        symmetrisation=symmetrisation,
        smoothness=smoothness,
        laplacian=laplacian,
        scale=scale,
        align_plane=align_plane,
    )
    meta = {"symmetrisation": symmetrisation, "smoothness": smoothness, "laplacian": laplacian}
    meta.update(dict(metadata or {}))
    return fit_symmetry_factored(
        data, topo, n_symmetric, n_asymmetric, triangles, landmarks, meta, n_components
    )
