"""Build a linear statistical model from vertex sets in correspondence.

Thesis §4.4: align the registered meshes by Generalised Procrustes Analysis, then apply PCA or
weighted PCA with the triangle-area mass matrix (§4.4.1, eq. 4.5-4.6), and keep the leading
components as a :class:`~torchcranio.models.linear.LinearModel`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch

from torchcranio._checks import as_tensor, check_finite, check_triangles
from torchcranio.building.pca import pca
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.geometry.laplacian import vertex_mass
from torchcranio.structures import as_mesh

if TYPE_CHECKING:
    from torchcranio.models.linear import LinearModel

__all__ = ["build_model", "vertex_mass"]


def _read_meshes(meshes: Any) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(S, N, D) vertices from an array or a sequence of meshes, and the first mesh's triangles."""
    if isinstance(meshes, Sequence) and meshes and hasattr(meshes[0], "vertices"):
        # Through the one mesh reader: a trimesh's indices are its .faces, not .triangles.
        read = [as_mesh(m, f"meshes[{i}]") for i, m in enumerate(meshes)]
        shapes = {tuple(m.vertices.shape) for m in read}
        if len(shapes) != 1:
            raise ShapeError(f"meshes: expected one topology, got vertex shapes {sorted(shapes)}")
        return torch.stack([m.vertices for m in read]), read[0].triangles
    x = as_tensor(meshes, "meshes")
    if x.dim() != 3:
        raise ShapeError(f"meshes: expected shape (S, N, D), got {tuple(x.shape)}")
    return x, None


def build_model(
    meshes: Any,
    triangles: Any = None,
    weighted: bool = False,
    align: str | None = "gpa",
    scale: bool = False,
    n_components: int | None = None,
    *,
    landmarks: Mapping[str, int] | None = None,
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> LinearModel:
    """Build a PCA (or weighted PCA) model from S vertex sets in correspondence.

    Args:
        meshes: (S, N, D) vertex sets (millimetres), or a sequence of meshes with
            ``.vertices`` (N, D) and ``.triangles``.
        triangles: (F, 3) triangles of the common topology (taken from the first mesh when
            None and meshes are given as objects).
        weighted: weight vertices by their barycentric area on the aligned mean (thesis
            eq. 4.5); needs triangles.
        align: "gpa" (Generalised Procrustes, rigid unless ``scale``) or None to use the
            vertex sets as given.
        scale: with "gpa", also remove size (similarity alignment); kept by default because
            head size carries age.
        n_components: keep at most this many components (default: all non-zero, ≤ S - 1).
        landmarks: name → vertex index, stored on the model.
        metadata: extra provenance, stored with the model.
        dtype: the model's dtype (default ``torch.get_default_dtype()``).

    Returns:
        :class:`LinearModel` with the mean, basis, standard deviations, triangles, the mass as
        ``weights`` when ``weighted``, and provenance in ``metadata`` (including the total
        variance, used by :func:`torchcranio.metrics.compactness`).

    Example:
        >>> model = build_model(torch.randn(20, 30, 3), n_components=5)
        >>> model.n_components
        5
    """
    x, mesh_tri = _read_meshes(meshes)
    if x.shape[0] < 2:
        raise ShapeError(f"meshes: expected at least 2 vertex sets, got {x.shape[0]}")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    check_finite(x, "meshes")
    tri_src = triangles if triangles is not None else mesh_tri
    tri = None if tri_src is None else check_triangles(tri_src, x.shape[1], "triangles")
    if weighted and (tri is None or x.shape[2] != 3):
        raise ParameterError("weighted: the triangle-area mass needs triangles of 3D meshes")

    if align == "gpa":
        mass = None
        if weighted:
            mass = vertex_mass(x.mean(0), tri)
        aligned = generalized_procrustes(x, scale=scale, weights=mass).aligned
    elif align is None:
        aligned = x
    else:
        raise ParameterError(f"align: expected 'gpa' or None, got {align!r}")

    mass = vertex_mass(aligned.mean(0), tri) if weighted else None
    try:
        res = pca(aligned, weights=mass, n_components=n_components)
    except DegenerateInputError as exc:  # pca names its argument "data"; ours is "meshes"
        raise DegenerateInputError(str(exc).replace("data:", "meshes:", 1)) from exc
    meta = {
        "builder": "torchcranio.build_model",
        "n_samples": res.n_samples,
        "total_variance": res.total_variance,
        "weighted": bool(weighted),
        "align": align,
        "scale": bool(scale),
    }
    meta.update(dict(metadata or {}))
    # The model layer sits above building in the pipeline: import it only when a model is made.
    from torchcranio.models.linear import LinearModel

    return LinearModel(
        res.mean,
        res.components,
        res.stddev,
        triangles=tri,
        landmarks=landmarks,
        weights=None if mass is None else mass / mass.mean(),
        metadata=meta,
        dtype=dtype,
    )
