"""Build profile models from corresponding outlines (thesis §3.1, eq. 3.1; §3.2.1).

Single view: the profiles (S, P, 2) are aligned by 2D GPA or in the Ellipse-Centre-Nasion frame
(§3.1.3), reshaped to 2P-vectors and decomposed by PCA (the SVD of the centred data matrix). Joint
model: the side, top and front profiles of each subject are placed in their orthogonal planes in
3D (Fig. 3.6), aligned by GPA in 3D, and one PCA over all of them captures how the views covary.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch

from torchcranio._checks import as_tensor, check_finite
from torchcranio.building.pca import pca
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.outlines.alignment import ecn_align
from torchcranio.outlines.resampling import ProfileLayout, profile_layout, resample_profile

if TYPE_CHECKING:
    from torchcranio.models.profile import JointProfileModel, ProfileModel

__all__ = ["build_profile_model", "build_joint_profile_model", "resample_profiles"]


def resample_profiles(
    outlines: Sequence[Any],
    layout: ProfileLayout,
    landmarks: Sequence[Mapping[str, Any] | None] | None = None,
) -> torch.Tensor:
    """(S, P, 2) corresponding profiles from S raw outlines of any lengths.

    Args:
        outlines: S closed outlines (P_i, 2) of one view, millimetres.
        layout: the :class:`ProfileLayout` to resample to.
        landmarks: per outline, name → (2,) point (None: found by ``profile_landmarks`` for the
            side view, not needed for the others).
    """
    if landmarks is not None and len(landmarks) != len(outlines):
        raise ShapeError(
            f"landmarks: expected one mapping per outline ({len(outlines)}), got {len(landmarks)}"
        )
    out = [
        resample_profile(
            o, None if landmarks is None else landmarks[i], view=layout.view, layout=layout
        )
        for i, o in enumerate(outlines)
    ]
    return torch.stack(out)


def _profiles_array(
    profiles: Any,
    layout: ProfileLayout | None,
    view: str,
    landmarks: Sequence[Mapping[str, Any] | None] | None,
    name: str,
) -> tuple[torch.Tensor, ProfileLayout]:
    if isinstance(profiles, (list, tuple)):
        lay = layout or profile_layout(view)
        return resample_profiles(profiles, lay, landmarks), lay
    x = as_tensor(profiles, name)
    if x.dim() != 3 or x.shape[-1] != 2 or x.shape[0] < 2:
        raise ShapeError(f"{name}: expected (S, P, 2) profiles with S >= 2, got {tuple(x.shape)}")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    check_finite(x, name)
    lay = layout or profile_layout(view, int(x.shape[1]))
    if lay.n_points != x.shape[1] or lay.view != view:
        raise ShapeError(
            f"{name}: the layout has {lay.n_points} {lay.view} points, the profiles "
            f"{x.shape[1]} {view} points"
        )
    return x, lay


def build_profile_model(
    profiles: Any,
    view: str = "side",
    align: str | None = "gpa",
    scale: bool = True,
    n_components: int | None = None,
    *,
    layout: ProfileLayout | None = None,
    landmarks: Sequence[Mapping[str, Any] | None] | None = None,
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> ProfileModel:
    """A :class:`~torchcranio.models.profile.ProfileModel` of one view (§3.1, eq. 3.1).

    Args:
        profiles: (S, P, 2) corresponding profiles (e.g. from ``resample_profile``), millimetres;
            or a list of S raw outlines of any lengths, resampled here with ``layout``.
        view: ``"side"``, ``"top"`` or ``"front"``.
        align: ``"gpa"`` (2D generalised Procrustes), ``"ecn"`` (Ellipse-Centre-Nasion frame,
            §3.1.3) or None (use the profiles as given).
        scale: normalise size in the alignment (the thesis's scale-normalised models).
        n_components: keep at most this many components (default all, at most S - 1).
        layout: the profiles' :class:`ProfileLayout` (default ``profile_layout(view, P)``).
        landmarks: with raw outlines, per-outline landmark points for the resampling.
        metadata: extra provenance, stored with the model.
        dtype: the model's dtype (default ``torch.get_default_dtype()``).

    Returns:
        A ProfileModel; ``metadata["total_variance"]`` feeds the compactness metric.

    Example:
        >>> model = build_profile_model(profiles, view="side", align="ecn")  # doctest: +SKIP
    """
    from torchcranio.models.profile import ProfileModel

    if align not in ("gpa", "ecn", None):
        raise ParameterError(f"align: expected 'gpa', 'ecn' or None, got {align!r}")
    x, lay = _profiles_array(profiles, layout, view, landmarks, "profiles")
    ecn = None
    if align == "gpa":
        aligned = generalized_procrustes(x, scale=scale).aligned
    elif align == "ecn":
        res = ecn_align(x, lay, scale=scale)
        aligned = res.aligned
        ecn = {"direction": res.direction.tolist(), "size": res.size}
    else:
        aligned = x
    res_pca = pca(aligned, n_components=n_components)
    meta = {
        "builder": "torchcranio.build_profile_model",
        "n_samples": res_pca.n_samples,
        "total_variance": res_pca.total_variance,
        "align": align,
        "scale": bool(scale),
    }
    meta.update(dict(metadata or {}))
    return ProfileModel(
        res_pca.mean,
        res_pca.components,
        res_pca.stddev,
        view=view,
        layout=lay,
        align=align,
        scale=scale,
        ecn=ecn,
        metadata=meta,
        dtype=dtype,
    )


def build_joint_profile_model(
    profiles: Mapping[str, Any],
    scale: bool = True,
    n_components: int | None = None,
    *,
    layouts: Mapping[str, ProfileLayout] | None = None,
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> JointProfileModel:
    """The joint three-view :class:`~torchcranio.models.profile.JointProfileModel` (§3.2.1).

    Args:
        profiles: view → (S, P_v, 2) corresponding profiles of the same S subjects (or lists of
            raw outlines, resampled here), for two or three of ``"side"``, ``"top"``,
            ``"front"``.
        scale: normalise size in the 3D GPA.
        n_components: keep at most this many components.
        layouts: view → :class:`ProfileLayout` (default ``profile_layout(view, P_v)``).
        metadata: extra provenance.
        dtype: the model's dtype.

    Returns:
        A JointProfileModel over the outlines placed in 3D
        (:func:`~torchcranio.models.profile.place_in_planes`).
    """
    from torchcranio.models.profile import JointProfileModel, place_in_planes

    if not isinstance(profiles, Mapping) or len(profiles) < 2:
        raise ParameterError("profiles: expected a mapping of at least two views to profiles")
    arrays, lays = {}, {}
    for v, p in profiles.items():
        arrays[v], lays[v] = _profiles_array(
            p, None if layouts is None else layouts.get(v), v, None, f"profiles[{v!r}]"
        )
    counts = {a.shape[0] for a in arrays.values()}
    if len(counts) != 1:
        raise ShapeError(f"profiles: the views hold different numbers of subjects {sorted(counts)}")
    dt = next(iter(arrays.values())).dtype
    placed, slices = place_in_planes({v: a.to(dt) for v, a in arrays.items()})
    aligned = generalized_procrustes(placed, scale=scale).aligned
    res = pca(aligned, n_components=n_components)
    meta = {
        "builder": "torchcranio.build_joint_profile_model",
        "n_samples": res.n_samples,
        "total_variance": res.total_variance,
        "align": "gpa",
        "scale": bool(scale),
    }
    meta.update(dict(metadata or {}))
    return JointProfileModel(
        res.mean,
        res.components,
        res.stddev,
        {v: lays[v] for v in slices},
        scale=scale,
        metadata=meta,
        dtype=dtype,
    )
