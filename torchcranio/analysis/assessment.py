"""Clinical intervention outcome assessment (thesis §4.8.2, Figs 4.29–4.32).

Patients are unseen examples for a reference model (the thesis uses LYHM (<15, cranium)). Each
pre- and post-operative shape is aligned to the model's mean and projected; its Mahalanobis
distance over the leading components (two by default, the PC1–PC2 plane of Figs 4.30–4.31) says
how far it lies from the norm, with its χ percentile. :func:`assess` compares pre with post per
patient and draws the PC1–PC2 plane: the reference population, its 2-SD ellipse and an arrow from
each pre-operative shape to its post-operative one. :func:`outcome_table` puts groups side by
side in the thesis' form (mean D pre → post and the change, e.g. BS 3.21 → 1.18 SD, 63 %).
:func:`register_to_model` brings a raw scan into the model's correspondence first.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchcranio.analysis.distance import (
    DEFAULT_COMPONENTS,
    MahalanobisResult,
    as_linear_model,
    coefficients,
    mahalanobis,
)
from torchcranio.errors import ModelError, ParameterError, ShapeError

__all__ = [
    "Assessment",
    "assess",
    "plot_assessment",
    "outcome_table",
    "format_outcome_table",
    "register_to_model",
]


@dataclass
class Assessment:
    """Distances of patients from a model's norm before (and after) an intervention.

    Attributes:
        pre: :class:`MahalanobisResult` of the pre-operative shapes (batched, (B,)).
        post: the same for the post-operative shapes, or None.
        pre_coeffs, post_coeffs: (B, K) their coefficients (SD units) over all components.
        labels: B patient labels.
        figure: the PC1–PC2 plot's path when one was written.
    """

    pre: MahalanobisResult
    post: MahalanobisResult | None
    pre_coeffs: torch.Tensor
    post_coeffs: torch.Tensor | None
    labels: list[str]
    figure: str | None = None

    @property
    def n_components(self) -> int:
        """Number of model components the distances were measured with."""
        return self.pre.n_components

    @property
    def change(self) -> torch.Tensor | None:
        """(B,) per-patient improvement ``(D_pre − D_post) / D_pre`` in percent.

        None without post-operative shapes.
        """
        if self.post is None:
            return None
        return 100.0 * (self.pre.distance - self.post.distance) / self.pre.distance.clamp_min(1e-12)

    def summary(self) -> dict[str, Any]:
        """Mean D pre (and post) and the change of the means, in percent (thesis §4.8.2)."""
        out: dict[str, Any] = {
            "n": len(self.labels),
            "n_components": self.n_components,
            "mean_pre_sd": float(self.pre.distance.mean()),
            "mean_pre_percentile": float(self.pre.percentile.mean()),
        }
        if self.post is not None:
            pre, post = out["mean_pre_sd"], float(self.post.distance.mean())
            out["mean_post_sd"] = post
            out["mean_post_percentile"] = float(self.post.percentile.mean())
            out["change_percent"] = 100.0 * (pre - post) / pre if pre > 0 else 0.0
        return out

    def describe(self) -> str:
        """Text: one line per patient and state, then the group summary."""
        lines = []
        for i, label in enumerate(self.labels):
            lines.append(f"{label} pre:  {self.pre.describe(i)}")
            if self.post is not None:
                lines.append(f"{label} post: {self.post.describe(i)}")
        s = self.summary()
        if self.post is not None:
            lines.append(
                f"mean D over {s['n']} patient(s), first {s['n_components']} components: "
                f"{s['mean_pre_sd']:.2f} → {s['mean_post_sd']:.2f} SD "
                f"({s['change_percent']:.1f} % closer to the norm)"
            )
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable record: per-patient distances, percentiles, z-scores, summary."""
        out: dict[str, Any] = {
            "labels": list(self.labels),
            "summary": self.summary(),
            "pre": self.pre.to_dict(),
            "figure": self.figure,
        }
        if self.post is not None:
            out["post"] = self.post.to_dict()
            out["change_percent"] = self.change.tolist()
        return out


def _batched_coeffs(model: Any, shapes: Any) -> torch.Tensor:
    c, batched = coefficients(model, shapes)
    return c if batched else c[:1]


