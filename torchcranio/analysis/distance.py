"""Distances from a population norm that mean what they say (thesis §4.8.2).

A shape's coefficients ``b`` in units of standard deviations are its per-component z-scores.
Their norm over the first k components, the Mahalanobis distance ``D``, follows a χ distribution
with k degrees of freedom for members of the population, so a typical control sits near ``√k``
SDs from the mean, not near 0. :func:`mahalanobis` therefore reports ``D`` with the number of
components it was taken over, its percentile in the χ_k distribution and the upper-tail p-value.
The default, the first two components, is the thesis' clinical use (Figs 4.30–4.31: patients in
the PC1–PC2 plane against the population's 2-SD ellipse).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_shape
from torchcranio.errors import ModelError, ParameterError, ShapeError
from torchcranio.geometry.procrustes import procrustes_align
from torchcranio.models.chi import chi_cdf, chi_sf

__all__ = [
    "DEFAULT_COMPONENTS",
    "MahalanobisResult",
    "as_linear_model",
    "align_to_model",
    "coefficients",
    "mahalanobis",
    "chi_percentile",
]

# Thesis §4.8.2: outcome assessment in the plane of the first two principal components.
DEFAULT_COMPONENTS = 2


@dataclass
class MahalanobisResult:
    """Mahalanobis distances of shapes from a model's mean, with what they mean.

    Attributes:
        distance: (B,) or () distance ``‖b_{1..k}‖`` in standard deviations.
        percentile: (B,) or () percentile 0–100 of the distance in the χ_k distribution (the
            fraction of the population that lies closer to the mean).
        p_value: (B,) or () upper-tail probability ``P(χ_k ≥ D)``.
        z: (B, k) or (k,) per-component z-scores (the coefficients in SD units).
        n_components: k, the number of components the distance is taken over.
    """

    distance: torch.Tensor
    percentile: torch.Tensor
    p_value: torch.Tensor
    z: torch.Tensor
    n_components: int

    def describe(self, index: int | None = None) -> str:
        """One line of text per shape: D with its component count, percentile, p and z."""
        if self.distance.dim() == 0:
            return self._line(self.distance, self.percentile, self.p_value, self.z)
        rows = range(self.distance.shape[0]) if index is None else [int(index)]
        return "\n".join(
            self._line(self.distance[i], self.percentile[i], self.p_value[i], self.z[i])
            for i in rows
        )

    def _line(self, d: torch.Tensor, pct: torch.Tensor, p: torch.Tensor, z: torch.Tensor) -> str:
        zs = ", ".join(f"{float(v):+.2f}" for v in z[:6]) + (", …" if z.numel() > 6 else "")
        return (
            f"D = {float(d):.2f} SD over the first {self.n_components} component"
            f"{'s' if self.n_components != 1 else ''} (percentile {float(pct):.1f}, "
            f"p = {float(p):.3g}); z = [{zs}]"
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable values (lists for batched results)."""
        return {
            "n_components": self.n_components,
            "distance_sd": self.distance.tolist(),
            "percentile": self.percentile.tolist(),
            "p_value": self.p_value.tolist(),
            "z": self.z.tolist(),
        }


def chi_percentile(distance: Any, n_components: int) -> torch.Tensor:
    """Percentile 0–100 of Mahalanobis distances (any shape) in the χ_k distribution.

    Args:
        distance: Mahalanobis distances in standard deviations, of any shape: a scalar,
            (B,) or (B, T).
        n_components: k, the number of components the distances were measured over.

    Returns:
        Percentiles 0–100, the shape of ``distance``.

    Example:
        >>> round(float(chi_percentile(torch.tensor(2.4477), 2)), 1)  # the 2-D 95 % ellipse
        95.0
    """
    d = as_tensor(distance, "distance")
    k = _check_k(n_components, None)
    if bool((d < 0).any()):
        raise ParameterError("distance: expected non-negative distances")
    return 100.0 * chi_cdf(d, k)


def _check_k(n_components: Any, k_max: int | None) -> int:
    if isinstance(n_components, bool) or not isinstance(n_components, int) or n_components < 1:
        raise ParameterError(f"n_components: expected a positive integer, got {n_components!r}")
    if k_max is not None and n_components > k_max:
        raise ParameterError(
            f"n_components: {k_max} components are available, asked for {n_components}"
        )
    return int(n_components)


