"""Model-quality curves: compactness, generalisation and specificity (thesis §2.5.3, §4.7.3).

Styner et al., "Evaluation of 3D correspondence methods for model building", IPMI 2003; the
thesis uses the same three curves over the number of components m = 1..k:

- compactness: the fraction of the total variance captured by the first m components;
- generalisation: the mean per-vertex Euclidean error of leave-one-out reconstructions of the
  training shapes (how well the model describes unseen shapes);
- specificity: the mean distance from random model samples to the nearest training shape (how
  close generated shapes stay to real ones).

The leave-one-out PCAs of :func:`generalisation` are not refitted: all of them come from one
weighted Gram matrix of the training set (each fold's centred Gram matrix is a slice of it,
re-centred), and each reconstruction is a combination of the training shapes.
"""

from __future__ import annotations

import os
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_finite, check_shape
from torchcranio._linalg import eigh_descending
from torchcranio.errors import ParameterError, ShapeError
from torchcranio.geometry.gpa import generalized_procrustes
from torchcranio.geometry.laplacian import vertex_mass

__all__ = ["compactness", "generalisation", "specificity", "plot_model_metrics"]

_BLOCK_VALUES = 1 << 22


def compactness(model: Any) -> torch.Tensor:
    """(K,) cumulative fraction of the variance explained by the first m = 1..K components.

    The total is the training set's total variance when the model records it
    (``model.metadata["total_variance"]``, set by :func:`torchcranio.build_model`), else the
    sum of the model's variances (so the curve ends at 1).
    """
    if not hasattr(model, "stddev"):
        raise ParameterError(f"model: expected a LinearModel, got {type(model).__name__}")
    var = model.stddev.detach().double() ** 2
    total = float(getattr(model, "metadata", {}).get("total_variance", 0.0) or 0.0)
    total = max(total, float(var.sum()))
    return (var.cumsum(0) / total).to(model.stddev.dtype)


def _check_meshes(meshes: Any, name: str = "meshes") -> torch.Tensor:
    x = as_tensor(meshes, name)
    if x.dim() != 3 or x.shape[0] < 3:
        raise ShapeError(f"{name}: expected shape (S, N, D) with S ≥ 3, got {tuple(x.shape)}")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    check_finite(x, name)
    return x


