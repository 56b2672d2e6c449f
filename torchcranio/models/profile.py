"""Morphable models of 2D craniofacial profiles, single-view and joint three-view (thesis ch. 3).

A :class:`ProfileModel` is a :class:`~torchcranio.models.linear.LinearModel` with D = 2 whose
vertices are the corresponding points of one view's outline (side (z, y), top (x, z) or front
(x, y); eq. 3.1). It knows its view, the :class:`~torchcranio.outlines.resampling.ProfileLayout`
of its points (landmark indices, cranial rays) and how its training profiles were aligned, so that
a new outline can be resampled and aligned the same way before it is compared with the model.

A :class:`JointProfileModel` (§3.2.1, Fig. 3.6) is a LinearModel with D = 3 over the three
outlines placed in their orthogonal planes: one PCA captures how the views vary together.
``model.view("side")`` is the marginal model of one view (the Gaussian's marginal, re-diagonalised),
itself a ProfileModel.

Both are ``nn.Module`` layers (``model(coeffs (B, k))``), export to ONNX through
:func:`torchcranio.export.to_onnx` and round-trip through the native ``.safetensors`` format.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_points
from torchcranio.errors import ModelError, ParameterError, ShapeError
from torchcranio.geometry.procrustes import procrustes
from torchcranio.models.linear import LinearModel, orthonormalise
from torchcranio.outlines.alignment import ecn_align
from torchcranio.outlines.extraction import VIEWS
from torchcranio.outlines.normals import outline_normals
from torchcranio.outlines.resampling import ProfileLayout, profile_layout

__all__ = ["ProfileModel", "JointProfileModel", "place_in_planes"]

_ALIGNS = ("gpa", "ecn", None)


def _as_layout(layout: ProfileLayout | Mapping[str, Any] | None, view: str, n: int):
    if isinstance(layout, ProfileLayout):
        out = layout
    elif isinstance(layout, Mapping):
        out = ProfileLayout.from_dict(layout)
    else:
        try:
            out = profile_layout(view, n)
        except ParameterError as exc:
            raise ModelError(f"layout: no default {view} layout for {n} points ({exc})") from exc
    if out.view != view or out.n_points != n:
        raise ModelError(
            f"layout: made for {out.n_points} {out.view} points, the model has {n} {view} points"
        )
    return out


class ProfileModel(LinearModel):
    """A linear model of one view's profile: ``mean + Σ b_j σ_j c_j`` with (N, 2) vertex sets.

    Args:
        mean: (N, 2) mean profile, millimetres, in the view's coordinates.
        components: (K, N, 2) orthonormal basis.
        stddev: (K,) standard deviations.
        view: ``"side"``, ``"top"`` or ``"front"``.
        layout: the :class:`ProfileLayout` of the points (or its ``to_dict()``); default
            ``profile_layout(view, N)``. Its landmarks become the model's landmarks.
        align: how the training profiles were aligned: ``"gpa"``, ``"ecn"`` or None.
        scale: whether that alignment normalised size.
        ecn: with ``align="ecn"``: ``{"direction": [dx, dy], "size": float}`` of the frame.
        metadata: JSON-serialisable provenance.
        dtype: parameter dtype.

    Example:
        >>> m = ProfileModel(torch.randn(200, 2), torch.linalg.qr(torch.randn(400, 3))[0].T
        ...                  .reshape(3, 200, 2), torch.ones(3), view="side")
        >>> m(torch.zeros(1, 3)).shape
        torch.Size([1, 200, 2])
    """

    def __init__(
        self,
        mean: Any,
        components: Any,
        stddev: Any,
        view: str = "side",
        layout: ProfileLayout | Mapping[str, Any] | None = None,
        align: str | None = "gpa",
        scale: bool = True,
        ecn: Mapping[str, Any] | None = None,
        metadata: Mapping[str, Any] | None = None,
        *,
        dtype: torch.dtype | None = None,
    ) -> None:
        if view not in VIEWS:
            raise ParameterError(f"view: expected one of {tuple(VIEWS)}, got {view!r}")
        if align not in _ALIGNS:
            raise ParameterError(f"align: expected 'gpa', 'ecn' or None, got {align!r}")
        m = as_tensor(mean, "mean")
        if m.dim() != 2 or m.shape[1] != 2:
            raise ModelError(f"mean: a profile model needs (N, 2) points, got {tuple(m.shape)}")
        lay = _as_layout(layout, view, int(m.shape[0]))
        super().__init__(
            mean, components, stddev, landmarks=lay.landmarks, metadata=metadata, dtype=dtype
        )
        self.view_name = view
        self.layout = lay
        self.align = align
        self.scale = bool(scale)
        self.ecn: dict[str, Any] | None = None
        if align == "ecn":
            if not ecn or "direction" not in ecn or "size" not in ecn:
                raise ModelError("ecn: an ECN-aligned model needs {'direction': [..], 'size': ..}")
            self.ecn = {
                "direction": [float(v) for v in ecn["direction"]],
                "size": float(ecn["size"]),
            }

    def extra_repr(self) -> str:
        """Return the view, alignment and sizes for the module's printout."""
        return f"view={self.view_name!r}, align={self.align!r}, " + super().extra_repr()

    def align_profile(self, points: Any) -> torch.Tensor:
        """Bring resampled profiles into the model frame, as the training profiles were.

        GPA models: the rigid or similarity Procrustes fit to the mean (Umeyama 1991). ECN
        models: the model's Ellipse-Centre-Nasion frame (§3.1.3). Unaligned models: unchanged.

        Args:
            points: (B, N, 2) or (N, 2) profiles resampled with this model's layout, millimetres.

        Returns:
            Aligned profiles, the shape of the input.
        """
        pts, batched = check_points(points, "points", dims=(2,), dtype=self.dtype)
        if pts.shape[1] != self.n_vertices:
            raise ShapeError(
                f"points: expected {self.n_vertices} points (resample with the model's layout), "
                f"got shape {tuple(pts.shape)}"
            )
        mean = self.mean.detach()
        if self.align == "gpa":
            r, s, t = procrustes(pts, mean.expand_as(pts), scale=self.scale)
            out = s.reshape(-1, 1, 1) * pts @ r.transpose(-1, -2) + t.reshape(-1, 1, 2)
        elif self.align == "ecn" and self.ecn is not None:
            out = ecn_align(
                pts,
                self.layout,
                scale=self.scale,
                direction=self.ecn["direction"],
                size=self.ecn["size"],
            ).aligned
        else:
            out = pts
        return out if batched else out[0]

    def _profile_kwargs(self) -> dict[str, Any]:
        return {
            "view": self.view_name,
            "layout": self.layout,
            "align": self.align,
            "scale": self.scale,
            "ecn": self.ecn,
            "metadata": dict(self.metadata),
            "dtype": self.dtype,
        }

    def truncate(self, k: int) -> ProfileModel:
        """A new ProfileModel with the first ``k`` components."""
        k = int(k)
        if not 1 <= k <= self.n_components:
            raise ParameterError(f"k: expected 1..{self.n_components}, got {k}")
        return ProfileModel(
            self.mean.detach().clone(),
            self.components.detach()[:k].clone(),
            self.stddev.detach()[:k].clone(),
            **self._profile_kwargs(),
        ).to(self.device)

    def normal_stddev(self) -> torch.Tensor:
        """(N,) standard deviation of each point's displacement along the mean's outward normal.

        ``σ_i² = Σ_j σ_j² (c_j[i] · n_i)²``, the band drawn in the clinical overlays (±2 SD).
        """
        n = outline_normals(self.mean.detach())
        proj = (self.components.detach() * n).sum(-1)  # (K, N)
        return ((self.stddev.detach()[:, None] * proj) ** 2).sum(0).sqrt()

    def to_native(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Return the tensors and metadata (layout, alignment) for the native file."""
        tensors = self._basis_tensors()
        meta = {
            "metadata": self.metadata,
            "profile": {
                "view": self.view_name,
                "layout": self.layout.to_dict(),
                "align": self.align,
                "scale": self.scale,
                "ecn": self.ecn,
            },
        }
        return tensors, meta

    @classmethod
    def from_native(
        cls, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, Any]
    ) -> ProfileModel:
        """Rebuild the model from the tensors and metadata of a native file."""
        info = metadata.get("profile")
        if not isinstance(info, Mapping):
            raise ModelError("a ProfileModel file needs its 'profile' metadata")
        cls._require_basis(tensors)
        return cls(
            tensors["mean"],
            tensors["components"],
            tensors["stddev"],
            view=str(info.get("view")),
            layout=info.get("layout"),
            align=info.get("align"),
            scale=bool(info.get("scale", True)),
            ecn=info.get("ecn"),
            metadata=metadata.get("metadata") or {},
            dtype=tensors["mean"].dtype,
        )


def place_in_planes(profiles: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, slice]]:
    """Put each view's outline in its plane in 3D (§3.2.1, Fig. 3.6).

    The side outline (z, y) goes into the plane x = x0, the top outline (x, z) into y = y0 and the
    front outline (x, y) into z = z0, where (x0, y0, z0) is each subject's centre: every
    coordinate is the mean over the two views that see it (x: top and front; y: side and front;
    z: side and top). The three outlines then cross at the head's centre as in Fig. 3.6.

    Args:
        profiles: view → (S, P_v, 2) or (P_v, 2) resampled outlines (any subset of the views).

    Returns:
        ((S, N, 3) points, or (N, 3) for unbatched input, with the views stacked in the order
        side, top, front; view → slice of its rows).
    """
    if not profiles:
        raise ParameterError("profiles: expected at least one view")
    order = [v for v in VIEWS if v in profiles]
    unknown = set(profiles) - set(VIEWS)
    if unknown:
        raise ParameterError(f"profiles: unknown views {sorted(unknown)}; use {tuple(VIEWS)}")
    batched = None
    pts = {}
    for v in order:
        p, b = check_points(profiles[v], f"profiles[{v!r}]", dims=(2,))
        if batched is None:
            batched = b
        elif b != batched:
            raise ShapeError("profiles: mix of batched and unbatched views")
        pts[v] = p
    sizes = {p.shape[0] for p in pts.values()}
    if len(sizes) != 1:
        raise ShapeError(f"profiles: views hold different numbers of subjects {sorted(sizes)}")
    dtype = pts[order[0]].dtype
    # Each coordinate's centre from the views that see it.
    seen: dict[int, list[torch.Tensor]] = {0: [], 1: [], 2: []}
    for v in order:
        for col, axis in enumerate(VIEWS[v]):
            seen[axis].append(pts[v][..., col].to(dtype).mean(-1))
    centre = [
        torch.stack(seen[a]).mean(0) if seen[a] else pts[order[0]].new_zeros(pts[order[0]].shape[0])
        for a in range(3)
    ]
    blocks, slices, start = [], {}, 0
    for v in order:
        p = pts[v].to(dtype)
        s, n, _ = p.shape
        depth = [a for a in range(3) if a not in VIEWS[v]][0]
        block = p.new_empty(s, n, 3)
        block[..., depth] = centre[depth][:, None]
        for col, axis in enumerate(VIEWS[v]):
            block[..., axis] = p[..., col]
        blocks.append(block)
        slices[v] = slice(start, start + n)
        start += n
    out = torch.cat(blocks, dim=1)
    return (out if batched else out[0]), slices


class JointProfileModel(LinearModel):
    """One linear model of the side, top and front outlines placed in 3D (§3.2.1, Fig. 3.6).

    Args:
        mean: (N, 3) mean of the placed outlines (views stacked side, top, front), millimetres.
        components: (K, N, 3) orthonormal basis; stddev: (K,).
        layouts: view → :class:`ProfileLayout` (or its dict) of each view's points, in the
            stacking order; their sizes must add up to N.
        scale: whether the 3D GPA normalised size.
        metadata: JSON-serialisable provenance.

    ``model(coeffs)`` → (B, N, 3); :meth:`split` cuts a result into the views' 2D outlines and
    :meth:`view` gives a view's marginal :class:`ProfileModel`.
    """

    def __init__(
        self,
        mean: Any,
        components: Any,
        stddev: Any,
        layouts: Mapping[str, ProfileLayout | Mapping[str, Any]],
        scale: bool = True,
        metadata: Mapping[str, Any] | None = None,
        *,
        dtype: torch.dtype | None = None,
    ) -> None:
        m = as_tensor(mean, "mean")
        if m.dim() != 2 or m.shape[1] != 3:
            raise ModelError(
                f"mean: a joint profile model needs (N, 3) points, got {tuple(m.shape)}"
            )
        views = [v for v in VIEWS if v in layouts]
        if not views or set(layouts) - set(VIEWS):
            raise ModelError(f"layouts: expected views among {tuple(VIEWS)}, got {list(layouts)}")
        lays: dict[str, ProfileLayout] = {}
        slices: dict[str, slice] = {}
        start = 0
        for v in views:
            lay = layouts[v]
            lay = lay if isinstance(lay, ProfileLayout) else ProfileLayout.from_dict(lay)
            if lay.view != v:
                raise ModelError(f"layouts[{v!r}]: made for the {lay.view} view")
            lays[v] = lay
            slices[v] = slice(start, start + lay.n_points)
            start += lay.n_points
        if start != m.shape[0]:
            raise ModelError(f"layouts: {start} points in all, the mean has {m.shape[0]}")
        landmarks = {
            f"{v}.{name}": slices[v].start + i
            for v in views
            for name, i in lays[v].landmarks.items()
        }
        super().__init__(
            mean, components, stddev, landmarks=landmarks, metadata=metadata, dtype=dtype
        )
        self.layouts = lays
        self.slices = slices
        self.scale = bool(scale)

    @property
    def views(self) -> tuple[str, ...]:
        """Views of the joint model, in the order of their blocks."""
        return tuple(self.layouts)

    def extra_repr(self) -> str:
        """Return the views and sizes for the module's printout."""
        return f"views={self.views}, " + super().extra_repr()

    def split(self, points: Any) -> dict[str, torch.Tensor]:
        """Cut (B, N, 3) or (N, 3) joint points into view → (B, P_v, 2) 2D outlines."""
        pts, batched = check_points(points, "points", dims=(3,))
        if pts.shape[1] != self.n_vertices:
            raise ShapeError(
                f"points: expected {self.n_vertices} points, got shape {tuple(pts.shape)}"
            )
        out = {v: pts[:, sl][..., list(VIEWS[v])] for v, sl in self.slices.items()}
        return out if batched else {v: p[0] for v, p in out.items()}

    def view(self, name: str) -> ProfileModel:
        """The marginal model of one view: its rows of the joint Gaussian, in its 2D coordinates.

        The marginal of a Gaussian is Gaussian; its basis rows are no longer orthonormal, so the
        covariance is re-diagonalised. Profiles are compared with it after a 2D Procrustes fit to
        its mean (rigid, or similarity when the joint model normalised size).
        """
        if name not in self.slices:
            raise ParameterError(f"name: expected one of {self.views}, got {name!r}")
        sl, cols = self.slices[name], list(VIEWS[name])
        comps, sd = orthonormalise(self.components.detach()[:, sl][..., cols], self.stddev.detach())
        return ProfileModel(
            self.mean.detach()[sl][:, cols].clone(),
            comps,
            sd,
            view=name,
            layout=self.layouts[name],
            align="gpa",
            scale=self.scale,
            metadata={"marginal_of": "JointProfileModel", **self.metadata},
            dtype=self.dtype,
        ).to(self.device)

    def align_profiles(self, profiles: Mapping[str, Any]) -> torch.Tensor:
        """Place resampled outlines in 3D and fit them to the mean by a Procrustes motion.

        The outlines map view → (B, P_v, 2) or (P_v, 2); the motion is rigid or a similarity.
        Returns (B, N, 3) or (N, 3).
        """
        missing = [v for v in self.views if v not in profiles]
        if missing:
            raise ParameterError(f"profiles: the joint model needs views {missing} as well")
        placed, _ = place_in_planes({v: profiles[v] for v in self.views})
        batched = placed.dim() == 3
        pts = (placed if batched else placed[None]).to(self.dtype)
        mean = self.mean.detach()
        r, s, t = procrustes(pts, mean.expand_as(pts), scale=self.scale)
        out = s.reshape(-1, 1, 1) * pts @ r.transpose(-1, -2) + t.reshape(-1, 1, 3)
        return out if batched else out[0]

    def truncate(self, k: int) -> JointProfileModel:
        """A new JointProfileModel with the first ``k`` components."""
        k = int(k)
        if not 1 <= k <= self.n_components:
            raise ParameterError(f"k: expected 1..{self.n_components}, got {k}")
        return JointProfileModel(
            self.mean.detach().clone(),
            self.components.detach()[:k].clone(),
            self.stddev.detach()[:k].clone(),
            self.layouts,
            scale=self.scale,
            metadata=dict(self.metadata),
            dtype=self.dtype,
        ).to(self.device)

    def to_native(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Return the tensors and metadata (layouts, blocks) for the native file."""
        tensors = self._basis_tensors()
        meta = {
            "metadata": self.metadata,
            "joint_profile": {
                "layouts": {v: lay.to_dict() for v, lay in self.layouts.items()},
                "scale": self.scale,
            },
        }
        return tensors, meta

    @classmethod
    def from_native(
        cls, tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, Any]
    ) -> JointProfileModel:
        """Rebuild the model from the tensors and metadata of a native file."""
        info = metadata.get("joint_profile")
        if not isinstance(info, Mapping) or "layouts" not in info:
            raise ModelError("a JointProfileModel file needs its 'joint_profile' metadata")
        cls._require_basis(tensors)
        return cls(
            tensors["mean"],
            tensors["components"],
            tensors["stddev"],
            info["layouts"],
            scale=bool(info.get("scale", True)),
            metadata=metadata.get("metadata") or {},
            dtype=tensors["mean"].dtype,
        )