def as_linear_model(model: Any) -> Any:
    """A LinearModel view of ``model`` (itself, or ``model.as_linear()`` for a factored model)."""
    from torchcranio.models.linear import LinearModel

    if isinstance(model, LinearModel):
        return model
    if hasattr(model, "as_linear"):
        return model.as_linear()
    raise ModelError(
        f"model: expected a LinearModel (or a model with .as_linear()), got {type(model).__name__}"
    )


def align_to_model(model: Any, vertices: Any) -> torch.Tensor:
    """Vertex sets moved onto the model's mean by their best rigid motion (thesis §4.4).

    The motion is a similarity when the model was built with ``scale=True`` (size removed, as
    its training shapes were); the fit uses the model's per-vertex mass when it has one.

    Args:
        model: a LinearModel.
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres, in correspondence with the model.

    Returns:
        The aligned vertices, same shape, the model's dtype.
    """
    lin = as_linear_model(model)
    x = as_tensor(vertices, "vertices")
    check_shape(x, "vertices", ["B?", "N", "D"], dims={"N": lin.n_vertices, "D": lin.dim})
    x = x.to(dtype=lin.dtype, device=lin.device)
    scale = bool(lin.metadata.get("scale", False))
    w = None if lin.weights is None else lin.weights.detach()
    mean = lin.mean.detach()
    target = mean if x.dim() == 2 else mean.expand_as(x)
    return procrustes_align(x, target, scale=scale, weights=w)


def _is_vertices(x: torch.Tensor, lin: Any) -> bool:
    return x.dim() == 3 or (x.dim() == 2 and tuple(x.shape) == (lin.n_vertices, lin.dim))


def coefficients(model: Any, shapes: Any, align: bool = True) -> tuple[torch.Tensor, bool]:
    """(B, K) coefficients in SD units of vertex sets or coefficients, and whether batched.

    Vertex sets (B, N, 3) / (N, 3) are aligned to the model mean (:func:`align_to_model`, when
    ``align``) and projected by least squares onto all of the model's components; coefficient
    arrays (B, k) / (k,) pass through.
    """
    lin = as_linear_model(model)
    x = as_tensor(shapes, "shapes")
    if _is_vertices(x, lin):
        batched = x.dim() == 3
        pts = align_to_model(lin, x) if align else x.to(lin.dtype)
        return lin.project(pts if batched else pts[None]), batched
    if x.dim() not in (1, 2):
        raise ShapeError(
            f"shapes: expected vertex sets (B, {lin.n_vertices}, {lin.dim}) or coefficients "
            f"(B, k), got {tuple(x.shape)}"
        )
    batched = x.dim() == 2
    c = (x if batched else x[None]).to(lin.dtype)
    if c.shape[-1] > lin.n_components:
        raise ShapeError(
            f"shapes: {c.shape[-1]} coefficients given, the model has {lin.n_components}"
        )
    return c, batched


def mahalanobis(
    model: Any,
    shapes: Any,
    n_components: int = DEFAULT_COMPONENTS,
    *,
    align: bool = True,
) -> MahalanobisResult:
    """Mahalanobis distance of shapes from a model's mean, with its χ percentile and z-scores.

    Thesis §4.8.2: a shape's distance from the population norm is the norm of its coefficients
    (SD units) over the leading components; under the model it is χ distributed with that many
    degrees of freedom, which gives the percentile and the p-value.

    Args:
        model: a :class:`~torchcranio.LinearModel` (or a SymmetryFactoredModel, read through
            ``as_linear()``).
        shapes: vertex sets (B, N, 3) / (N, 3) in millimetres, in correspondence with the model
            (aligned to its mean here, then projected onto all components), or coefficients
            (B, k) / (k,) in SD units.
        n_components: k, the leading components the distance is taken over (default 2, the
            thesis' PC1–PC2 plane). Always reported with the result.
        align: align vertex sets to the model mean first (rigid; similarity for a model built
            with ``scale=True``).

    Returns:
        :class:`MahalanobisResult` (unbatched in → scalar distance, (k,) z).

    Example:
        >>> r = mahalanobis(model, scans)          # doctest: +SKIP
        >>> print(r.describe())                    # doctest: +SKIP
        D = 3.21 SD over the first 2 components (percentile 99.4, p = 0.00579); z = [...]
    """
    lin = as_linear_model(model)
    c, batched = coefficients(lin, shapes, align=align)
    k = _check_k(n_components, c.shape[-1])
    z = c[:, :k].detach()
    d = z.norm(dim=-1)
    pct = 100.0 * chi_cdf(d, k)
    p = chi_sf(d, k)
    if not batched:
        return MahalanobisResult(d[0], pct[0], p[0], z[0], k)
    return MahalanobisResult(d, pct, p, z, k)
