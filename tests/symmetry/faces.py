"""A small synthetic face population with known symmetric and asymmetric modes, for tests.

A height-field face patch on a (n × n) grid, mirror-symmetric in topology (column c ↔ n−1−c)
and in shape, with a nose ridge. Subjects are the mean plus random combinations of smooth
symmetric fields and of known antisymmetric (asymmetric) fields, a small random rigid motion and
a little isotropic noise. Everything is seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Faces:
    mean: torch.Tensor  # (N, 3) exactly symmetric
    triangles: torch.Tensor  # (F, 3)
    sym: torch.Tensor  # (N,)
    vertices: torch.Tensor  # (S, N, 3) subjects
    sym_dirs: torch.Tensor  # (ks, N, 3) generating symmetric directions (unit norm)
    asym_dirs: torch.Tensor  # (ka, N, 3) generating asymmetric directions (unit norm)
    sym_coeffs: torch.Tensor  # (S, ks) mm
    asym_coeffs: torch.Tensor  # (S, ka) mm
    nose: torch.Tensor  # vertex ids of the nose region


def grid_face(n: int = 21, half: float = 40.0):
    xs = np.linspace(-half, half, n)
    x, y = np.meshgrid(xs, xs)  # rows: y, columns: x
    ridge = np.exp(-((x / 8.0) ** 2)) * np.clip((y + 30.0) / 55.0, 0.0, 1.0)
    z = 22.0 * ridge * (y < 25) + 22.0 * np.exp(-((x / 8.0) ** 2)) * np.exp(
        -(((y - 25.0) / 6.0) ** 2)
    ) * (y >= 25)
    z = z + 0.004 * (x**2 + y**2) * -1.0
    v = np.stack([x, y, z], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    tri = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, cc, d = idx[r, c], idx[r, c + 1], idx[r + 1, c], idx[r + 1, c + 1]
            # Mirror-symmetric triangulation (diagonals flip at the midline), counter-clockwise
            # seen from +z (the front).
            if c < (n - 1) // 2:
                tri += [[a, b, d], [a, d, cc]]
            else:
                tri += [[a, b, cc], [b, d, cc]]
    sym = idx[:, ::-1].reshape(-1)
    return torch.tensor(v), torch.tensor(tri), torch.tensor(sym.copy())


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a)


def make_faces(n_subjects: int = 40, n: int = 21, seed: int = 0, noise: float = 0.02) -> Faces:
    rng = np.random.default_rng(seed)
    mean, tri, sym = grid_face(n)
    v = mean.numpy()
    x, y = v[:, 0], v[:, 1]
    nose_w = np.exp(-((x / 10.0) ** 2)) * np.exp(-(((y - 5.0) / 25.0) ** 2))
    # Symmetric directions: even fields in x for (y, z), odd for x.
    sym_dirs = np.stack(
        [
            np.stack([0.0 * x, 0.0 * y, np.exp(-((x / 20.0) ** 2 + (y / 20.0) ** 2))], 1),
            np.stack([x / 40.0, 0.0 * y, 0.0 * x], 1),  # width
            np.stack([0.0 * x, y / 40.0, 0.0 * x], 1),  # height
            np.stack([0.0 * x, 0.0 * y, nose_w], 1),  # nose prominence
            np.stack([x * nose_w / 10.0, 0.0 * y, 0.0 * x], 1),  # nose width
        ]
    )
    # Asymmetric directions: x even / (y, z) odd in x, not rigid motions.
    asym_dirs = np.stack(
        [
            np.stack([nose_w, 0.0 * y, 0.0 * x], 1),  # nose shifted sideways
            np.stack([0.0 * x, 0.0 * y, (x / 40.0) * np.exp(-(((y + 20.0) / 15.0) ** 2))], 1),
            np.stack([0.0 * x, (x / 40.0) * np.exp(-(((y - 20.0) / 15.0) ** 2)), 0.0 * x], 1),
        ]
    )
    sym_dirs = np.stack([_unit(d) for d in sym_dirs])
    asym_dirs = np.stack([_unit(d) for d in asym_dirs])
    ks, ka = len(sym_dirs), len(asym_dirs)
    sd_sym = np.array([60.0, 40.0, 30.0, 20.0, 12.0])
    sd_asym = np.array([8.0, 5.0, 3.0])
    bs = rng.standard_normal((n_subjects, ks)) * sd_sym
    ba = rng.standard_normal((n_subjects, ka)) * sd_asym
    shapes = v + np.einsum("sk,knd->snd", bs, sym_dirs) + np.einsum("sk,knd->snd", ba, asym_dirs)
    shapes = shapes + noise * rng.standard_normal(shapes.shape)
    # A small rigid motion per subject.
    out = np.empty_like(shapes)
    for k in range(n_subjects):
        w = rng.standard_normal(3) * 0.05
        kx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        r, _ = np.linalg.qr(np.eye(3) + kx)
        r = r * np.sign(np.diag(r))
        out[k] = shapes[k] @ r.T + rng.standard_normal(3) * 2.0
    nose = np.where((np.abs(x) < 15) & (y > -20) & (y < 35))[0]
    return Faces(
        mean,
        tri,
        sym,
        torch.tensor(out),
        torch.tensor(sym_dirs),
        torch.tensor(asym_dirs),
        torch.tensor(bs),
        torch.tensor(ba),
        torch.tensor(nose),
    )
