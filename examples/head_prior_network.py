"""Train a small network end to end through the head model as a layer (the head prior in a network).

A multilayer perceptron reads noisy, partly missing 2D landmarks and regresses the shape
coefficients of a linear head model and a scaled orthographic camera (thesis §6.1.1, eq. 6.3),
starting from a closed-form camera of the model's mean landmarks. The model decodes the
coefficients to vertices and the scaled orthographic projection (the one the
``ScaledOrthographicCamera`` layer applies; the layer renders the training views) puts the
model's landmark vertices back into the image; the loss compares the decoded vertices with the
true head and the reprojected landmarks with the observed ones. Training data are drawn fresh
at every step from a synthetic population model (30 components; the decoder keeps the first
10), so there is nothing to overfit.

On a test set the network is compared with the optimisation-based ``fit_landmarks_2d`` (same
model, same landmarks): vertex error in millimetres, landmark error in pixels (every landmark,
missing ones included, against its noise-free position) and time per sample. Then it shows
fine-tuning the decoder itself (``model.requires_grad_(True)``) against further training with a
frozen decoder, ``torch.compile`` of the decoder and of the network (skipped by ``--quick``:
the first compilations take one to two minutes on two cores), and the export of network and decoder
as one ONNX graph, checked in onnxruntime.

    python examples/head_prior_network.py --quick
"""

from __future__ import annotations

import argparse
import copy
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from torch import nn

from torchcranio.camera import (
    ScaledOrthographicCamera,
    axis_angle_to_matrix,
    scaled_orthographic_projection,
)
from torchcranio.fitting import fit_landmarks_2d
from torchcranio.synthetic import head_model

NOISE_PX = 1.0  # landmark detector noise, pixels (standard deviation per coordinate)
MISSING = 0.25  # probability that a landmark is missing (occluded, not detected)
MIN_VISIBLE = 8
BATCH = 128  # training views per step


class Batch(NamedTuple):
    """Synthetic views: true heads, their cameras and the landmarks a detector reports.

    Attributes:
        vertices: (B, N, 3) true heads, millimetres.
        image: (B, L, 2) noise-free projected landmarks, pixels.
        observed: (B, L, 2) noisy landmarks, NaN where missing.
        visible: (B, L) bool, False where missing.
        scale: (B,) true camera scales, pixels per millimetre.
    """

    vertices: torch.Tensor
    image: torch.Tensor
    observed: torch.Tensor
    visible: torch.Tensor
    scale: torch.Tensor


def random_rotations(n: int, gen: torch.Generator) -> torch.Tensor:
    """Draw head poses: yaw within ±40°, pitch within ±15°, roll within ±10°.

    Args:
        n: number of rotations.
        gen: random generator.

    Returns:
        (n, 3, 3) rotation matrices.
    """
    limits = torch.tensor([15.0, 40.0, 10.0]).deg2rad()  # about x (pitch), y (yaw), z (roll)
    angles = (2 * torch.rand(n, 3, generator=gen) - 1) * limits
    eye = torch.eye(3)
    rx, ry, rz = (axis_angle_to_matrix(angles[:, i : i + 1] * eye[i]) for i in range(3))
    return rz @ rx @ ry


def make_batch(truth: nn.Module, ids: torch.Tensor, n: int, gen: torch.Generator) -> Batch:
    """Draw ``n`` heads from ``truth`` and view them through random scaled orthographic cameras.

    Args:
        truth: the population model the heads come from (a ``LinearModel``).
        ids: (L,) vertex indices of the landmarks.
        n: number of views.
        gen: random generator.

    Returns:
        The views (:class:`Batch`).
    """
    coeffs = torch.randn(n, truth.n_components, generator=gen)
    with torch.no_grad():
        vertices = truth(coeffs)
        scale = 2.0 + 2.0 * torch.rand(n, generator=gen)  # 2 to 4 pixels per millimetre
        shift = torch.tensor([320.0, 240.0]) + 20 * torch.randn(n, 2, generator=gen)
        camera = ScaledOrthographicCamera(random_rotations(n, gen), scale, shift)
        image = camera(vertices[:, ids])
    visible = torch.rand(n, len(ids), generator=gen) > MISSING
    few = visible.sum(1) < MIN_VISIBLE
    visible[few] = True  # rare: keep every landmark of a view that lost too many
    noisy = image + NOISE_PX * torch.randn(image.shape, generator=gen)
    observed = torch.where(visible[..., None], noisy, torch.full_like(noisy, math.nan))
    return Batch(vertices, image, observed, visible, scale)


