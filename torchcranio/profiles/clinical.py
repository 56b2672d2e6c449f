"""Clinical use of profile models: distance from the population norm and outline overlays.

Thesis ch. 3 (introduction): clinicians read head shape from canonical outlines, overlay pre- and
post-operative profiles and want the distance of a patient from the mean of a reference population
in standard deviations. :func:`profile_distance` resamples and aligns an outline as the model's
training profiles were and reports its Mahalanobis distance (the norm of its coefficients in SD
units) per view and, for the joint model, over the three views together.
:func:`plot_profile_overlay` draws outlines over the mean with a ±2 SD band along its normals.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from torchcranio._checks import as_tensor, check_point_set
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.outlines.normals import outline_normals

if TYPE_CHECKING:
    from torchcranio.models.profile import JointProfileModel, ProfileModel

__all__ = ["ProfileDistance", "outline_normals", "profile_distance", "plot_profile_overlay"]


@dataclass
class ProfileDistance:
    """How far one profile lies from a profile model's population.

    Attributes:
        sd: Mahalanobis distance from the mean, in standard deviations (``‖b‖``).
        coefficients: (K,) the profile's coefficients in SD units.
        aligned: (N, D) the resampled profile aligned into the model's frame, millimetres.
        residual: RMS distance (mm) from the aligned profile to its model reconstruction: the
            part of the shape that the model cannot express.
        percentile: percentile 0–100 of ``sd`` in the χ distribution with ``n_components``
            degrees of freedom: a typical profile of the population sits near √k SDs from the
            mean over k components, at the 50th percentile, not near 0.
        p_value: ``P(χ_k ≥ sd)``, the fraction of the population farther from the mean.
        n_components: k, the number of components the distance is taken over.
    """

    sd: float
    coefficients: torch.Tensor
    aligned: torch.Tensor
    residual: float
    percentile: float = float("nan")
    p_value: float = float("nan")
    n_components: int = 0


def _prepare(model: ProfileModel, profile: Any, landmarks: Any, resampled: bool | None):
    from torchcranio.outlines.resampling import resample_profile

    p = check_point_set(profile, "profile", dims=(2,), min_points=3)[None]
    if resampled is None:
        resampled = p.shape[1] == model.n_vertices
    if not resampled:
        p = resample_profile(p[0], landmarks, view=model.view_name, layout=model.layout)[None]
    elif p.shape[1] != model.n_vertices:
        raise ShapeError(
            f"profile: resampled=True but it has {p.shape[1]} points, the model {model.n_vertices}"
        )
    return p[0].to(model.dtype)


def _distance(model: Any, aligned: torch.Tensor, k: int | None) -> ProfileDistance:
    if k is not None:
        model = model.truncate(min(int(k), model.n_components))
    from torchcranio.models.chi import chi_cdf, chi_sf

    coeffs = model.project(aligned)
    recon = model(coeffs)
    residual = float((recon - aligned).square().sum(-1).mean().sqrt())
    d = coeffs.detach().double().norm()
    k = int(coeffs.shape[-1])
    return ProfileDistance(
        float(d), coeffs, aligned, residual, float(100.0 * chi_cdf(d, k)), float(chi_sf(d, k)), k
    )


def profile_distance(
    model: ProfileModel | JointProfileModel,
    profile: Any,
    *,
    landmarks: Any = None,
    resampled: bool | None = None,
    n_components: int | None = None,
) -> ProfileDistance | dict[str, ProfileDistance]:
    """Mahalanobis distance of a profile from a profile model's mean, in standard deviations.

    The profile is resampled with the model's layout (unless it already has the model's number
    of points, or ``resampled=True``) and aligned like the training profiles (GPA: Procrustes fit
    to the mean; ECN: the model's ECN frame); its coefficients ``b`` (SD units, least-squares
    projection) give the distance ``‖b‖``, reported with its percentile in the χ distribution
    of that many components (a control scores near the 50th percentile whatever k is).

    Args:
        model: a :class:`ProfileModel`, or a :class:`JointProfileModel`.
        profile: ProfileModel: one (P, 2) outline in the model's view coordinates, millimetres
            (raw, as from ``extract_profiles``, or resampled). JointProfileModel: view → outline
            for each of the model's views.
        landmarks: side view: name → (2,) landmark points for the resampling (None: found
            automatically). For a joint model, view → such a mapping.
        resampled: force (True) or forbid (False) treating the input as already resampled.
        n_components: use only the model's first k components (default all): the distance then
            ignores the small-variance modes, which mostly hold noise for unseen shapes.

    Returns:
        A :class:`ProfileDistance`; for a joint model a dict view → ProfileDistance (each view's
        marginal model) plus ``"joint"`` (all views together, points in 3D).

    Example:
        >>> d = profile_distance(model, outlines["side"])  # doctest: +SKIP
        >>> print(f"{d.sd:.1f} SD")  # doctest: +SKIP
    """
    from torchcranio.models.profile import JointProfileModel, ProfileModel

    if n_components is not None and int(n_components) < 1:
        raise ParameterError(f"n_components: expected >= 1, got {n_components}")
    if isinstance(model, JointProfileModel):
        if not isinstance(profile, Mapping):
            raise ParameterError("profile: a joint model needs a mapping view → outline")
        marks = landmarks or {}
        out: dict[str, ProfileDistance] = {}
        prepared = {}
        for v in model.views:
            if v not in profile:
                raise ParameterError(f"profile: the joint model needs the {v!r} outline too")
            marginal = model.view(v)
            prepared[v] = _prepare(marginal, profile[v], marks.get(v), resampled)
            out[v] = _distance(marginal, marginal.align_profile(prepared[v]), n_components)
        out["joint"] = _distance(model, model.align_profiles(prepared), n_components)
        return out
    if not isinstance(model, ProfileModel):
        raise ParameterError(
            f"model: expected a ProfileModel or JointProfileModel, got {type(model).__name__}"
        )
    p = _prepare(model, profile, landmarks, resampled)
    return _distance(model, model.align_profile(p), n_components)


def plot_profile_overlay(
    model: ProfileModel,
    profiles: Any = None,
    path: str | Path | None = None,
    *,
    band: float = 2.0,
    landmarks: Mapping[str, Any] | None = None,
    title: str | None = None,
    size: tuple[float, float] = (6.0, 6.0),
    dpi: int = 120,
) -> Any:
    """Draw outlines over a profile model's mean with a ±``band`` SD band along its normals.

    Each outline is resampled and aligned into the model frame as in :func:`profile_distance`,
    and labelled with its distance in SDs -- e.g. a patient's pre- and post-operative profiles
    over the population norm.

    Args:
        model: a :class:`ProfileModel` (for a joint model pass ``joint.view("side")``).
        profiles: None, one (P, 2) outline, or label → outline (drawn in that order).
        path: write a PNG there (the folder must exist); None only returns the figure.
        band: half-width of the band in standard deviations of each point's normal
            displacement (:meth:`ProfileModel.normal_stddev`).
        landmarks: label → landmark mapping for the resampling of side outlines (optional).
        title: figure title (default: the view and model size).
        size: figure size in inches.
        dpi: figure resolution.

    Returns:
        The matplotlib ``Figure`` (closed from pyplot's registry, so it does not leak).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from torchcranio.models.profile import ProfileModel

    if not isinstance(model, ProfileModel):
        raise ParameterError(f"model: expected a ProfileModel, got {type(model).__name__}")
    if not band >= 0:
        raise ParameterError(f"band: expected a non-negative number of SDs, got {band}")
    if profiles is None:
        items: dict[str, Any] = {}
    elif isinstance(profiles, Mapping):
        items = dict(profiles)
    else:
        items = {"subject": profiles}
    mean = model.mean.detach().double()
    normals = outline_normals(mean)
    sd = model.normal_stddev().double()
    outer = mean + band * sd[:, None] * normals
    inner = mean - band * sd[:, None] * normals
    quads = torch.stack(
        [inner, torch.roll(inner, -1, 0), torch.roll(outer, -1, 0), outer], dim=1
    ).numpy()

    fig, ax = plt.subplots(figsize=size, dpi=dpi)
    ax.add_collection(
        PolyCollection(quads, facecolors="#9ecae1", edgecolors="#9ecae1", linewidths=0.3)
    )
    closed = torch.cat([mean, mean[:1]]).numpy()
    ax.plot(closed[:, 0], closed[:, 1], color="black", lw=1.2, label="population mean")
    colours = ["#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#1f77b4", "#8c564b"]
    for k, (label, outline) in enumerate(items.items()):
        marks = None if landmarks is None else landmarks.get(label)
        d = profile_distance(model, as_tensor(outline, f"profiles[{label!r}]"), landmarks=marks)
        a = torch.cat([d.aligned, d.aligned[:1]]).detach().double().numpy()
        ax.plot(
            a[:, 0],
            a[:, 1],
            color=colours[k % len(colours)],
            lw=1.4,
            label=f"{label}: {d.percentile:.0f}th pct of {d.n_components} PCs, {d.sd:.1f} SD",
        )
    ax.plot([], [], color="#9ecae1", lw=6, label=f"±{band:g} SD")
    axes = {
        "side": ("z (mm)", "y (mm)"),
        "top": ("x (mm)", "z (mm)"),
        "front": ("x (mm)", "y (mm)"),
    }
    ax.set_xlabel(axes[model.view_name][0])
    ax.set_ylabel(axes[model.view_name][1])
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.legend(loc="best", fontsize=8, frameon=False)
    ax.set_title(
        title or f"{model.view_name} profile, {model.metadata.get('n_samples', '?')} heads"
    )
    fig.tight_layout()
    if path is not None:
        p = Path(path)
        if not p.parent.exists():
            raise ParameterError(f"path: the folder {p.parent} does not exist")
        fig.savefig(p, format="png")
    plt.close(fig)
    return fig