def assess(
    model: Any,
    pre: Any,
    post: Any = None,
    *,
    n_components: int = DEFAULT_COMPONENTS,
    reference: Any = None,
    labels: Sequence[str] | None = None,
    path: Any = None,
    title: str | None = None,
) -> Assessment:
    """Distances of patients from a model's norm before and after an intervention (§4.8.2).

    Args:
        model: the reference LinearModel (e.g. a children's cranium sub-model).
        pre: (B, N, 3) / (N, 3) pre-operative shapes in correspondence with the model,
            millimetres (aligned to its mean here), or (B, K) coefficients.
        post: the same patients after the intervention (same order), or None.
        n_components: components of the distance (default 2, the PC1–PC2 plane).
        reference: the reference population for the plot: (S, N, 3) shapes or (S, K)
            coefficients (e.g. the model's training shapes); None draws 500 samples of the model.
        labels: B patient labels (default "patient 1", ...).
        path: write the PC1–PC2 plot there (PNG).
        title: the plot's title.

    Returns:
        :class:`Assessment`.
    """
    lin = as_linear_model(model)
    c_pre = _batched_coeffs(lin, pre)
    c_post = None if post is None else _batched_coeffs(lin, post)
    if c_post is not None and c_post.shape[0] != c_pre.shape[0]:
        raise ShapeError(
            f"post: expected {c_pre.shape[0]} shapes (one per pre-operative shape), got "
            f"{c_post.shape[0]}"
        )
    b = c_pre.shape[0]
    names = [f"patient {i + 1}" for i in range(b)] if labels is None else [str(x) for x in labels]
    if len(names) != b:
        raise ParameterError(f"labels: expected {b} labels, got {len(names)}")
    d_pre = mahalanobis(lin, c_pre, n_components)
    d_post = None if c_post is None else mahalanobis(lin, c_post, n_components)
    result = Assessment(
        d_pre, d_post, c_pre.detach(), None if c_post is None else c_post.detach(), names
    )
    if path is not None:
        ref = None if reference is None else _batched_coeffs(lin, reference)
        plot_assessment(result, lin, path=path, reference=ref, title=title)
        result.figure = str(path)
    return result