def network_input(batch: Batch) -> torch.Tensor:
    """Pack landmarks for the network: ``(x, y)`` per landmark (0 where missing), then visibility.

    Args:
        batch: views from :func:`make_batch`.

    Returns:
        (B, 3 L) float tensor.
    """
    xy = torch.nan_to_num(batch.observed, nan=0.0).flatten(1)
    return torch.cat([xy, batch.visible.to(xy.dtype)], dim=1)


def _orthonormal_rows(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotations whose first row is along ``a`` (B, 3) and second in the plane of ``b``.

    Gram-Schmidt on two free vectors: the continuous "6D" rotation representation, which
    networks learn far more easily than axis-angles or quaternions.
    """
    r1 = a / a.norm(dim=1, keepdim=True)
    b = b - (r1 * b).sum(1, keepdim=True) * r1
    r2 = b / b.norm(dim=1, keepdim=True)
    return torch.stack([r1, r2, torch.linalg.cross(r1, r2)], dim=1)


def _inverse_3x3(C: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) inverses by the adjugate (cross products of the columns), exportable to ONNX."""
    c0, c1, c2 = C[..., 0], C[..., 1], C[..., 2]
    adj = torch.stack(
        [torch.linalg.cross(c1, c2), torch.linalg.cross(c2, c0), torch.linalg.cross(c0, c1)], dim=1
    )
    det = (c0 * adj[:, 0]).sum(-1)
    return adj / det[:, None, None]


def linear_camera(
    x: torch.Tensor, vis: torch.Tensor, X: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Scaled orthographic camera of the model's mean landmarks by weighted least squares.

    The affine camera of the visible landmarks (the closed form behind
    ``torchcranio.camera.estimate_affine_camera``), made a scaled orthographic one (rows
    orthonormalised, scale their mean norm). Written with tensor operations only, so that it
    exports to ONNX inside the network.

    Args:
        x: (B, L, 2) image landmarks (any value where missing).
        vis: (B, L, 1) 1 for visible landmarks, 0 for missing ones.
        X: (L, 3) model landmarks.

    Returns:
        ``(R (B, 3, 3), s (B,), t (B, 2))`` with ``x ≈ s · (X @ R.T)[..., :2] + t``.
    """
    count = vis.sum(1)
    xm = (x * vis).sum(1) / count
    Xm = (X * vis).sum(1) / count
    Xc = (X - Xm[:, None]) * vis
    C = Xc.transpose(1, 2) @ Xc
    D = Xc.transpose(1, 2) @ (x - xm[:, None])
    M = (_inverse_3x3(C) @ D).transpose(1, 2)  # (B, 2, 3) affine rows
    s = 0.5 * (M[:, 0].norm(dim=1) + M[:, 1].norm(dim=1))
    R = _orthonormal_rows(M[:, 0], M[:, 1])
    t = xm - s[:, None] * (Xm[:, None] @ R[:, :2].transpose(1, 2))[:, 0]
    return R, s, t


class LandmarkRegressor(nn.Module):
    """From 2D landmarks to shape coefficients and a scaled orthographic camera.

    A closed-form camera of the model's mean landmarks starts it (:func:`linear_camera`); the
    landmarks are brought back into the model frame with that camera, and an MLP reads their
    residuals against the mean (millimetres, 0 where missing), the visibility and the starting
    rotation, and regresses the shape coefficients and a correction of the camera.

    Args:
        mean_landmarks: (L, 3) the model's mean landmark positions, millimetres.
        n_coeffs: k, the number of shape coefficients.
        hidden: width of the two hidden layers.
    """

    def __init__(self, mean_landmarks: torch.Tensor, n_coeffs: int, hidden: int = 256):
        """Make the layers (see the class)."""
        super().__init__()
        n = int(mean_landmarks.shape[0])
        self.n_landmarks, self.n_coeffs = n, n_coeffs
        self.register_buffer("mean_landmarks", mean_landmarks.detach().float().clone())
        self.mlp = nn.Sequential(
            nn.Linear(3 * n + 6, hidden),
            nn.SiLU(),
            nn.Linear(hidden, hidden),
            nn.SiLU(),
            nn.Linear(hidden, n_coeffs + 9),
        )
        # Start at the linear camera and the mean shape.
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Regress shape and camera.

        Args:
            x: (B, 3 L) packed landmarks (:func:`network_input`).

        Returns:
            ``(coeffs (B, k), R (B, 3, 3), scale (B,), translation (B, 2))``: the shape and a
            scaled orthographic camera (pixels).
        """
        n, k = self.n_landmarks, self.n_coeffs
        pts = x[:, : 2 * n].reshape(-1, n, 2)
        vis = x[:, 2 * n :, None]
        X = self.mean_landmarks
        R0, s0, t0 = linear_camera(pts, vis, X)
        # Landmarks in millimetres in the camera plane, minus the mean's projection there.
        residual = ((pts - t0[:, None]) / s0[:, None, None] - X @ R0[:, :2].transpose(1, 2)) * vis
        feats = torch.cat([residual.flatten(1), vis.flatten(1), R0[:, :2].flatten(1)], dim=1)
        out = self.mlp(feats)
        eye = torch.eye(3, dtype=out.dtype)
        delta = _orthonormal_rows(out[:, k : k + 3] + eye[0], out[:, k + 3 : k + 6] + eye[1])
        scale = s0 * torch.exp(out[:, k + 6])
        translation = t0 + s0[:, None] * out[:, k + 7 : k + 9]
        return out[:, :k], delta @ R0, scale, translation


class HeadPriorNet(nn.Module):
    """Regressor, head model and camera as one differentiable module.

    Args:
        regressor: a :class:`LandmarkRegressor`.
        model: the head model (``LinearModel``), the decoder; frozen unless its parameters are
            made trainable with ``model.requires_grad_(True)``.
        ids: (L,) vertex indices of the landmarks.
    """

    def __init__(self, regressor: LandmarkRegressor, model: nn.Module, ids: torch.Tensor):
        """Hold the parts (see the class)."""
        super().__init__()
        self.regressor, self.model = regressor, model
        self.register_buffer("ids", ids.clone())

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode heads and reproject their landmarks.

        Args:
            x: (B, 3 L) packed landmarks.

        Returns:
            ``(vertices (B, N, 3) in mm, landmarks (B, L, 2) in pixels)``.
        """
        coeffs, R, scale, translation = self.regressor(x)
        vertices = self.model(coeffs)
        # The scaled orthographic projection of thesis eq. 6.3 (what ScaledOrthographicCamera
        # applies to its own parameters), here with the regressed ones.
        landmarks = scaled_orthographic_projection(vertices[:, self.ids], R, scale, translation)
        return vertices, landmarks

    def onnx_inputs(self) -> dict[str, int]:
        """Name and width of the exported graph's input."""
        return {"landmarks": 3 * int(self.ids.shape[0])}

    def onnx_outputs(self) -> list[str]:
        """Names of the exported graph's outputs."""
        return ["vertices", "landmarks_2d"]


def loss_fn(net: HeadPriorNet, batch: Batch, reprojection_weight: float = 10.0) -> torch.Tensor:
    """Mean squared vertex error plus mean squared reprojection error of the visible landmarks.

    The reprojection term is divided by the squared camera scale, so both terms are in mm²; its
    weight makes the camera, which the shape needs, converge first.

    Args:
        net: the network.
        batch: training views.
        reprojection_weight: weight of the reprojection term.

    Returns:
        The scalar loss.
    """
    vertices, landmarks = net(network_input(batch))
    vertex_term = ((vertices - batch.vertices) ** 2).sum(-1).mean()
    diff = torch.nan_to_num(landmarks - batch.observed, nan=0.0)
    reprojection = ((diff**2).sum(-1) / batch.scale[:, None] ** 2)[batch.visible].mean()
    return vertex_term + reprojection_weight * reprojection


def _param_groups(net: HeadPriorNet, lr: float, decoder_lr: float) -> list[dict]:
    """Split the trainable parameters into Adam groups.

    The regressor learns at ``lr``; each trainable decoder tensor at ``decoder_lr`` times its
    mean magnitude (the mean is in mm, basis entries are ~1/sqrt(N)).
    """
    in_model = {id(p) for p in net.model.parameters()}
    rest = [p for p in net.parameters() if p.requires_grad and id(p) not in in_model]
    groups = [{"params": rest, "lr": lr}]
    for p in net.model.parameters():
        if p.requires_grad:
            groups.append({"params": [p], "lr": decoder_lr * float(p.detach().abs().mean())})
    return groups


def train(
    net: HeadPriorNet,
    truth: nn.Module,
    steps: int,
    batch_size: int,
    lr: float,
    seed: int,
    decoder_lr: float = 1e-3,
) -> float:
    """Train every trainable parameter of ``net`` with Adam on fresh batches (cosine schedule).

    Args:
        net: the network; its trainable parameters are updated in place.
        truth: the population model the training heads come from.
        steps: optimisation steps.
        batch_size: views per step.
        lr: initial learning rate of the regressor.
        seed: seed of the training data.
        decoder_lr: initial step of trainable decoder tensors, relative to their magnitude.

    Returns:
        The mean loss over the last 10% of the steps (mm²).
    """
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(_param_groups(net, lr, decoder_lr))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    tail = []
    for step in range(steps):
        loss = loss_fn(net, make_batch(truth, net.ids, batch_size, gen))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step >= steps - max(1, steps // 10):
            tail.append(float(loss.detach()))
    return float(np.mean(tail))


class Scores(NamedTuple):
    """Accuracy over a test set and time per sample.

    Attributes:
        vertex_mm: (B,) mean vertex distance to the true head per view, millimetres.
        landmark_px: (B,) RMS distance of every landmark (missing ones too) from its noise-free
            position, pixels.
        ms_per_sample: wall-clock time of the batched call divided by B, milliseconds.
    """

    vertex_mm: np.ndarray
    landmark_px: np.ndarray
    ms_per_sample: float

    def line(self, name: str) -> str:
        """One printed line: medians and means over the test views, and the time per sample."""
        v, p = self.vertex_mm, self.landmark_px
        return (
            f"{name:<22} vertex error median {np.median(v):5.2f} mm (mean {v.mean():5.2f}), "
            f"landmarks median {np.median(p):5.2f} px (mean {p.mean():5.2f}), "
            f"{self.ms_per_sample:7.3f} ms per sample"
        )


def _scores(vertices: torch.Tensor, landmarks: torch.Tensor, test: Batch, seconds: float) -> Scores:
    v_err = (vertices - test.vertices).norm(dim=-1).mean(-1)
    p_err = ((landmarks - test.image) ** 2).sum(-1).mean(-1).sqrt()
    n = test.vertices.shape[0]
    return Scores(v_err.double().numpy(), p_err.double().numpy(), 1e3 * seconds / n)


def evaluate_network(net: nn.Module, test: Batch, repeats: int = 3) -> Scores:
    """Score a network (best time of ``repeats`` batched calls).

    Args:
        net: a module mapping packed landmarks to ``(vertices, landmarks)``.
        test: test views.
        repeats: timed calls.

    Returns:
        :class:`Scores`.
    """
    x = network_input(test)
    best = math.inf
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            vertices, landmarks = net(x)
            best = min(best, time.perf_counter() - t0)
    return _scores(vertices, landmarks, test, best)


def evaluate_fit(model: nn.Module, ids: torch.Tensor, test: Batch) -> Scores:
    """Score ``fit_landmarks_2d`` (one batched call, MAP prior at the true noise level).

    Args:
        model: the head model (the network's decoder before any fine-tuning).
        ids: (L,) landmark vertex indices.
        test: test views.

    Returns:
        :class:`Scores`.
    """
    weights = test.visible.to(test.observed.dtype)
    t0 = time.perf_counter()
    fit = fit_landmarks_2d(model, test.observed, ids, weights=weights, prior=NOISE_PX**2)
    seconds = time.perf_counter() - t0
    with torch.no_grad():
        vertices = model(fit.coeffs)
        landmarks = scaled_orthographic_projection(vertices[:, ids], fit.R, fit.s, fit.t)
    return _scores(vertices, landmarks, test, seconds)


def _best_time(fn, x: torch.Tensor, repeats: int) -> float:
    best = math.inf
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(x)
            best = min(best, time.perf_counter() - t0)
    return best


def compile_speedup(
    net: HeadPriorNet,
    test: Batch,
    repeats: int = 20,
    parts: tuple[str, ...] = ("decoder", "network"),
) -> list[str]:
    """Time ``torch.compile`` of the decoder and of the whole network against eager calls.

    Args:
        net: the trained network (frozen decoder).
        test: test views (their batch size is timed).
        repeats: timed calls per variant (best taken).
        parts: which of "decoder" and "network" to compile.

    Returns:
        Printed lines: compile time and speed-up, or why compilation failed.
    """
    x = network_input(test)
    with torch.no_grad():
        coeffs = net.regressor(x)[0]
    lines = []
    for name, module, arg in (("decoder", net.model, coeffs), ("network", net, x)):
        if name not in parts:
            continue
        try:
            compiled = torch.compile(module)
            t0 = time.perf_counter()
            with torch.no_grad():
                out, ref = compiled(arg), module(arg)
            first = time.perf_counter() - t0
            out, ref = (out, ref) if isinstance(out, tuple) else ((out,), (ref,))
            err = max(float((a - b).abs().max()) for a, b in zip(out, ref))
            eager, fast = _best_time(module, arg, repeats), _best_time(compiled, arg, repeats)
        except Exception as exc:  # torch.compile fails in many ways (no compiler, an op, ...)
            lines.append(f"torch.compile {name}: not available ({type(exc).__name__}: {exc})")
            continue
        lines.append(
            f"torch.compile {name}: first call {first:.1f} s, eager {1e3 * eager:.2f} ms, "
            f"compiled {1e3 * fast:.2f} ms per batch of {len(x)}: speed-up {eager / fast:.2f}x "
            f"(max |compiled - eager| {err:.1e})"
        )
    return lines


def export_and_check(net: HeadPriorNet, test: Batch, folder: Path) -> float:
    """Export network + decoder as one ONNX graph and compare onnxruntime with torch.

    Args:
        net: the network.
        test: views to compare on (a batch size other than the traced one).
        folder: where the ``.onnx`` file is written.

    Returns:
        The largest |onnxruntime - torch| of the vertices, millimetres.
    """
    from torchcranio.export import OnnxModel, to_onnx

    x = network_input(test)
    path = to_onnx(net, folder / "head_prior_net.onnx", example_inputs=[x[:4]])
    runner = OnnxModel(path)
    vertices, landmarks = runner(x.numpy())
    with torch.no_grad():
        ref_v, ref_l = net(x)
    err_l = float(np.abs(landmarks - ref_l.numpy()).max())
    print(
        f"ONNX: {path.name}, {path.stat().st_size / 1e6:.1f} MB, inputs {runner.input_names}, "
        f"outputs {runner.output_names}; max |onnxruntime - torch| landmarks {err_l:.1e} px"
    )
    return float(np.abs(vertices - ref_v.numpy()).max())


def main() -> int:
    """Train, compare, fine-tune, compile and export; print the numbers and the check line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI size; skips torch.compile")
    parser.add_argument("--steps", type=int, default=None, help="training steps")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    args = parser.parse_args()
    # Small tensors: one thread avoids hand-off costs (and, on a busy machine, spinning threads).
    torch.set_num_threads(args.threads)
    res, n_heads, steps, n_test = (10, 60, 400, 256) if args.quick else (16, 100, 1500, 1000)
    steps = args.steps or steps
    torch.manual_seed(0)
    t_start = time.perf_counter()

    truth = head_model(n_heads, resolution=res, seed=0, n_components=30)  # the population
    decoder = truth.truncate(10)  # the prior the network (and the fit) work with
    ids = decoder.landmark_indices()
    print(
        f"model ({time.perf_counter() - t_start:.1f} s): {decoder.n_vertices} vertices, "
        f"{decoder.n_components} of {truth.n_components} components, {len(ids)} landmarks; "
        f"noise {NOISE_PX} px, {MISSING:.0%} of the landmarks missing"
    )
    test = make_batch(truth, ids, n_test, torch.Generator().manual_seed(12345))
    net = HeadPriorNet(LandmarkRegressor(decoder.mean[ids], decoder.n_components), decoder, ids)

    t0 = time.perf_counter()
    final = train(net, truth, steps, BATCH, 2e-3, seed=1)
    t_train = time.perf_counter() - t0
    print(
        f"training: {steps} steps of {BATCH} views in {t_train:.1f} s, final loss {final:.2f} mm²"
    )

    with torch.no_grad():
        mean_v = (decoder.mean - test.vertices).norm(dim=-1).mean(-1).numpy()
    ours = evaluate_network(net, test)
    fit = evaluate_fit(copy.deepcopy(decoder), ids, test)
    print(f"{'mean head':<22} vertex error median {np.median(mean_v):5.2f} mm")
    print(ours.line("network"))
    print(fit.line("fit_landmarks_2d"))
    speed = fit.ms_per_sample / ours.ms_per_sample
    print(
        f"network / fit: vertex error {ours.vertex_mm.mean() / fit.vertex_mm.mean():.2f}, "
        f"time per sample {1 / speed:.3f} (the network is {speed:.0f}x faster)"
    )

    # Fine-tuning: the same number of further steps, with the decoder frozen and trainable.
    more = max(steps // 4, 50)
    frozen = copy.deepcopy(net)
    train(frozen, truth, more, BATCH, 5e-4, seed=2)
    tuned = copy.deepcopy(net)
    tuned.model.requires_grad_(True)
    train(tuned, truth, more, BATCH, 5e-4, seed=2)
    tuned.model.requires_grad_(False)
    frozen_s, tuned_s = evaluate_network(frozen, test), evaluate_network(tuned, test)
    moved = float((tuned.model.components - decoder.components).norm() / decoder.components.norm())
    print(
        f"fine-tuning, {more} more steps: frozen decoder {frozen_s.vertex_mm.mean():.3f} mm, "
        f"trainable decoder {tuned_s.vertex_mm.mean():.3f} mm (basis moved by {moved:.1%})"
    )

    if args.quick:
        print("torch.compile: skipped by --quick (the first compilation takes about a minute)")
    else:
        for line in compile_speedup(net, test):
            print(line)

    folder = Path(tempfile.mkdtemp(prefix="head-prior-net-"))
    try:
        onnx_err = export_and_check(net, test, folder)
    finally:
        shutil.rmtree(folder)
    print(f"ONNX: max |onnxruntime - torch| vertices {onnx_err:.1e} mm")
    print(f"total {time.perf_counter() - t_start:.1f} s")

    # Thresholds: the README's numbers, with room for the smaller --quick training.
    ok = (
        ours.vertex_mm.mean() < 0.85 * mean_v.mean()  # the network learnt shape from landmarks
        and ours.vertex_mm.mean() < 1.1 * fit.vertex_mm.mean()
        and np.median(ours.landmark_px) < (2.5 if args.quick else 2.0) * np.median(fit.landmark_px)
        and speed > 3  # one batched forward pass against an iterative fit
        and tuned_s.vertex_mm.mean() < 1.01 * frozen_s.vertex_mm.mean()  # no worse than frozen
        and moved > 0
        and onnx_err < 1e-3  # mm, float32 on heads of ~100 mm
    )
    print(f"check: head_prior_network {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