def generalisation(
    meshes: Any,
    max_components: int | None = None,
    triangles: Any = None,
    weighted: bool = False,
    align: str | None = "gpa",
    scale: bool = False,
) -> torch.Tensor:
    """(k,) mean per-vertex Euclidean error of leave-one-out reconstructions, m = 1..k.

    For each training shape i, a model is built from the other S - 1 shapes (their mean and
    PCA, weighted by the triangle-area mass when ``weighted``); shape i is projected onto its
    first m components (in the model's metric) and reconstructed; the error is the mean over
    vertices of the Euclidean distance, averaged over i. Alignment (``align="gpa"``) is done
    once on all shapes; with ``align=None`` the result equals S separate
    :func:`~torchcranio.build_model` refits exactly.

    Args:
        meshes: (S, N, D) vertex sets in correspondence, S ≥ 3 (millimetres).
        max_components: k (default and maximum S - 2, the rank of a fold).
        triangles: as for :func:`torchcranio.build_model`.
        weighted: as for :func:`torchcranio.build_model`.
        align: as for :func:`torchcranio.build_model`.
        scale: as for :func:`torchcranio.build_model`.

    Returns:
        (k,) errors in the data's units, in the input dtype.
    """
    x = _check_meshes(meshes)
    s, n, d = x.shape
    k_max = s - 2
    k = k_max if max_components is None else int(max_components)
    if not 1 <= k <= k_max:
        raise ParameterError(f"max_components: expected 1..{k_max} for {s} meshes, got {k}")
    if align == "gpa":
        x = generalized_procrustes(x, scale=scale).aligned
    elif align is not None:
        raise ParameterError(f"align: expected 'gpa' or None, got {align!r}")
    wc = None
    if weighted:
        if triangles is None or d != 3:
            raise ParameterError("weighted: the triangle-area mass needs triangles of 3D meshes")
        tri = as_tensor(triangles, "triangles").long()
        mass = vertex_mass(x.mean(0), tri)
        wc = (mass / mass.mean()).repeat_interleave(d)

    flat = x.reshape(s, n * d)
    p = n * d
    block = max(1, _BLOCK_VALUES // max(s, k))
    # Uncentred weighted Gram matrix G = X M Xᵀ (S x S), float64, accumulated in column blocks.
    gram = torch.zeros(s, s, dtype=torch.float64)
    for j in range(0, p, block):
        xb = flat[:, j : j + block].double()
        gram += (xb * wc[j : j + block]) @ xb.T if wc is not None else xb @ xb.T

    vblock = max(d, block - block % d)  # whole vertices per block for the per-vertex norms
    errors = torch.zeros(k, dtype=torch.float64)
    m = s - 1
    centre = torch.eye(m, dtype=torch.float64) - 1.0 / m
    for i in range(s):
        idx = torch.cat([torch.arange(i), torch.arange(i + 1, s)])
        g_sub = gram[idx][:, idx]
        # The fold's centred Gram matrix Y M Yᵀ = H G_sub H (Y = H X_fold).
        evals, evecs = eigh_descending(centre @ g_sub @ centre)
        evals, evecs = evals[:k], evecs[:, :k]
        # Directions without variance (duplicate shapes, k above the rank) contribute nothing.
        valid = evals > 1e-10 * evals[0]
        evals = torch.where(valid, evals, torch.ones_like(evals))
        # Projection of r = x_i - μ onto ψ_j = Yᵀ v_j / √λ_j: c_j = v_jᵀ H (X_fold M r) / √λ_j.
        u = gram[idx, i] - g_sub.mean(1)
        c = torch.where(valid, evecs.T @ (centre @ u) / evals.sqrt(), 0.0)
        # Reconstruction with m components: μ + Yᵀ V_m (c_m / √λ_m), a combination of the
        # fold's raw shapes with weights 1/(S-1) + H a_m, for all m at once.
        a = torch.cumsum(evecs * (c / evals.sqrt())[None, :], dim=1)  # (S-1, k) columns a_m
        weights = (centre @ a).T + 1.0 / m  # (k, S-1)
        err_i = torch.zeros(k, dtype=torch.float64)
        for j in range(0, p, vblock):
            xb = flat[idx, j : j + vblock].double()
            resid = flat[i, j : j + vblock].double()[None, :] - weights @ xb  # (k, b)
            err_i += resid.reshape(k, -1, d).norm(dim=-1).sum(-1)
        errors += err_i / n
    return (errors / s).to(x.dtype)


def specificity(
    model: Any,
    meshes: Any,
    n_samples: int = 1000,
    max_components: int | None = None,
    generator: torch.Generator | None = None,
    candidates: int = 5,
) -> torch.Tensor:
    """(k,) mean distance from random model samples to the nearest training shape, m = 1..k.

    The same standard-normal draws are used for every m (the first m coefficients), which
    makes the curve smooth. The distance of a sample to a training shape is the mean
    per-vertex Euclidean distance; the nearest shape is searched among the ``candidates``
    closest in the (cheap, matrix-product) sum of squared distances.

    Args:
        model: a LinearModel in the frame of ``meshes``.
        meshes: (S, N, D) training vertex sets.
        n_samples: number of random samples.
        max_components: k (default: all components).
        generator: random generator for reproducible curves.
        candidates: nearest-by-squared-distance shapes checked exactly per sample.

    Returns:
        (k,) mean distances in the data's units.
    """
    x = as_tensor(meshes, "meshes")
    check_shape(x, "meshes", ["S", "N", "D"], dims={"N": model.n_vertices, "D": model.dim})
    check_finite(x, "meshes")
    k = model.n_components if max_components is None else int(max_components)
    if not 1 <= k <= model.n_components:
        raise ParameterError(f"max_components: expected 1..{model.n_components}, got {k}")
    if int(n_samples) < 1:
        raise ParameterError(f"n_samples: expected ≥ 1, got {n_samples}")
    n_samples = int(n_samples)
    s, n, d = x.shape
    train = x.to(model.dtype).reshape(s, -1)
    train_sq = (train.double() ** 2).sum(1)
    draws = torch.randn(n_samples, k, generator=generator, dtype=torch.float64)
    draws = draws.to(model.dtype)
    c = min(int(candidates), s)
    chunk = max(1, _BLOCK_VALUES // (n * d))
    out = torch.zeros(k, dtype=torch.float64)
    with torch.no_grad():
        for m in range(1, k + 1):
            total = 0.0
            for j in range(0, n_samples, chunk):
                samples = model(draws[j : j + chunk, :m]).reshape(-1, n * d)
                sq = (
                    (samples.double() ** 2).sum(1, keepdim=True)
                    + train_sq
                    - 2.0 * (samples.double() @ train.double().T)
                )
                near = sq.topk(c, dim=1, largest=False).indices  # (b, c)
                diff = samples[:, None, :] - train[near]  # (b, c, N·D)
                dist = diff.reshape(diff.shape[0], c, n, d).norm(dim=-1).mean(-1)
                total += float(dist.min(1).values.double().sum())
            out[m - 1] = total / n_samples
    return out.to(model.dtype)


def plot_model_metrics(
    compactness: Any = None,
    generalisation: Any = None,
    specificity: Any = None,
    path: str | os.PathLike | None = None,
    label: str | None = None,
    figure: Any = None,
) -> Any:
    """Plot the three curves (any subset) against the number of components.

    Args:
        compactness: (k,) curve (tensor or array), or None.
        generalisation: (k,) curve, or None.
        specificity: (k,) curve, or None.
        path: save the figure there (PNG, PDF, SVG by suffix) when given.
        label: legend label, to overlay several models on one ``figure``.
        figure: a matplotlib Figure from an earlier call to draw into.

    Returns:
        The matplotlib Figure (made without pyplot, so no display is needed).
    """
    from matplotlib.figure import Figure

    curves = [
        ("compactness", compactness, "cumulative variance"),
        ("generalisation", generalisation, "mean error (mm)"),
        ("specificity", specificity, "mean distance (mm)"),
    ]
    curves = [
        (t, as_tensor(v, t).detach().double().cpu(), y) for t, v, y in curves if v is not None
    ]
    if not curves:
        raise ParameterError("plot_model_metrics: give at least one curve")
    fig = figure if figure is not None else Figure(figsize=(4.2 * len(curves), 3.4))
    axes = fig.axes if figure is not None else fig.subplots(1, len(curves), squeeze=False)[0]
    if len(axes) != len(curves):
        raise ParameterError(f"figure: expected {len(curves)} axes, got {len(axes)}")
    for ax, (title, values, ylabel) in zip(axes, curves):
        check_shape(values, title, ["k"])
        ax.plot(range(1, values.numel() + 1), values.numpy(), label=label)
        ax.set_title(title)
        ax.set_xlabel("number of components")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if label is not None:
            ax.legend()
    fig.tight_layout()
    if path is not None:
        fig.savefig(os.fspath(path), dpi=120)
    return fig
