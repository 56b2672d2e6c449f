"""``torchcranio demo``: the model-building pipeline end to end on the embedded synthetic heads.

Steps (each checked; a failed check raises a :class:`torchcranio.TorchcranioError` naming the
step): generate a synthetic population (scattered by random rigid motions, as registered scans
arrive in arbitrary frames) → generalised Procrustes alignment → PCA model (thesis ch. 4) →
compactness, generalisation and specificity curves (thesis §4.7.3) → a PNG grid of the mean and
±3 SD of the first modes → the model in the native format, reloaded and compared → ONNX export
with an onnxruntime parity check → a printed summary of where each file went.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio.errors import ModelError, NumericalError, ParameterError

__all__ = [
    "DemoResult",
    "align_population",
    "build_checked_model",
    "export_checked_onnx",
    "model_curves",
    "run_demo",
    "save_and_reload",
    "scattered_population",
    "write_figures",
]


@dataclass
class DemoResult:
    """What :func:`run_demo` made.

    Attributes:
        out: the output folder.
        files: name → path of every file written.
        numbers: name → headline number (variance explained, errors in millimetres, timings).
    """

    out: Path
    files: dict[str, Path] = field(default_factory=dict)
    numbers: dict[str, float] = field(default_factory=dict)


class _Steps:
    """A minimal progress display (tqdm when ``progress``), one tick per step."""

    def __init__(self, names: list[str], progress: bool) -> None:
        self.names = names
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(names), desc="torchcranio demo", unit="step")
        self.t0 = time.perf_counter()

    def start(self, name: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(name)

    def done(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _random_rigid(n: int, rng: np.random.Generator, max_deg: float, max_mm: float):
    from scipy.spatial.transform import Rotation

    axes = rng.standard_normal((n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.deg2rad(max_deg) * rng.random(n)
    rot = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    trans = rng.uniform(-max_mm, max_mm, (n, 3))
    return torch.from_numpy(rot), torch.from_numpy(trans)


def _rms_to_mean(x: torch.Tensor) -> float:
    return float(((x - x.mean(0)) ** 2).sum(-1).mean().sqrt())


def scattered_population(n: int, seed: int = 0, resolution: int = 30) -> tuple[Any, torch.Tensor]:
    """Step 1: a synthetic population scattered by random rigid motions.

    Registered scans arrive in arbitrary frames; rotations up to 15° and translations up to
    30 mm per axis stand for that.

    Args:
        n: number of heads.
        seed: random seed (population and motions).
        resolution: template resolution (see :func:`torchcranio.synthetic.head_template`).

    Returns:
        ``(population, scattered)``: the :func:`torchcranio.synthetic.population` (float64) and
        its (n, V, 3) vertices after the motions, millimetres.
    """
    from torchcranio.synthetic import population

    pop = population(int(n), seed=seed, resolution=resolution, dtype=torch.float64)
    rng = np.random.default_rng([seed, 1])
    rot, trans = _random_rigid(int(n), rng, max_deg=15.0, max_mm=30.0)
    return pop, pop.vertices @ rot.transpose(1, 2) + trans[:, None, :]


def align_population(
    scattered: torch.Tensor, truth: torch.Tensor
) -> tuple[torch.Tensor, dict[str, float]]:
    """Step 2: generalised Procrustes alignment, checked against the unscattered spread.

    Args:
        scattered: (S, V, 3) vertex sets in arbitrary frames, millimetres.
        truth: (S, V, 3) the same heads before the motions: GPA's optimum is at most their
            spread about their mean.

    Returns:
        ``(aligned, spreads)``: (S, V, 3) float32 aligned sets and the RMS spread about the
        mean before and after (``"before"``, ``"after"``, millimetres).

    Raises:
        NumericalError: the aligned spread exceeds the true one.
    """
    from torchcranio.geometry.gpa import generalized_procrustes

    gpa = generalized_procrustes(scattered)
    rms_before, rms_after = _rms_to_mean(scattered), _rms_to_mean(gpa.aligned)
    rms_truth = _rms_to_mean(truth)
    if not rms_after <= rms_truth * (1 + 1e-4):
        raise NumericalError(
            f"gpa: aligned spread {rms_after:.3f} mm exceeds the true spread "
            f"{rms_truth:.3f} mm (scattered: {rms_before:.3f} mm)"
        )
    return gpa.aligned.to(torch.float32), {"before": rms_before, "after": rms_after}


def build_checked_model(
    aligned: torch.Tensor,
    triangles: torch.Tensor,
    n_components: int,
    landmarks: dict[str, int] | None = None,
    metadata: dict[str, Any] | None = None,
) -> Any:
    """Step 3: a PCA model of aligned heads, checked on a training head.

    Projecting a training head must explain part of its deviation from the mean, and all of it
    when the model keeps every component.

    Args:
        aligned: (S, V, 3) aligned vertex sets, millimetres.
        triangles: (F, 3) int64 triangles.
        n_components: components kept (at most S - 1).
        landmarks: name → vertex index stored with the model.
        metadata: stored with the model.

    Returns:
        The float32 :class:`~torchcranio.LinearModel`.

    Raises:
        ModelError: the training head does not reconstruct within the bound.
    """
    from torchcranio.building.build import build_model

    s = aligned.shape[0]
    k = min(int(n_components), s - 1)
    model = build_model(
        aligned,
        triangles=triangles,
        align=None,
        n_components=k,
        landmarks=landmarks,
        metadata=metadata,
        dtype=torch.float32,
    )
    coeffs = model.project(aligned[:1])
    residual = float((model(coeffs) - aligned[:1]).norm(dim=-1).mean())
    from_mean = float((model.mean - aligned[0]).norm(dim=-1).mean())
    bound = 0.05 if k >= s - 1 else 0.9 * from_mean
    if not residual < bound:
        raise ModelError(
            f"pca: a training head reconstructs with {residual:.3f} mm error (its distance "
            f"to the mean is {from_mean:.3f} mm, bound {bound:.3f} mm)"
        )
    return model


def model_curves(
    model: Any, aligned: torch.Tensor, max_components: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Step 4: compactness, generalisation and specificity curves (thesis §4.7.3), checked.

    Args:
        model: the model.
        aligned: (S, V, 3) its aligned training sets, millimetres (the generalisation uses the
            first 80: leave-one-out costs grow quickly with the set size).
        max_components: the curves' length (capped by the model and the sets).
        seed: seed of the specificity samples.

    Returns:
        ``(compactness, generalisation, specificity)``, (km,) each (millimetres for the last
        two).

    Raises:
        NumericalError: compactness not a non-decreasing fraction, generalisation not
            improving with components, or specificity not finite and positive.
    """
    from torchcranio.metrics.model import compactness, generalisation, specificity

    n = aligned.shape[0]
    km = min(int(max_components), model.n_components, min(n, 80) - 2)
    comp = compactness(model)[:km]
    gen = generalisation(aligned[: min(n, 80)], max_components=km, align=None)
    gen_gen = torch.Generator().manual_seed(seed)
    spec = specificity(model, aligned, n_samples=100, max_components=km, generator=gen_gen)
    if not bool((comp[1:] >= comp[:-1] - 1e-6).all()) or float(comp[-1]) > 1 + 1e-5:
        raise NumericalError("metrics: compactness is not a non-decreasing fraction")
    if not float(gen[-1]) < float(gen[0]):
        raise NumericalError(
            f"metrics: generalisation does not improve with components ({gen[0]:.3f} → "
            f"{gen[-1]:.3f} mm)"
        )
    if not bool(torch.isfinite(spec).all()) or float(spec.min()) <= 0:
        raise NumericalError("metrics: specificity is not finite and positive")
    return comp, gen, spec


