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

import numpy as np
import torch

from torchcranio.errors import ModelError, NumericalError, ParameterError

__all__ = ["run_demo", "DemoResult"]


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
        ParameterError for bad arguments; ModelError / NumericalError when a step's check fails.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 10:
        raise ParameterError(f"n: expected an integer >= 10, got {n!r}")
    from torchcranio.building.build import build_model
    from torchcranio.export.onnx import OnnxModel, to_onnx
    from torchcranio.geometry.gpa import generalized_procrustes
    from torchcranio.io.model_files import load, save
    from torchcranio.metrics.model import (
        compactness,
        generalisation,
        plot_model_metrics,
        specificity,
    )
    from torchcranio.rendering import mode_grid, save_png
    from torchcranio.synthetic import population

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    result = DemoResult(out=folder)
    steps = _Steps(
        ["population", "gpa", "pca", "metrics", "figures", "save", "onnx"], progress=progress
    )
    t_start = time.perf_counter()
    try:
        # 1. Population, scattered by random rigid motions.
        steps.start("population")
        pop = population(int(n), seed=seed, resolution=resolution, dtype=torch.float64)
        rng = np.random.default_rng([seed, 1])
        rot, trans = _random_rigid(int(n), rng, max_deg=15.0, max_mm=30.0)
        scattered = pop.vertices @ rot.transpose(1, 2) + trans[:, None, :]
        tri = pop.triangles
        steps.done()

        # 2. GPA. Its optimum is at most the spread of the unscattered population.
        steps.start("gpa")
        gpa = generalized_procrustes(scattered)
        aligned = gpa.aligned.to(torch.float32)
        rms_before, rms_after = _rms_to_mean(scattered), _rms_to_mean(gpa.aligned)
        rms_truth = _rms_to_mean(pop.vertices)
        if not rms_after <= rms_truth * (1 + 1e-4):
            raise NumericalError(
                f"gpa: aligned spread {rms_after:.3f} mm exceeds the true spread "
                f"{rms_truth:.3f} mm (scattered: {rms_before:.3f} mm)"
            )
        steps.done()

        # 3. PCA model.
        steps.start("pca")
        k = min(int(n_components), int(n) - 1)
        model = build_model(
            aligned,
            triangles=tri,
            align=None,
            n_components=k,
            landmarks=dict(pop.template.landmarks),
            metadata={"source": "torchcranio.synthetic.population", "n": int(n), "seed": seed},
            dtype=torch.float32,
        )
        # Projecting a training head must explain part of its deviation from the mean, and all
        # of it when the model keeps every component.
        coeffs = model.project(aligned[:1])
        residual = float((model(coeffs) - aligned[:1]).norm(dim=-1).mean())
        from_mean = float((model.mean - aligned[0]).norm(dim=-1).mean())
        bound = 0.05 if k >= int(n) - 1 else 0.9 * from_mean
        if not residual < bound:
            raise ModelError(
                f"pca: a training head reconstructs with {residual:.3f} mm error (its distance "
                f"to the mean is {from_mean:.3f} mm, bound {bound:.3f} mm)"
            )
        steps.done()

        # 4. Quality curves (thesis §4.7.3).
        steps.start("metrics")
        km = min(int(metric_components), k, min(int(n), 80) - 2)
        comp = compactness(model)[:km]
        # Leave-one-out costs grow quickly with the set size: 80 heads give a stable curve.
        subset = aligned[: min(int(n), 80)]
        gen = generalisation(subset, max_components=km, align=None)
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
        fig_path = folder / "model_metrics.png"
        plot_model_metrics(comp, gen, spec, path=fig_path, label=f"{n} synthetic heads")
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
        result.files["metrics plot"] = fig_path
        result.files["metrics values"] = curves_path
        steps.done()

        # 5. Mode grid: mean and ±3 SD of the first modes, front and side.
        steps.start("figures")
        grid_path = folder / "modes.png"
        grid = mode_grid(model, k=min(3, k), sd=3.0, view=["front", "side"], size=220)
        save_png(grid, grid_path)
        if (grid == 255).all(-1).mean() > 0.95:
            raise NumericalError("figures: the mode grid is blank")
        result.files["mode grid"] = grid_path
        # Texture (thesis §4.5): a per-vertex colour model of the population's albedo, shown
        # on the mean head and along its first modes.
        from torchcranio.building.texture import build_texture_model
        from torchcranio.models.linear import ShapeTextureModel
        from torchcranio.rendering import render, texture_mode_grid

        colour_model = build_texture_model(
            pop.albedo.to(torch.float32), n_components=min(10, k), dtype=torch.float32
        )
        textured = ShapeTextureModel(model, colour_model)
        views = ("front", "three_quarter", "side")
        mean_head = [
            render(model.mean.detach(), tri, view=v, size=260, colors=colour_model.mean.detach())
            for v in views
        ]
        from torchcranio.rendering import image_grid

        textured_path = folder / "textured_mean.png"
        save_png(image_grid([mean_head]), textured_path)
        tex_grid = texture_mode_grid(textured, k=min(3, colour_model.n_components), size=220)
        tex_grid_path = folder / "texture_modes.png"
        save_png(tex_grid, tex_grid_path)
        if (tex_grid == 255).all(-1).mean() > 0.95:
            raise NumericalError("figures: the texture mode grid is blank")
        result.files["textured mean head"] = textured_path
        result.files["texture mode grid"] = tex_grid_path
        steps.done()

        # 6. Native save, reload and compare.
        steps.start("save")
        model_path = folder / "head_model.safetensors"
        save(model, model_path)
        back = load(model_path)
        for name in ("mean", "components", "stddev"):
            a, b = getattr(model, name), getattr(back, name)
            if a.shape != b.shape or not torch.equal(a.detach(), b.detach().to(a.dtype)):
                raise ModelError(f"save: reloaded {name} differs from the saved model")
        result.files["model (native)"] = model_path
        steps.done()

        # 7. ONNX export with parity check.
        steps.start("onnx")
        onnx_path = folder / "head_model.onnx"
        to_onnx(model, onnx_path, check=True)
        probe = torch.randn(8, k, generator=torch.Generator().manual_seed(seed + 1))
        got = OnnxModel(onnx_path)(probe.numpy())
        with torch.no_grad():
            want = model(probe).numpy()
        parity = float(np.abs(np.asarray(got) - want).max())
        if not parity < 1e-2:
            raise NumericalError(f"onnx: onnxruntime differs from torch by {parity:.3g} mm")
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
            "GPA spread before (mm)": rms_before,
            "GPA spread after (mm)": rms_after,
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
