"""Rendering benchmark: torchcranio's z-buffer renderer against matplotlib's Agg painter.

The peer is Poly3DCollection with per-face shading, the usual headless way to picture a mesh in
Python; the meshes are template heads of increasing size. Prints one table: case | ours | peer |
ratio.

    python benchmarks/rendering.py [--quick]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from _timing import median_time


def _matplotlib_render(v: np.ndarray, f: np.ndarray, size: int) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(size / 100, size / 100), dpi=100)
    ax = fig.add_axes([0, 0, 1, 1], projection="3d")
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    shade = 0.25 + 0.75 * np.clip(n @ np.array([0.0, 0.0, 1.0]), 0, 1)
    coll = Poly3DCollection(tri, facecolors=np.c_[shade, shade, shade], linewidths=0)
    ax.add_collection3d(coll)
    lo, hi = v.min(0), v.max(0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.view_init(elev=90, azim=-90)
    ax.set_axis_off()
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[:, :, :3].copy()
    plt.close(fig)
    return img


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, fewer cases")
    args = parser.parse_args()
    # Single-threaded, like the matplotlib baseline (and robust on a shared, loaded machine).
    torch.set_num_threads(1)
    from torchcranio.rendering import render
    from torchcranio.synthetic import head_template

    repeats = 3 if args.quick else 7
    cases = [(22, 512)] if args.quick else [(16, 256), (22, 512), (30, 512), (30, 1024)]
    rows = []
    for res, size in cases:
        t = head_template(res)
        v, f = t.vertices, t.triangles
        render(v, f, size=size)  # warm-up
        ours = median_time(lambda v=v, f=f, size=size: render(v, f, size=size), repeats)
        peer = median_time(
            lambda v=v, f=f, size=size: _matplotlib_render(v.numpy(), f.numpy(), size),
            max(1, repeats // 2),
        )
        rows.append((f"{f.shape[0]} triangles @ {size}x{size}", ours, peer))
    print("| case | ours (s) | matplotlib Agg (s) | ratio (peer / ours) |")
    print("|---|---|---|---|")
    for name, ours, peer in rows:
        print(f"| {name} | {ours:.3f} | {peer:.3f} | {peer / ours:.1f}x |")


if __name__ == "__main__":
    main()