def _write_curves(
    folder: Path, comp: torch.Tensor, gen: torch.Tensor, spec: torch.Tensor, label: str
) -> dict[str, Path]:
    from torchcranio.metrics.model import plot_model_metrics

    fig_path = folder / "model_metrics.png"
    plot_model_metrics(comp, gen, spec, path=fig_path, label=label)
    curves_path = folder / "model_metrics.json"
    curves_path.write_text(
        json.dumps(
            {
                "compactness": comp.tolist(),
                "generalisation_mm": gen.tolist(),
                "specificity_mm": spec.tolist(),
            },
            indent=1,
        )
    )
    return {"metrics plot": fig_path, "metrics values": curves_path}


def write_figures(model: Any, albedo: torch.Tensor, folder: Path) -> dict[str, Path]:
    """Step 5: mode grids of shape and texture and the textured mean head, as PNG files.

    Args:
        model: the shape model (with triangles).
        albedo: (S, V, 3) per-vertex colours of the training heads in [0, 1] (thesis §4.5): a
            colour model of them is shown on the mean head and along its first modes.
        folder: where the files go.

    Returns:
        Name → path of the files written.

    Raises:
        NumericalError: a grid came out blank.
    """
    from torchcranio.building.texture import build_texture_model
    from torchcranio.models.shape_texture import ShapeTextureModel
    from torchcranio.rendering import image_grid, mode_grid, render, save_png, texture_mode_grid

    k = model.n_components
    files: dict[str, Path] = {}
    grid_path = folder / "modes.png"
    grid = mode_grid(model, k=min(3, k), sd=3.0, view=["front", "side"], size=220)
    save_png(grid, grid_path)
    if (grid == 255).all(-1).mean() > 0.95:
        raise NumericalError("figures: the mode grid is blank")
    files["mode grid"] = grid_path
    colour_model = build_texture_model(
        albedo.to(torch.float32), n_components=min(10, k), dtype=torch.float32
    )
    textured = ShapeTextureModel(model, colour_model)
    tri = model.triangles
    mean_head = [
        render(model.mean.detach(), tri, view=v, size=260, colors=colour_model.mean.detach())
        for v in ("front", "three_quarter", "side")
    ]
    textured_path = folder / "textured_mean.png"
    save_png(image_grid([mean_head]), textured_path)
    tex_grid = texture_mode_grid(textured, k=min(3, colour_model.n_components), size=220)
    tex_grid_path = folder / "texture_modes.png"
    save_png(tex_grid, tex_grid_path)
    if (tex_grid == 255).all(-1).mean() > 0.95:
        raise NumericalError("figures: the texture mode grid is blank")
    files["textured mean head"] = textured_path
    files["texture mode grid"] = tex_grid_path
    return files