def plot_assessment(
    assessment: Assessment,
    model: Any,
    path: Any = None,
    *,
    reference: Any = None,
    title: str | None = None,
    sd: float = 2.0,
    seed: int = 0,
    ax: Any = None,
) -> Any:
    """The PC1–PC2 plane of Figs 4.30–4.32: population, ``sd``-SD ellipse, pre → post arrows.

    Axes are the first two principal scores as root-mean-square vertex displacements in
    millimetres (coefficient × standard deviation / √N), so the population's ``sd``-SD contour is
    an ellipse with semi-axes proportional to ``σ₁`` and ``σ₂``.

    Args:
        assessment: from :func:`assess`.
        model: its LinearModel (for the standard deviations).
        path: write a PNG there.
        reference: (S, K) reference coefficients (SD units); None: 500 model samples.
        title: figure title.
        sd: the ellipse's Mahalanobis radius.
        seed: random seed of the model samples.
        ax: a matplotlib Axes to draw into (e.g. one panel of a larger figure); ``path`` then
            saves that Axes' figure.

    Returns:
        The matplotlib Figure (made without pyplot).
    """
    from matplotlib.figure import Figure
    from matplotlib.patches import Ellipse

    from torchcranio.models.chi import chi_cdf

    lin = as_linear_model(model)
    if lin.n_components < 2:
        raise ModelError("model: the PC1–PC2 plot needs at least two components")
    sigma = lin.stddev.detach().double()[:2].cpu().numpy() / np.sqrt(lin.n_vertices)
    if reference is None:
        g = torch.Generator().manual_seed(int(seed))
        ref = torch.randn(500, 2, generator=g, dtype=torch.float64).numpy()
        ref_label = "model samples"
    else:
        ref = torch.as_tensor(reference).double()[:, :2].cpu().numpy()
        ref_label = f"reference population ({len(ref)})"
    if ax is None:
        fig = Figure(figsize=(5.4, 4.8))
        ax = fig.subplots()
    else:
        fig = ax.figure
    ax.scatter(ref[:, 0] * sigma[0], ref[:, 1] * sigma[1], s=6, c="#b0b0b0", label=ref_label)
    inside = float(chi_cdf(torch.tensor(float(sd)), 2)) * 100
    ax.add_patch(
        Ellipse(
            (0, 0),
            2 * sd * sigma[0],
            2 * sd * sigma[1],
            fill=False,
            ec="black",
            lw=1.2,
            label=f"{sd:g} SD ellipse ({inside:.0f} % of the population)",
        )
    )
    pre = assessment.pre_coeffs[:, :2].double().cpu().numpy() * sigma
    ax.scatter(pre[:, 0], pre[:, 1], c="#d62728", s=22, zorder=3, label="pre")
    if assessment.post_coeffs is not None:
        post = assessment.post_coeffs[:, :2].double().cpu().numpy() * sigma
        ax.scatter(post[:, 0], post[:, 1], c="#2ca02c", s=22, zorder=3, label="post")
        for a, b in zip(pre, post):
            ax.annotate(
                "", xy=b, xytext=a, arrowprops={"arrowstyle": "->", "color": "#555555", "lw": 0.9}
            )
    ax.axhline(0, color="#dddddd", lw=0.6, zorder=0)
    ax.axvline(0, color="#dddddd", lw=0.6, zorder=0)
    ax.set_xlabel("PC1 score (RMS vertex displacement, mm)", fontsize=8)
    ax.set_ylabel("PC2 score (RMS vertex displacement, mm)", fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    s = assessment.summary()
    text = f"mean D (first {s['n_components']} PCs): {s['mean_pre_sd']:.2f}"
    if "mean_post_sd" in s:
        text += f" → {s['mean_post_sd']:.2f} SD ({s['change_percent']:.0f} %)"
    ax.set_title(title or text, fontsize=9)
    if title:
        ax.text(0.02, 0.02, text, transform=ax.transAxes, fontsize=8)
    ax.legend(fontsize=7, frameon=False, loc="upper right")
    if len(fig.axes) == 1:
        fig.tight_layout()
    if path is not None:
        fig.savefig(str(path), dpi=90)
    return fig


def outcome_table(groups: Mapping[str, Assessment]) -> list[dict[str, Any]]:
    """One row per group: n, components, mean D pre, mean D post and the change (thesis form)."""
    rows = []
    for name, a in groups.items():
        if a.post is None:
            raise ParameterError(f"groups[{name!r}]: needs post-operative shapes")
        rows.append({"group": name, **a.summary()})
    return rows


def format_outcome_table(groups: Mapping[str, Assessment]) -> str:
    """The outcome table as markdown."""
    rows = outcome_table(groups)
    lines = [
        "| group | patients | components | mean D pre (SD) | mean D post (SD) | change |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['group']} | {r['n']} | {r['n_components']} | {r['mean_pre_sd']:.2f} | "
            f"{r['mean_post_sd']:.2f} | {r['change_percent']:.1f} % |"
        )
    return "\n".join(lines)


def register_to_model(
    model: Any,
    scan: Any,
    landmarks: Mapping[str, Any] | None = None,
    *,
    method: str = "cpd_lb",
    options: Mapping[str, Any] | None = None,
) -> tuple[torch.Tensor, dict[str, Any]]:
    """Bring a raw scan into correspondence with a model: register its mean to the scan.

    The model's mean (with its triangles and landmarks) is the template of
    :func:`torchcranio.registration.register`; the scan's landmarks (name → (3,) position, or
    the scan's own ``.landmarks``) give the initial similarity for the names they share with
    the model (at least 3), else the registration starts rigidly without them.

    Args:
        model: a LinearModel with triangles.
        scan: a mesh (Mesh, trimesh, (vertices, triangles)) in millimetres, any frame.
        landmarks: optional name → (3,) scan landmark positions.
        method: the registration method (the pipeline's ``registration:`` section).
        options: keyword options of the registration (the same section).

    Returns:
        ``(vertices (N, 3) in the scan's frame, qc)`` where qc are the registration's numbers.
    """
    from torchcranio.registration.options import split_options
    from torchcranio.registration.register import register
    from torchcranio.structures import Mesh

    lin = as_linear_model(model)
    if lin.triangles is None or lin.dim != 3:
        raise ModelError("model: registering a scan needs a 3D model with triangles")
    template = Mesh(lin.mean.detach().double(), lin.triangles, dict(lin.landmarks))
    marks = landmarks if landmarks is not None else getattr(scan, "landmarks", None)
    tpl_ids = scan_pos = None
    if marks:
        shared = [n for n in lin.landmarks if n in marks]
        if len(shared) >= 3:
            tpl_ids = {n: int(lin.landmarks[n]) for n in shared}
            scan_pos = {n: torch.as_tensor(np.asarray(marks[n], float)).reshape(3) for n in shared}
    method_opts, stage_options = split_options(method, options or {})
    res = register(
        template,
        scan,
        template_landmarks=tpl_ids,
        scan_landmarks=scan_pos,
        method=method_opts,
        **stage_options,
    )
    # Numbers as floats (for JSON and printing); the verdict keeps its bool and reasons.
    qc = {k: v if isinstance(v, (bool, list, str)) else float(v) for k, v in res.qc.items()}
    return res.vertices.detach(), qc
