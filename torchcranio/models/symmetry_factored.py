"""The symmetry-factored linear model as a layer (thesis §5.4.5, eq. 5.31–5.36, §5.5.5).

    x = T (x̄_sym + P_sym b_sym) + P_asym b_asym                          (eq. 5.33)

The symmetric part models only the left vertices and the y, z of the midline vertices
(``x_sym``, length 3M + 2S); T (eq. 5.1) mirrors it into a whole, exactly symmetric head. The
asymmetric part is a mean-free PCA of the displacements ``x − T x_sym`` (eq. 5.32). Both
coefficient vectors are in units of standard deviations, as in :class:`LinearModel`.

T is applied as one gather from ``[x_sym, 0]`` with a per-coordinate sign (+1 left, −1 for the x of
right vertices, 0 for the x of midline vertices), which autograd and ONNX export handle directly.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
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
from torchcranio.models.basis import solve_coefficients
from torchcranio.models.linear import LinearModel
from torchcranio.symmetry.topology import SymmetricTopology, check_symmetry, symmetric_topology

__all__ = ["SymmetryFactoredModel", "allocate_by_variance"]


def allocate_by_variance(
    stddev_sym: torch.Tensor, stddev_asym: torch.Tensor, n_components: int
) -> tuple[int, int]:
    """Split a budget of K components between the two parts by explained variance.

    Both parts' variances are in mm² of the whole head (see
    :func:`~torchcranio.building.symmetry_factored.build_symmetry_factored_model`), so the K
    largest of them, pooled, are the K modes that explain the most variance; the split is how
    many of those are symmetric. With 2 % of the variance asymmetric, a budget of 10 typically
    goes 9 + 1, not the 5 + 5 of a fixed half-and-half split.

    Args:
        stddev_sym: (ks,) symmetric standard deviations, largest first.
        stddev_asym: (ka,) asymmetric standard deviations, largest first.
        n_components: K, 1 ≤ K ≤ ks + ka.

    Returns:
        ``(n_symmetric, n_asymmetric)`` summing to K.
    """
    ks, ka = int(stddev_sym.numel()), int(stddev_asym.numel())
    k = int(n_components)
    if not 1 <= k <= ks + ka:
        raise ParameterError(f"n_components: expected 1..{ks + ka}, got {n_components}")
    var = torch.cat([stddev_sym.detach().double(), stddev_asym.detach().double()]) ** 2
    top = torch.argsort(var, descending=True, stable=True)[:k]
    n_sym = int((top < ks).sum())
    return n_sym, k - n_sym


def _t_gather(topo: SymmetricTopology) -> tuple[torch.Tensor, torch.Tensor]:
    """Index (N·3,) into ``[x_sym, 0]`` and sign (N·3,) such that ``T x = sign * ext[index]``."""
    n, m, s = topo.n_vertices, topo.n_pairs, topo.n_self
    zero = 3 * m + 2 * s  # position of the appended 0
    dev = topo.sym.device
    index = torch.full((n, 3), zero, dtype=torch.long, device=dev)
    sign = torch.zeros(n, 3, device=dev)
    base = 3 * torch.arange(m, device=dev)
    for c in range(3):
        index[topo.left, c] = base + c
        index[topo.right, c] = base + c
        sign[topo.left, c] = 1.0
        sign[topo.right, c] = -1.0 if c == 0 else 1.0
    mid = 3 * m + 2 * torch.arange(s, device=dev)
    index[topo.self_, 1], index[topo.self_, 2] = mid, mid + 1
    sign[topo.self_, 1], sign[topo.self_, 2] = 1.0, 1.0
    return index.reshape(-1), sign.reshape(-1)


class SymmetryFactoredModel(nn.Module):
    """A linear model whose coefficients split into symmetric and asymmetric ones (eq. 5.33).

    Args:
        mean_sym: (3M + 2S,) reduced mean x̄_sym, millimetres.
        components_sym: (ks, 3M + 2S) reduced symmetric basis P_sym; ``T P_sym`` is orthonormal
            in R^{3N} when built by :func:`~torchcranio.building.symmetry_factored.
            build_symmetry_factored_model`.
        stddev_sym: (ks,) standard deviations of the symmetric modes, millimetres.
        components_asym: (ka, N, 3) orthonormal asymmetric basis P_asym.
        stddev_asym: (ka,) standard deviations of the asymmetric modes, millimetres.
        sym: (N,) symmetric-partner permutation, or a SymmetricTopology fixing the left side.
        triangles: optional (F, 3) int64 triangles.
        landmarks: optional name → vertex index.
        metadata: JSON-serialisable provenance.
        dtype: floating dtype of the parameters (default ``torch.get_default_dtype()``).

    ``model(b_sym (B, ks), b_asym (B, ka))`` → (B, N, 3). Parameters are ``nn.Parameter`` with
    ``requires_grad=False``; ``model.requires_grad_(True)`` makes them trainable.

    Example:
        >>> from torchcranio import build_symmetry_factored_model
        >>> fm = build_symmetry_factored_model(meshes, template.sym, template.triangles)
        >>> heads = fm(torch.zeros(2, fm.n_symmetric), torch.zeros(2, fm.n_asymmetric))
    """

    def __init__(
        self,
        mean_sym: Any,
        components_sym: Any,
        stddev_sym: Any,
        components_asym: Any,
        stddev_asym: Any,
        sym: Any,
        triangles: Any = None,
        landmarks: Mapping[str, int] | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        dtype = dtype or torch.get_default_dtype()
        topo = symmetric_topology(sym)
        n, r = topo.n_vertices, topo.reduced_size
        tensors = {}
        for name, value in (
            ("mean_sym", mean_sym),
            ("components_sym", components_sym),
            ("stddev_sym", stddev_sym),
            ("components_asym", components_asym),
            ("stddev_asym", stddev_asym),
        ):
            t = as_tensor(value, name).detach().to(dtype)
            check_finite(t, name)
            tensors[name] = t
        if tensors["mean_sym"].shape != (r,):
            raise ModelError(
                f"mean_sym: expected shape ({r},) (3M+2S for sym), got "
                f"{tuple(tensors['mean_sym'].shape)}"
            )
        ps, pa = tensors["components_sym"], tensors["components_asym"]
        if ps.dim() != 2 or ps.shape[1] != r:
            raise ModelError(f"components_sym: expected shape (ks, {r}), got {tuple(ps.shape)}")
        if pa.dim() != 3 or pa.shape[1:] != (n, 3):
            raise ModelError(f"components_asym: expected shape (ka, {n}, 3), got {tuple(pa.shape)}")
        for comp, sd_name in ((ps, "stddev_sym"), (pa, "stddev_asym")):
            sd = tensors[sd_name]
            if sd.shape != (comp.shape[0],):
                raise ModelError(
                    f"{sd_name}: expected shape ({comp.shape[0]},), got {tuple(sd.shape)}"
                )
            if bool((sd < 0).any()):
                raise ModelError(f"{sd_name}: expected values ≥ 0")
        for name, t in tensors.items():
            setattr(self, name, nn.Parameter(t.contiguous(), requires_grad=False))

        self.register_buffer("sym", topo.sym.clone())
        self.register_buffer("left", topo.left.clone())
        self.register_buffer("self_", topo.self_.clone())
        self.register_buffer("right", topo.right.clone())
        index, sign = _t_gather(topo)
        self.register_buffer("_t_index", index)
        self.register_buffer("_t_sign", sign.to(dtype))
        tri = None
        if triangles is not None:
            tri = check_triangles(triangles, n, "triangles", error=ModelError)
        self.register_buffer("triangles", tri)
        self.landmarks: dict[str, int] = check_landmark_indices(landmarks, n, error=ModelError)
        self.metadata: dict[str, Any] = check_mapping(metadata, "metadata", ModelError)

    # -- sizes -----------------------------------------------------------------------------
    @property
    def topology(self) -> SymmetricTopology:
        """The left / self / right split the reduced representation uses."""
        return SymmetricTopology(self.sym, self.left, self.self_, self.right)

    @property
    def n_vertices(self) -> int:
        """Number of vertices N."""
        return int(self.sym.numel())

    @property
    def n_symmetric(self) -> int:
        """Number of symmetric components."""
        return int(self.stddev_sym.numel())

    @property
    def n_asymmetric(self) -> int:
        """Number of asymmetric components."""
        return int(self.stddev_asym.numel())

    @property
    def n_components(self) -> int:
        """Number of components, symmetric and asymmetric together."""
        return self.n_symmetric + self.n_asymmetric

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the parameters."""
        return self.mean_sym.dtype

    def extra_repr(self) -> str:
        """Return the sizes for the module's printout."""
        return (
            f"n_vertices={self.n_vertices}, n_symmetric={self.n_symmetric}, "
            f"n_asymmetric={self.n_asymmetric}"
        )

    def onnx_inputs(self) -> dict[str, int]:
        """Input names and widths for :func:`torchcranio.export.to_onnx`."""
        return {"b_sym": self.n_symmetric, "b_asym": self.n_asymmetric}

    # -- the T operator and the two parts ----------------------------------------------------
    def expand(self, x_sym: torch.Tensor) -> torch.Tensor:
        """``T x_sym``: (B, 3M+2S) reduced vectors → (B, N, 3) exactly symmetric meshes."""
        ext = torch.cat([x_sym, x_sym.new_zeros(x_sym.shape[:-1] + (1,))], dim=-1)
        full = ext[..., self._t_index] * self._t_sign
        return full.reshape(x_sym.shape[:-1] + (self.n_vertices, 3))

    @property
    def mean(self) -> torch.Tensor:
        """(N, 3) mean head ``T x̄_sym`` (eq. 5.35)."""
        return self.expand(self.mean_sym)

    def _coeffs(self, b: Any, k: int, name: str) -> tuple[torch.Tensor, bool]:
        t = as_tensor(b, name, dtype=self.dtype, device=self.mean_sym.device)
        check_shape(t, name, ["B?", "k"], dims={"k": k})
        batched = t.dim() == 2
        return (t if batched else t.unsqueeze(0)), batched

    def symmetric(self, b_sym: torch.Tensor) -> torch.Tensor:
        """The symmetric part ``T (x̄_sym + P_sym b_sym)`` (eq. 5.31 + 5.1): (B, N, 3)."""
        b, batched = self._coeffs(b_sym, self.n_symmetric, "b_sym")
        out = self.expand(self.mean_sym + (b * self.stddev_sym) @ self.components_sym)
        return out if batched else out[0]

    def asymmetric(self, b_asym: torch.Tensor) -> torch.Tensor:
        """The asymmetric displacement ``P_asym b_asym``: (B, N, 3), millimetres."""
        b, batched = self._coeffs(b_asym, self.n_asymmetric, "b_asym")
        flat = self.components_asym.reshape(self.n_asymmetric, 3 * self.n_vertices)
        out = ((b * self.stddev_asym) @ flat).reshape(-1, self.n_vertices, 3)
        return out if batched else out[0]

    def forward(self, b_sym: torch.Tensor, b_asym: torch.Tensor) -> torch.Tensor:
        """Decode eq. 5.33. b_sym: (B, ks), b_asym: (B, ka), SD units → (B, N, 3) millimetres."""
        if b_sym.dim() == 1 and b_asym.dim() == 1:
            return self.symmetric(b_sym) + self.asymmetric(b_asym)
        sym_part = self.expand(self.mean_sym + (b_sym * self.stddev_sym) @ self.components_sym)
        flat = self.components_asym.reshape(self.n_asymmetric, 3 * self.n_vertices)
        asym = ((b_asym * self.stddev_asym) @ flat).reshape(-1, self.n_vertices, 3)
        return sym_part + asym

    # -- smaller models ----------------------------------------------------------------------
    def truncate(
        self,
        n_components: int | None = None,
        *,
        n_symmetric: int | None = None,
        n_asymmetric: int | None = None,
    ) -> SymmetryFactoredModel:
        """A new model with fewer modes: a total budget allocated by variance, or a fixed split.

        Args:
            n_components: K modes in all, split by :func:`allocate_by_variance` (the K modes of
                largest variance across both parts).
            n_symmetric: symmetric modes of a fixed split instead (default all of them).
            n_asymmetric: asymmetric modes of a fixed split instead (default all of them).

        Returns:
            :class:`SymmetryFactoredModel` with the leading modes of each part.
        """
        if n_components is not None:
            if n_symmetric is not None or n_asymmetric is not None:
                raise ParameterError(
                    "n_components: give a total to allocate by variance, or n_symmetric / "
                    "n_asymmetric for a fixed split, not both"
                )
            ks, ka = allocate_by_variance(self.stddev_sym, self.stddev_asym, n_components)
        else:
            ks = self.n_symmetric if n_symmetric is None else int(n_symmetric)
            ka = self.n_asymmetric if n_asymmetric is None else int(n_asymmetric)
            if not 0 <= ks <= self.n_symmetric or not 0 <= ka <= self.n_asymmetric:
                raise ParameterError(
                    f"n_symmetric, n_asymmetric: expected at most {self.n_symmetric} and "
                    f"{self.n_asymmetric}, got {ks} and {ka}"
                )
        meta = dict(self.metadata)
        meta.update({"n_symmetric": ks, "n_asymmetric": ka})
        return SymmetryFactoredModel(
            self.mean_sym.detach().clone(),
            self.components_sym.detach()[:ks].clone(),
            self.stddev_sym.detach()[:ks].clone(),
            self.components_asym.detach()[:ka].clone(),
            self.stddev_asym.detach()[:ka].clone(),
            sym=self.topology,
            triangles=self.triangles,
            landmarks=self.landmarks,
            metadata=meta,
            dtype=self.dtype,
        )

    # -- the equivalent plain linear model (eq. 5.34–5.36) -----------------------------------
    def _basis(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(K, N, 3) combined basis [T P_sym, P_asym] and (K,) standard deviations."""
        sym_full = self.expand(self.components_sym)
        return (
            torch.cat([sym_full, self.components_asym], 0),
            torch.cat([self.stddev_sym, self.stddev_asym]),
        )

    def as_linear(self) -> LinearModel:
        """The same model as a :class:`LinearModel` (eq. 5.34–5.36).

        Mean ``T x̄_sym``; components ``[T P_sym, P_asym]`` (symmetric ones first), so
        ``as_linear()(cat([b_sym, b_asym], 1)) == model(b_sym, b_asym)``. The two blocks need not
        be mutually orthogonal (the symmetrisation is not an orthogonal projection); its
        ``project`` solves the full normal equations.
        """
        comps, sd = self._basis()
        meta = dict(self.metadata)
        meta["n_symmetric"] = self.n_symmetric
        return LinearModel(
            self.mean.detach(),
            comps.detach(),
            sd.detach(),
            triangles=self.triangles,
            landmarks=self.landmarks,
            metadata=meta,
            sym=self.sym,
            dtype=self.dtype,
        )

    # -- projection and completion -----------------------------------------------------------
    def _points(
        self, points: Any, vertex_ids: Any
    ) -> tuple[torch.Tensor, torch.Tensor | None, bool]:
        pts, batched = check_points(points, "points", dims=(3,))
        pts = pts.to(dtype=self.dtype, device=self.mean_sym.device)
        ids = None
        if vertex_ids is not None:
            ids = check_indices(vertex_ids, self.n_vertices, "vertex_ids").to(pts.device)
            if pts.shape[1] == self.n_vertices and ids.numel() != self.n_vertices:
                pts = pts[:, ids]
            if pts.shape[1] != ids.numel():
                raise ShapeError(
                    f"points: expected {ids.numel()} points to match vertex_ids, got {pts.shape[1]}"
                )
        elif pts.shape[1] != self.n_vertices:
            raise ShapeError(
                f"points: expected {self.n_vertices} vertices (or pass vertex_ids), got "
                f"{pts.shape[1]}"
            )
        return pts, ids, batched

    @staticmethod
    def _fit(
        basis: torch.Tensor, sd: torch.Tensor, resid: torch.Tensor, prior: float
    ) -> torch.Tensor:
        """Least-squares (ridge ``prior``) coefficients in SD units for (K, n, 3) ``basis``."""
        r = resid.reshape(resid.shape[0], -1).double()
        if basis.shape[0] == 0:  # a part with no modes explains nothing
            return r.new_zeros(r.shape[0], 0)
        flat = basis.reshape(basis.shape[0], r.shape[1]).double()
        gram = flat @ flat.T
        return solve_coefficients(gram, r @ flat.T, sd.double(), prior, flat.shape[1])

    def project(
        self, points: Any, vertex_ids: Any = None, prior: float = 0.0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Coefficients ``(b_sym (B, ks), b_asym (B, ka))`` that best explain vertex sets.

        Joint least squares over both bases (ridge ``prior`` ≥ 0 in mm², the MAP estimate under
        the model's prior), over all vertices or the observed ``vertex_ids``.

        Args:
            points: (B, n, 3) or (n, 3) millimetres (n = N, or len(vertex_ids)).
            vertex_ids: optional (n,) observed vertex indices.
            prior: ridge weight ≥ 0.
        """
        pts, ids, batched = self._points(points, vertex_ids)
        prior = self._check_prior(prior)
        basis, sd = self._basis()
        mean = self.mean
        if ids is not None:
            basis, mean = basis[:, ids], mean[ids]
        coeffs = self._fit(basis, sd, pts - mean, prior).to(self.dtype)
        b_sym, b_asym = coeffs[:, : self.n_symmetric], coeffs[:, self.n_symmetric :]
        return (b_sym, b_asym) if batched else (b_sym[0], b_asym[0])

    @staticmethod
    def _check_prior(prior: float) -> float:
        prior = float(prior)
        if not math.isfinite(prior) or prior < 0:
            raise ParameterError(f"prior: expected a finite value ≥ 0, got {prior}")
        return prior

    def complete(self, points: Any, vertex_ids: Any, prior: float = 0.0) -> torch.Tensor:
        """Whole heads from a part (e.g. one half and the midline), in two steps (§5.5.5).

        (i) the closest symmetric head: least squares for ``b_sym`` on the observed vertices;
        (ii) the asymmetry: least squares for ``b_asym`` on what (i) leaves unexplained there.

        Then decode eq. 5.33 over all vertices.

        Args:
            points: (B, n, 3) or (n, 3) observed positions of ``vertex_ids``, millimetres.
            vertex_ids: (n,) observed vertex indices.
            prior: ridge weight ≥ 0 for both steps (mm²).

        Returns:
            (B, N, 3) completed heads, or (N, 3) for unbatched input.
        """
        if vertex_ids is None:
            raise ParameterError("vertex_ids: complete needs the observed vertex ids")
        pts, ids, batched = self._points(points, vertex_ids)
        prior = self._check_prior(prior)
        sym_basis = self.expand(self.components_sym)[:, ids]
        b_sym = self._fit(sym_basis, self.stddev_sym, pts - self.mean[ids], prior).to(self.dtype)
        symmetric = self.symmetric(b_sym)
        b_asym = self._fit(
            self.components_asym[:, ids], self.stddev_asym, pts - symmetric[:, ids], prior
        ).to(self.dtype)
        out = symmetric + self.asymmetric(b_asym)
        return out if batched else out[0]

    # -- asymmetry of a subject ------------------------------------------------------------
    def asymmetry(self, points: Any, prior: float = 0.0) -> torch.Tensor:
        """Per-vertex magnitude of a subject's asymmetry ``‖x − T x_sym‖`` (mm), (B, N) or (N,).

        ``T x_sym`` is the subject's closest symmetric head in the model (the symmetric part of
        its joint projection), so the magnitude is that of the asymmetric component of the fit.
        """
        pts, _, batched = self._points(points, None)
        b_sym, _ = self.project(pts, prior=prior)
        mag = (pts - self.symmetric(b_sym)).norm(dim=-1)
        return mag if batched else mag[0]

    def region_asymmetry(
        self, points: Any, regions: Mapping[str, Any], prior: float = 0.0
    ) -> dict[str, torch.Tensor]:
        """Mean per-vertex asymmetry (mm) over each named region: name → (B,) or scalar."""
        mag = self.asymmetry(points, prior=prior)
        out = {}
        for name, idx in regions.items():
            ids = check_indices(idx, self.n_vertices, f"regions[{name!r}]").to(mag.device)
            out[name] = mag[..., ids].mean(-1)
        return out

    def render_asymmetry(
        self,
        points: Any,
        path: Any = None,
        vmax: float | None = None,
        colormap: str = "viridis",
        **render_kwargs: Any,
    ) -> np.ndarray:
        """Render one subject coloured by its per-vertex asymmetry (mm) → (H, W, 3) uint8.

        Colours span [0, ``vmax``] mm (default: the subject's maximum) through the matplotlib
        ``colormap``; drawing and the optional PNG at ``path`` use :func:`torchcranio.render`.
        """
        if self.triangles is None:
            raise ModelError("render_asymmetry: the model has no triangles")
        from torchcranio.rendering import render, scalar_colors

        pts, _, _ = self._points(points, None)
        if pts.shape[0] != 1:
            raise ShapeError(f"points: expected one subject, got a batch of {pts.shape[0]}")
        mag = self.asymmetry(pts)[0].detach()
        top = float(mag.max()) if vmax is None else float(vmax)
        colors = scalar_colors(mag, vmin=0.0, vmax=max(top, 1e-9), cmap=colormap)
        return render(pts[0].detach(), self.triangles, path=path, colors=colors, **render_kwargs)

    # -- native file format ------------------------------------------------------------------
    def to_native(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Tensors and JSON metadata for the native ``.safetensors`` format."""
        tensors = {
            name: getattr(self, name).detach()
            for name in (
                "mean_sym",
                "components_sym",
                "stddev_sym",
                "components_asym",
                "stddev_asym",
                "sym",
                "left",
            )
        }
        if self.triangles is not None:
            tensors["triangles"] = self.triangles
        return tensors, {"landmarks": dict(self.landmarks), "metadata": self.metadata}

    @classmethod
    def from_native(
        cls, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, Any]
    ) -> SymmetryFactoredModel:
        """Inverse of :meth:`to_native`; keeps the stored dtype and the stored left side."""
        need = ("mean_sym", "components_sym", "stddev_sym", "components_asym", "stddev_asym")
        for name in (*need, "sym", "left"):
            if name not in tensors:
                raise ModelError(f"missing tensor {name!r}")
        for name in need:
            check_dtype(tensors[name], f"tensor {name!r}", "float", ModelError)
        for name in ("sym", "left", "triangles"):
            if name in tensors:
                check_dtype(tensors[name], f"tensor {name!r}", "int", ModelError)
        metadata = check_mapping(metadata, "metadata", ModelError)
        sym = check_symmetry(tensors["sym"], name="tensors['sym']")
        left = check_indices(tensors["left"], sym.numel(), "tensors['left']")
        idx = torch.arange(sym.numel(), device=sym.device)
        self_ = idx[sym == idx]
        covered = torch.cat([left, sym[left], self_]).unique()
        if covered.numel() != sym.numel() or 2 * left.numel() + self_.numel() != sym.numel():
            raise ModelError("tensors['left']: not one member of every symmetric pair")
        topo = SymmetricTopology(sym, left, self_, sym[left])
        return cls(
            *(tensors[n] for n in need),
            sym=topo,
            triangles=tensors.get("triangles"),
            landmarks=metadata.get("landmarks") or {},
            metadata=metadata.get("metadata") or {},
            dtype=tensors["mean_sym"].dtype,
        )