def save_and_reload(model: Any, path: Path) -> Any:
    """Step 6: save the model in the native format, reload it and compare.

    Args:
        model: the model.
        path: the ``.safetensors`` file.

    Returns:
        The reloaded model.

    Raises:
        ModelError: a reloaded array differs from the saved one.
    """
    from torchcranio.io.model_files import load, save

    save(model, path)
    back = load(path)
    for name in ("mean", "components", "stddev"):
        a, b = getattr(model, name), getattr(back, name)
        if a.shape != b.shape or not torch.equal(a.detach(), b.detach().to(a.dtype)):
            raise ModelError(f"save: reloaded {name} differs from the saved model")
    return back


def export_checked_onnx(model: Any, path: Path, seed: int = 0, tol: float = 1e-2) -> float:
    """Step 7: export the model to ONNX and compare onnxruntime with torch.

    Args:
        model: the model.
        path: the ``.onnx`` file.
        seed: seed of the 8 probe coefficient vectors (seed + 1 is used).
        tol: the largest difference allowed, millimetres.

    Returns:
        The largest absolute difference over the probes, millimetres.

    Raises:
        NumericalError: the difference reaches ``tol``.
    """
    from torchcranio.export.onnx import OnnxModel, to_onnx

    to_onnx(model, path, check=True)
    probe = torch.randn(8, model.n_components, generator=torch.Generator().manual_seed(seed + 1))
    got = OnnxModel(path)(probe.numpy())
    with torch.no_grad():
        want = model(probe).numpy()
    parity = float(np.abs(np.asarray(got) - want).max())
    if not parity < tol:
        raise NumericalError(f"onnx: onnxruntime differs from torch by {parity:.3g} mm")
    return parity


