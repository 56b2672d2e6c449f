"""Linear statistical models (PCA morphable models) as PyTorch layers.

A :class:`LinearModel` is a Gaussian over vertex sets of one fixed topology,

    x = mean + Σ_j b_j · stddev_j · component_j,      b ~ N(0, I),

with coefficients ``b`` in units of standard deviations. The components are orthonormal in the
metric of the optional per-vertex mass ``weights`` (weighted PCA, thesis §4.4.1, eq. 4.5-4.6):
``Σ_v w_v <c_i[v], c_j[v]> = δ_ij``. Without weights the metric is the plain Euclidean one.

Decoding is one fused matrix product over the flattened basis, so a batch of a thousand heads
costs about what a bare ``torch.matmul`` of the same shapes costs. The same function,
:func:`decode`, runs under ONNX export, so the exported graph computes exactly this arithmetic.
:class:`~torchcranio.models.shape_texture.ShapeTextureModel` pairs a shape model with a
per-vertex colour model on one topology; the basis arithmetic is in :mod:`torchcranio.models.basis`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

from torchcranio._checks import (
    as_tensor,
    check_dtype,
    check_finite,
    check_indices,
    check_landmark_indices,
    check_mapping,
    check_points,
    check_shape,
    check_triangles,
)
from torchcranio.errors import ModelError, ParameterError, ShapeError
from torchcranio.models.basis import (
    _tracing,
    decode,
    orthonormalise,
    orthonormality_error,
    project_onto_basis,
)
from torchcranio.models.flexibility import FlexibilityModes, flexibility_modes

__all__ = [
    "LinearModel",
    "FlexibilityModes",
    "decode",
    "orthonormality_error",
    "orthonormalise",
]


class LinearModel(nn.Module):
    """A linear (PCA) statistical model of vertex sets on one topology, as a layer.

    Args:
        mean: (N, D) mean vertex set (D = 3 for shapes and colours, 2 for profiles).
        components: (K, N, D) basis, orthonormal in the metric of ``weights``.
        stddev: (K,) standard deviations (square roots of the PCA variances), ≥ 0.
        triangles: (F, 3) 0-based vertex indices, counter-clockwise, or None.
        landmarks: name → vertex index.
        weights: (N,) positive per-vertex mass of the weighted-PCA metric, or None (Euclidean).
        metadata: JSON-serialisable provenance (saved with the model).
        sym: (N,) symmetric-partner permutation of the topology, or None.
        dtype: floating dtype of the parameters; default ``torch.get_default_dtype()``
            (float32).

    ``mean``, ``components`` and ``stddev`` are ``nn.Parameter`` with ``requires_grad=False``;
    ``model.requires_grad_(True)`` makes the model trainable. Coefficients are in units of
    standard deviations.

    Example:
        >>> model = LinearModel(torch.zeros(4, 3), torch.eye(12)[:2].reshape(2, 4, 3),
        ...                     torch.tensor([2.0, 1.0]))
        >>> model(torch.tensor([[1.0, 0.0]]))[0, 0]
        tensor([2., 0., 0.])
    """

    def __init__(
        self,
        mean: Any,
        components: Any,
        stddev: Any,
        triangles: Any = None,
        landmarks: Mapping[str, int] | None = None,
        weights: Any = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        sym: Any = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        dtype = dtype or torch.get_default_dtype()
        if not dtype.is_floating_point:
            raise ParameterError(f"dtype: expected a floating dtype, got {dtype}")
        mean_t = as_tensor(mean, "mean").detach().to(dtype)
        comps_t = as_tensor(components, "components").detach().to(dtype)
        sd_t = as_tensor(stddev, "stddev").detach().to(dtype)
        if mean_t.dim() != 2 or mean_t.shape[0] < 1 or mean_t.shape[1] < 1:
            raise ShapeError(f"mean: expected shape (N, D), got {tuple(mean_t.shape)}")
        n, d = mean_t.shape
        if comps_t.dim() == 2 and comps_t.shape[1] == n * d:
            comps_t = comps_t.reshape(-1, n, d)  # accept a (K, N·D) flat basis
        if comps_t.dim() != 3 or comps_t.shape[1:] != (n, d) or comps_t.shape[0] < 1:
            raise ModelError(
                f"components: expected shape (K, {n}, {d}) with K ≥ 1 to match mean {(n, d)}, "
                f"got {tuple(comps_t.shape)}"
            )
        k = comps_t.shape[0]
        if sd_t.shape != (k,):
            raise ModelError(
                f"stddev: expected shape ({k},) to match components, got {tuple(sd_t.shape)}"
            )
        for t, name in ((mean_t, "mean"), (comps_t, "components"), (sd_t, "stddev")):
            check_finite(t, name)
        if bool((sd_t < 0).any()):
            raise ModelError(f"stddev: expected values ≥ 0, got minimum {float(sd_t.min()):.3g}")

        self.mean = nn.Parameter(mean_t.contiguous(), requires_grad=False)
        self.components = nn.Parameter(comps_t.contiguous(), requires_grad=False)
        self.stddev = nn.Parameter(sd_t.contiguous(), requires_grad=False)

        tri = None
        if triangles is not None:
            tri = check_triangles(triangles, n, "triangles", error=ModelError).contiguous()
        self.register_buffer("triangles", tri)

        w = None
        if weights is not None:
            w = as_tensor(weights, "weights").detach().to(dtype)
            if w.shape != (n,):
                raise ModelError(f"weights: expected shape ({n},), got {tuple(w.shape)}")
            check_finite(w, "weights")
            if bool((w <= 0).any()):
                raise ModelError("weights: expected positive per-vertex masses")
        self.register_buffer("weights", w)

        s = None
        if sym is not None:
            s = check_indices(sym, n, "sym")
            if s.shape != (n,) or not bool((s[s] == torch.arange(n, device=s.device)).all()):
                raise ModelError("sym: expected an (N,) involution with sym[sym[i]] == i")
        self.register_buffer("sym", s)

        self.landmarks: dict[str, int] = check_landmark_indices(landmarks, n, error=ModelError)
        self.metadata: dict[str, Any] = check_mapping(metadata, "metadata", ModelError)

    # -- sizes ---------------------------------------------------------------------------------
    @property
    def n_components(self) -> int:
        """Number of components K."""
        return int(self.components.shape[0])

    @property
    def n_vertices(self) -> int:
        """Number of vertices N."""
        return int(self.mean.shape[0])

    @property
    def dim(self) -> int:
        """Dimension D of each vertex (3 for shapes)."""
        return int(self.mean.shape[1])

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the parameters."""
        return self.mean.dtype

    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        return self.mean.device

    @property
    def variance(self) -> torch.Tensor:
        """(K,) PCA variances, ``stddev ** 2``."""
        return self.stddev.detach() ** 2

    def extra_repr(self) -> str:
        """Return the sizes for the module's printout."""
        w = ", weighted" if self.weights is not None else ""
        return f"n_vertices={self.n_vertices}, dim={self.dim}, n_components={self.n_components}{w}"

    def onnx_inputs(self) -> dict[str, int]:
        """Names and widths of the (B, k) inputs of :meth:`forward`, for ONNX export."""
        return {"coeffs": self.n_components}

    # -- checks --------------------------------------------------------------------------------
    def _check_coeffs(self, coeffs: Any, name: str = "coeffs") -> tuple[torch.Tensor, bool]:
        c = as_tensor(coeffs, name)
        check_shape(c, name, ["B?", "k"])
        if c.shape[-1] == 0:  # no coefficient given: all are zero, the mean shape
            c = c.new_zeros((*c.shape[:-1], 1))
        if c.shape[-1] > self.n_components:
            raise ShapeError(
                f"{name}: {c.shape[-1]} coefficients given but the model has only "
                f"{self.n_components} components"
            )
        c = c.to(dtype=self.dtype, device=self.device)
        if not _tracing():
            check_finite(c, name)
        batched = c.dim() == 2
        return (c if batched else c.unsqueeze(0)), batched

    def _check_vertex_ids(self, vertex_ids: Any, name: str = "vertex_ids") -> torch.Tensor:
        ids = check_indices(vertex_ids, self.n_vertices, name).to(self.device)
        if ids.numel() == 0:
            raise ShapeError(f"{name}: expected at least one vertex index")
        return ids

    def _check_part(
        self, points: Any, vertex_ids: Any, name: str = "points"
    ) -> tuple[torch.Tensor, torch.Tensor | None, bool]:
        """Points (B, n, D) on ``vertex_ids`` (or (B, N, D) full, subset taken here)."""
        pts, batched = check_points(points, name, dims=(self.dim,), dtype=self.dtype)
        pts = pts.to(self.device)
        ids = None if vertex_ids is None else self._check_vertex_ids(vertex_ids)
        n_expected = self.n_vertices if ids is None else int(ids.numel())
        if pts.shape[1] != n_expected:
            if ids is not None and pts.shape[1] == self.n_vertices:
                pts = pts[:, ids]
            else:
                raise ShapeError(
                    f"{name}: expected {n_expected} points (one per "
                    f"{'vertex' if ids is None else 'vertex id'}), got shape {tuple(pts.shape)}"
                )
        return pts, ids, batched

    # -- decoding ------------------------------------------------------------------------------
    def forward(self, coeffs: torch.Tensor) -> torch.Tensor:
        """Vertex sets for coefficients in standard deviations.

        Args:
            coeffs: (B, k) or (k,) with k ≤ K; missing trailing coefficients are zero.

        Returns:
            (B, N, D) vertex sets, or (N, D) for unbatched input.
        """
        c, batched = self._check_coeffs(coeffs)
        if _tracing() or (
            torch.is_grad_enabled() and (self.mean.requires_grad or self.components.requires_grad)
        ):
            # Training and export: the plain differentiable GEMM-with-bias.
            out = decode(c, self.mean, self.components, self.stddev)
        else:
            # Frozen basis: the mean rides in the GEMM as one more basis row, which saves the
            # separate pass that writes the bias into the (B, N·D) output (same arithmetic).
            k = c.shape[-1]
            scaled = torch.cat([c * self.stddev[:k], c.new_ones(c.shape[0], 1)], dim=1)
            out = (scaled @ self._packed_basis(k)).reshape(-1, self.n_vertices, self.dim)
        return out if batched else out[0]

    def _packed_basis(self, k: int) -> torch.Tensor:
        """(k + 1, N·D) cached ``[components[:k]; mean]``, rebuilt when a parameter changes."""
        mean, comps = self.mean, self.components
        key = (
            k,
            mean.dtype,
            mean.device,
            mean.data_ptr(),
            comps.data_ptr(),
            mean._version,
            comps._version,
        )
        if getattr(self, "_pack_key", None) != key:
            flat = comps.detach()[:k].reshape(k, -1)
            self._pack = torch.cat([flat, mean.detach().reshape(1, -1)])
            self._pack_key = key
        return self._pack

    def sample(
        self,
        n: int,
        generator: torch.Generator | None = None,
        n_components: int | None = None,
    ) -> torch.Tensor:
        """(n, N, D) random vertex sets drawn from the model (first ``n_components`` modes)."""
        if int(n) < 1:
            raise ParameterError(f"n: expected a positive number of samples, got {n}")
        k = self.n_components if n_components is None else int(n_components)
        if not 1 <= k <= self.n_components:
            raise ParameterError(f"n_components: expected 1..{self.n_components}, got {k}")
        gen_device = generator.device if generator is not None else self.device
        b = torch.randn(int(n), k, generator=generator, dtype=self.dtype, device=gen_device)
        return self(b.to(self.device))

    # -- densities -----------------------------------------------------------------------------
    def log_prob(self, coeffs: torch.Tensor) -> torch.Tensor:
        """Standard-normal log density of coefficients (B, k) in SD units → (B,) (or scalar)."""
        c, batched = self._check_coeffs(coeffs)
        lp = -0.5 * (c**2).sum(-1) - 0.5 * c.shape[-1] * math.log(2 * math.pi)
        return lp if batched else lp[0]

    def _leading_coeffs(
        self, coeffs_or_points: torch.Tensor, n_components: int | None
    ) -> tuple[torch.Tensor, bool]:
        """(B, k) leading coefficients of coefficients or vertex sets, and whether batched."""
        x = as_tensor(coeffs_or_points, "coeffs_or_points")
        if x.dim() == 3 or (x.dim() == 2 and tuple(x.shape) == (self.n_vertices, self.dim)):
            batched = x.dim() == 3
            c = self.project(x if batched else x[None])
        else:
            c, batched = self._check_coeffs(x, "coeffs_or_points")
        if n_components is not None:
            k = int(n_components)
            if not 1 <= k <= c.shape[-1]:
                raise ParameterError(f"n_components: expected 1..{c.shape[-1]}, got {n_components}")
            c = c[..., :k]
        return c, batched

    def mahalanobis(
        self, coeffs_or_points: torch.Tensor, n_components: int | None = None
    ) -> torch.Tensor:
        """Distance from the mean in standard deviations, (B,) (or a scalar when unbatched).

        Accepts coefficients (B, k) / (k,), or vertex sets (B, N, D) / (N, D), which are first
        projected onto the model (least squares, :meth:`project`). ``n_components`` limits the
        distance to the first k coefficients (default: all given). Over k components a typical
        member of the population sits near √k SDs (a χ_k distribution): read the distance with
        :meth:`mahalanobis_percentile`, or use :func:`torchcranio.analysis.mahalanobis`.
        """
        c, batched = self._leading_coeffs(coeffs_or_points, n_components)
        d = c.norm(dim=-1)
        return d if batched else d[0]

    def mahalanobis_percentile(
        self, coeffs_or_points: torch.Tensor, n_components: int | None = None
    ) -> torch.Tensor:
        """Percentile (0–100) of :meth:`mahalanobis` in the χ distribution of the population.

        With ``b ~ N(0, I_k)`` the distance over k components is χ_k distributed; the result is
        ``100 · P(χ_k ≤ D)``: 50 for a median member, 95 for a shape farther out than 95 % of the
        population. Same inputs as :meth:`mahalanobis`; (B,) or a scalar.
        """
        from torchcranio.models.chi import chi_cdf

        c, batched = self._leading_coeffs(coeffs_or_points, n_components)
        p = 100.0 * chi_cdf(c.norm(dim=-1), c.shape[-1])
        return p if batched else p[0]

    # -- projection and reconstruction ---------------------------------------------------------
    def project(
        self,
        points: torch.Tensor,
        weights: torch.Tensor | None = None,
        vertex_ids: torch.Tensor | None = None,
        prior: float = 0.0,
    ) -> torch.Tensor:
        """Coefficients (SD units) that best explain vertex sets: least squares or MAP.

        Minimises ``Σ_v m_v w_v ||x_v - model(b)_v||² + prior · ||b||²`` over the observed
        vertices, where ``m`` is the model's mass (``self.weights``, thesis eq. 4.7) and ``w`` the
        optional per-point ``weights``. ``prior > 0`` is the MAP estimate under the model's
        Gaussian prior with observation-noise variance ``prior`` (data units squared).

        Args:
            points: (B, n, D) or (n, D), the vertices ``vertex_ids`` (all N when None); a full
                (B, N, D) set is also accepted with ``vertex_ids``, which then selects from it.
            weights: (n,) or (B, n) non-negative per-point confidences, or None.
            vertex_ids: (n,) observed vertex indices, or None for all vertices.
            prior: ridge weight ≥ 0 (the noise variance); 0 gives plain least squares
                (minimum-norm when the observed part does not determine all coefficients).

        Returns:
            (B, K) coefficients, or (K,) for unbatched input.
        """
        pts, ids, batched = self._check_part(points, vertex_ids)
        prior = float(prior)
        if not math.isfinite(prior) or prior < 0:
            raise ParameterError(f"prior: expected a finite value ≥ 0, got {prior}")
        b_size, n_obs = pts.shape[0], pts.shape[1]
        w = None
        if weights is not None:
            w = as_tensor(weights, "weights").to(dtype=self.dtype, device=self.device)
            if ids is not None and w.dim() in (1, 2) and w.shape[-1] == self.n_vertices != n_obs:
                w = w[..., ids]  # full-size weights: select the observed vertices
            check_shape(w, "weights", ["B?", "n"], dims={"B": b_size, "n": n_obs})
            check_finite(w, "weights")
            if bool((w < 0).any()):
                raise ParameterError("weights: expected non-negative per-point weights")
        mass = self.weights if ids is None or self.weights is None else self.weights[ids]
        if mass is not None:
            w = mass if w is None else w * mass

        mean = self.mean if ids is None else self.mean[ids]
        comps = self.components if ids is None else self.components[:, ids]
        coeffs = project_onto_basis(pts - mean, comps, self.stddev, w, prior)
        coeffs = coeffs.to(self.dtype)
        return coeffs if batched else coeffs[0]

    def reconstruct_partial(
        self,
        points: torch.Tensor,
        vertex_ids: torch.Tensor,
        noise: float = 0.0,
        weights: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The most likely whole vertex set given a part: the Gaussian-conditioning posterior mean.

        Thesis §4.4.2 (incomplete data reconstruction). With observations ``y = x[vertex_ids] + ε``,
        ``ε ~ N(0, noise / m_v)`` per coordinate, the posterior mean of the coefficients is
        ``(Φ_aᵀ W Φ_a + noise I)⁻¹ Φ_aᵀ W (y - mean_a)``; the result decodes it over all vertices.

        Args:
            points: (B, n, D) or (n, D) observed positions of ``vertex_ids``.
            vertex_ids: (n,) observed vertex indices.
            noise: observation-noise variance ≥ 0 (data units squared, e.g. mm²); 0 gives the
                noise-free limit (least squares, minimum-norm when underdetermined).
            weights: optional (n,) or (B, n) per-point confidences.

        Returns:
            (B, N, D) full vertex sets (or (N, D) for unbatched input).
        """
        if vertex_ids is None:
            raise ParameterError("vertex_ids: reconstruct_partial needs the observed vertex ids")
        coeffs = self.project(points, weights=weights, vertex_ids=vertex_ids, prior=noise)
        return self(coeffs)

    def flexibility_modes(self, vertex_ids: torch.Tensor, k: int = 5) -> FlexibilityModes:
        """Modes of variation of the rest of the shape while the part ``vertex_ids`` moves least.

        Thesis §4.4.2, eq. 4.10-4.11: maximise the displacement of the free part ``a`` subject to
        a fixed displacement of the given part ``b``, which is the generalised eigenproblem
        ``Ψ_aᵀ M_a Ψ_a p = μ Ψ_bᵀ M_b Ψ_b p``. Solved as ``Ψ_aᵀ M_a Ψ_a p = ν G p`` with
        ``G = Ψᵀ M Ψ`` (the identity for an orthonormal basis) and ``μ = ν / (1 - ν)``, which
        stays well posed when the part alone does not determine all coefficients.

        Args:
            vertex_ids: (n,) vertices of the part that should stay (nearly) fixed.
            k: number of modes, 1 ≤ k ≤ K.

        Returns:
            :class:`FlexibilityModes` ``(modes (k, N, D), magnitudes (k,))``, each mode scaled to
            one standard deviation of the model along it.
        """
        ids = self._check_vertex_ids(vertex_ids)
        k = int(k)
        if not 1 <= k <= self.n_components:
            raise ParameterError(f"k: expected 1..{self.n_components}, got {k}")
        fixed = torch.zeros(self.n_vertices, dtype=torch.bool, device=self.device)
        fixed[ids] = True
        if bool(fixed.all()):
            raise ParameterError("vertex_ids: the fixed part covers every vertex; nothing is free")
        return flexibility_modes(self.components, self.stddev, fixed, k, self.weights)

    # -- derived models ------------------------------------------------------------------------
    def _derived(self, **overrides: Any) -> LinearModel:
        kw: dict[str, Any] = {
            "mean": self.mean.detach().clone(),
            "components": self.components.detach().clone(),
            "stddev": self.stddev.detach().clone(),
            "triangles": None if self.triangles is None else self.triangles.clone(),
            "landmarks": dict(self.landmarks),
            "weights": None if self.weights is None else self.weights.detach().clone(),
            "metadata": dict(self.metadata),
            "sym": None if self.sym is None else self.sym.clone(),
            "dtype": self.dtype,
        }
        kw.update(overrides)
        return LinearModel(**kw).to(self.device)

    def truncate(self, k: int) -> LinearModel:
        """A new model with the first ``k`` components (1 ≤ k ≤ K)."""
        k = int(k)
        if not 1 <= k <= self.n_components:
            raise ParameterError(f"k: expected 1..{self.n_components}, got {k}")
        return self._derived(
            components=self.components.detach()[:k].clone(),
            stddev=self.stddev.detach()[:k].clone(),
        )

    def subset(self, vertex_ids: torch.Tensor) -> LinearModel:
        """The marginal model of a region (e.g. the cranium) as a new LinearModel.

        The marginal of a Gaussian is Gaussian with the rows of the basis restricted to the
        region; those rows are no longer orthonormal, so the covariance is re-diagonalised
        (:func:`orthonormalise`) in the region's mass metric. Triangles with all three vertices
        in the region, landmarks on it and the symmetry map (when the region is closed under
        it) are carried over with the new vertex numbering.
        """
        ids = self._check_vertex_ids(vertex_ids)
        if ids.unique().numel() != ids.numel():
            raise ParameterError("vertex_ids: expected distinct vertex indices")
        n = self.n_vertices
        new_index = torch.full((n,), -1, dtype=torch.long, device=self.device)
        new_index[ids] = torch.arange(ids.numel(), device=self.device)
        weights = None if self.weights is None else self.weights.detach()[ids]
        comps, sd = orthonormalise(self.components.detach()[:, ids], self.stddev.detach(), weights)
        tri = None
        if self.triangles is not None:
            mapped = new_index[self.triangles]
            tri = mapped[(mapped >= 0).all(1)]
        sym = None
        if self.sym is not None:
            mapped_sym = new_index[self.sym[ids]]
            sym = mapped_sym if bool((mapped_sym >= 0).all()) else None
        landmarks = {
            name: int(new_index[i]) for name, i in self.landmarks.items() if int(new_index[i]) >= 0
        }
        return self._derived(
            mean=self.mean.detach()[ids].clone(),
            components=comps,
            stddev=sd,
            triangles=tri,
            landmarks=landmarks,
            weights=weights,
            sym=sym,
        )

    def landmark_indices(self, names: list[str] | None = None) -> torch.Tensor:
        """(L,) vertex indices of the named landmarks (all, in insertion order, when None)."""
        names = list(self.landmarks) if names is None else list(names)
        missing = [nm for nm in names if nm not in self.landmarks]
        if missing:
            raise ParameterError(f"names: landmarks {missing} are not defined on this model")
        return torch.tensor(
            [self.landmarks[nm] for nm in names], dtype=torch.long, device=self.device
        )

    # -- native file format (torchcranio.io.model_files) ---------------------------------------
    def _basis_tensors(self) -> dict[str, torch.Tensor]:
        """The mean, components and stddev, detached, under their native-file names."""
        return {
            "mean": self.mean.detach(),
            "components": self.components.detach(),
            "stddev": self.stddev.detach(),
        }

    @staticmethod
    def _require_basis(tensors: Mapping[str, torch.Tensor]) -> None:
        """Raise ModelError unless a native file's tensors hold the mean, components, stddev.

        The values must be floating (and the triangles / symmetry map integer).
        """
        for name in ("mean", "components", "stddev"):
            if name not in tensors:
                raise ModelError(f"missing tensor {name!r}")
        for name in ("mean", "components", "stddev", "weights"):
            if name in tensors:
                check_dtype(tensors[name], f"tensor {name!r}", "float", ModelError)
        for name in ("triangles", "sym"):
            if name in tensors:
                check_dtype(tensors[name], f"tensor {name!r}", "int", ModelError)

    def to_native(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Tensors and JSON metadata for the native ``.safetensors`` format."""
        tensors = self._basis_tensors()
        for name in ("triangles", "weights", "sym"):
            value = getattr(self, name)
            if value is not None:
                tensors[name] = value.detach()
        meta = {"landmarks": dict(self.landmarks), "metadata": self.metadata}
        return tensors, meta

    @classmethod
    def from_native(
        cls, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, Any]
    ) -> LinearModel:
        """Inverse of :meth:`to_native`; keeps the stored floating dtype."""
        cls._require_basis(tensors)
        metadata = check_mapping(metadata, "metadata", ModelError)
        return cls(
            tensors["mean"],
            tensors["components"],
            tensors["stddev"],
            triangles=tensors.get("triangles"),
            landmarks=metadata.get("landmarks") or {},
            weights=tensors.get("weights"),
            metadata=metadata.get("metadata") or {},
            sym=tensors.get("sym"),
            dtype=tensors["mean"].dtype,
        )


def __getattr__(name: str) -> Any:
    """Forward ``ShapeTextureModel``, which moved to :mod:`torchcranio.models.shape_texture`."""
    if name == "ShapeTextureModel":
        from torchcranio.models.shape_texture import ShapeTextureModel

        return ShapeTextureModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