def run_demo(
    out: str | os.PathLike = "torchcranio-demo",
    n: int = 300,
    seed: int = 0,
    progress: bool = True,
    resolution: int = 30,
    n_components: int = 40,
    metric_components: int = 20,
    verbose: bool = True,
) -> DemoResult:
    """Build, evaluate, picture, save and export a head model from synthetic data.

    The steps are the functions of this module, in order: :func:`scattered_population`,
    :func:`align_population`, :func:`build_checked_model`, :func:`model_curves`,
    :func:`write_figures`, :func:`save_and_reload`, :func:`export_checked_onnx`.

    Args:
        out: output folder (created if needed).
        n: number of synthetic heads (≥ 10).
        seed: random seed.
        progress: show a progress bar.
        resolution: template resolution (see :func:`torchcranio.synthetic.head_template`).
        n_components: components kept in the model (at most n - 1).
        metric_components: components over which the quality curves are computed.
        verbose: print the summary.

    Returns:
        :class:`DemoResult`.

    Raises:
        ParameterError: bad arguments.
        ModelError: a step's check of the model fails.
        NumericalError: a step's numerical check fails.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 10:
        raise ParameterError(f"n: expected an integer >= 10, got {n!r}")
    from torchcranio.metrics.model import compactness

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out=folder)
    steps = _Steps(
        ["population", "gpa", "pca", "metrics", "figures", "save", "onnx"], progress=progress
    )
    t_start = time.perf_counter()
    try:
        steps.start("population")
        pop, scattered = scattered_population(int(n), seed, resolution)
        steps.done()
        steps.start("gpa")
        aligned, spread = align_population(scattered, pop.vertices)
        steps.done()
        steps.start("pca")
        model = build_checked_model(
            aligned,
            pop.triangles,
            n_components,
            landmarks=dict(pop.template.landmarks),
            metadata={"source": "torchcranio.synthetic.population", "n": int(n), "seed": seed},
        )
        k = model.n_components
        steps.done()
        steps.start("metrics")
        comp, gen, spec = model_curves(model, aligned, metric_components, seed)
        km = comp.numel()
        result.files.update(_write_curves(folder, comp, gen, spec, f"{n} synthetic heads"))
        steps.done()
        steps.start("figures")
        result.files.update(write_figures(model, pop.albedo, folder))
        steps.done()
        steps.start("save")
        model_path = folder / "head_model.safetensors"
        save_and_reload(model, model_path)
        result.files["model (native)"] = model_path
        steps.done()
        steps.start("onnx")
        onnx_path = folder / "head_model.onnx"
        parity = export_checked_onnx(model, onnx_path, seed)
        result.files["model (ONNX)"] = onnx_path
        steps.done()
    finally:
        steps.close()

    n_var = int(torch.searchsorted(compactness(model), torch.tensor(0.95, dtype=model.dtype))) + 1
    result.numbers.update(
        {
            "heads": float(n),
            "vertices": float(model.n_vertices),
            "components": float(k),
            "components for 95 % variance": float(n_var),
            "GPA spread before (mm)": spread["before"],
            "GPA spread after (mm)": spread["after"],
            f"generalisation at {km} components (mm)": float(gen[-1]),
            f"specificity at {km} components (mm)": float(spec[-1]),
            "ONNX parity (max abs, mm)": parity,
            "seconds": time.perf_counter() - t_start,
        }
    )
    if verbose:
        print(_summary(result))
    return result


def _summary(result: DemoResult) -> str:
    lines = [f"torchcranio demo: wrote {len(result.files)} files to {result.out.resolve()}"]
    width = max(len(k) for k in result.files)
    for name, path in result.files.items():
        lines.append(f"  {name:<{width}}  {path}")
    for name, value in result.numbers.items():
        text = f"{value:.0f}" if float(value).is_integer() else f"{value:.4g}"
        lines.append(f"  {name}: {text}")
    return "\n".join(lines)
