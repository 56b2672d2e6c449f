"""Texture (thesis §4.5, Table 4.2): per-vertex colour vs UV map, and the speed of both paths.

1. Table 4.2 over 20 fresh synthetic scans (subjects of seeds no test uses): each scan's raw
   render (its own texture atlas) is the reference; the registered template rendered from the
   same cameras with (a) per-vertex colours and (b) the UV map is compared with it by SSIM and
   MS-SSIM (kornia), inside the scan's silhouette less a 3-pixel band. The registration is the
   ground-truth correspondence (the subject posed into the scan frame), so the numbers measure
   the texture transfer alone. The true-colour error (mean absolute RGB error in [0, 1] against
   the synthetic albedo) is given for both: at the vertices, and over the UV map's pixels.
2. UV transfer at 1024² on a resolution-30 template (17 k triangles), OpenCV ``remap`` and
   torch ``grid_sample`` in the same run: cold (the layout's rasterisation included) and warm.
3. ``render(texture=, uv=)`` vs ``render(colors=)`` at 512² for a 10 k-triangle mesh.

``--registered N`` adds N scans registered by :func:`torchcranio.register` (landmarks, ICPD)
instead of the ground truth, so registration error enters the numbers.

Run: ``python benchmarks/texture.py [--scans 20] [--registered 5] [--json out.json]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _timing import median_time  # noqa: E402

from torchcranio.rendering import render  # noqa: E402
from torchcranio.synthetic import head_template, population, scan  # noqa: E402
from torchcranio.texture import (  # noqa: E402
    rasterise_layout,
    template_uv_layout,
    transfer_uv_map,
    transfer_vertex_colors,
)

VIEWS = ("front", "left", "right", "three_quarter")


def _images(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a).permute(2, 0, 1)[None].float() / 255.0


def _scores(ref: np.ndarray, img: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    from kornia.losses import MS_SSIMLoss
    from kornia.metrics import ssim

    # Crop to the silhouette's box (plus the widest filter's reach): the same scores, less work.
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    r0, r1 = max(rows[0] - 20, 0), rows[-1] + 21
    c0, c1 = max(cols[0] - 20, 0), cols[-1] + 21
    ref, img, mask = ref[r0:r1, c0:c1], img[r0:r1, c0:c1], mask[r0:r1, c0:c1]
    a, b = _images(ref), _images(img)
    s = ssim(a, b, 11)[0].mean(0).numpy()
    # kornia's MS-SSIM map (one Gaussian per scale at full resolution) is 1 - this loss.
    ms = 1.0 - MS_SSIMLoss(alpha=1.0, compensation=1.0, reduction="none")(a, b)[0].numpy()
    return float(s[mask].mean()), float(ms[mask].mean())


def _true_uv(layout, size: int, field, template) -> tuple[np.ndarray, np.ndarray]:
    pix, tri, bary = rasterise_layout(layout, size)
    rest = template.vertices.numpy()[template.triangles.numpy()[tri.numpy()]]
    pts = (rest * bary.double().numpy()[:, :, None]).sum(1)
    return pix.numpy(), field(pts)


def _registered(pop, i: int, s) -> torch.Tensor:
    """The template registered to the scan by ``register`` (landmarks, then ICPD)."""
    from torchcranio.registration.register import register

    t = pop.template
    res = register(t, s, template_landmarks=dict(t.landmarks), scan_landmarks=s.landmarks)
    return res.vertices.detach().double()


def table_4_2(
    n: int, resolution: int, atlas: int, uv_size: int, render_size: int, registered: bool = False
) -> dict:
    import cv2

    pop = population(n, seed=9001, resolution=resolution)
    layout = template_uv_layout(pop.template)
    rows = {"vertex": {"ssim": [], "ms_ssim": []}, "uv": {"ssim": [], "ms_ssim": []}}
    colour_err = {"vertex": [], "uv": []}
    for i in range(n):
        s = scan(pop.vertices[i], seed=9100 + i, albedo=pop.albedo_fields[i], atlas_size=atlas)
        reg = pop.vertices[i] @ s.rotation.T + s.translation
        if registered:
            reg = _registered(pop, i, s)
        vc = transfer_vertex_colors(reg, s, source="atlas")
        uv_map = transfer_uv_map(reg, s, layout, uv_size)
        image, uv = s.atlas.tiled()
        for view in VIEWS:
            kw = {"view": view, "size": render_size, "ambient": 1.0, "background": (0, 0, 0)}
            ref = render(s.vertices, s.triangles, texture=image, uv=uv, **kw)
            by_uv = render(reg, pop.triangles, texture=uv_map.image, uv=layout.uv, **kw)
            by_vertex = render(reg, pop.triangles, colors=vc, **kw)
            inside = (ref.max(-1) > 0).astype(np.uint8)
            mask = cv2.erode(inside, np.ones((7, 7), np.uint8)) > 0
            for name, img in (("vertex", by_vertex), ("uv", by_uv)):
                a, b = _scores(ref, img, mask)
                rows[name]["ssim"].append(a)
                rows[name]["ms_ssim"].append(b)
        colour_err["vertex"].append(float((vc - pop.albedo[i]).abs().mean()))
        pix, truth = _true_uv(layout, uv_size, pop.albedo_fields[i], pop.template)
        got = uv_map.image.reshape(-1, 3).numpy()[pix]
        colour_err["uv"].append(float(np.abs(got - truth).mean()))
    out = {}
    for name in rows:
        out[name] = {
            k: {"mean": statistics.mean(v), "sd": statistics.stdev(v)}
            for k, v in rows[name].items()
        }
        e = colour_err[name]
        out[name]["true_colour_error"] = {"mean": statistics.mean(e), "sd": statistics.stdev(e)}
    out["settings"] = {
        "scans": n,
        "template_resolution": resolution,
        "atlas_size": atlas,
        "uv_size": uv_size,
        "render_size": render_size,
        "views": list(VIEWS),
        "correspondence": "register() (ICPD)" if registered else "ground truth",
    }
    return out


def uv_speed(repeats: int) -> dict:
    pop = population(1, seed=9500, resolution=30)
    s = scan(pop.vertices[0], seed=9501, albedo=pop.albedo_fields[0], atlas_size=512)
    reg = pop.vertices[0] @ s.rotation.T + s.translation
    out = {"triangles": int(pop.triangles.shape[0])}
    for backend in ("opencv", "torch"):
        layout = template_uv_layout(pop.template)
        t0 = time.perf_counter()
        transfer_uv_map(reg, s, layout, 1024, backend=backend)
        out[f"{backend}_cold_s"] = time.perf_counter() - t0
        out[f"{backend}_warm_s"] = median_time(
            lambda b=backend, lay=layout: transfer_uv_map(reg, s, lay, 1024, backend=b), repeats
        )
    out["torch_over_opencv"] = out["torch_warm_s"] / out["opencv_warm_s"]
    # The lookups alone: a 1024² map's worth of bilinear samples from the atlas.
    from torchcranio.texture import sample_atlas

    rng = np.random.default_rng(0)
    n = 1024 * 1024 // 2
    view = rng.integers(0, s.atlas.n_views, n)
    uv = rng.random((n, 2))
    for backend in ("opencv", "torch"):
        out[f"lookup_{backend}_s"] = median_time(
            lambda b=backend: sample_atlas(s.atlas, view, uv, backend=b), repeats
        )
    out["lookup_torch_over_opencv"] = out["lookup_torch_s"] / out["lookup_opencv_s"]
    return out


def render_speed(repeats: int) -> dict:
    t = head_template(24)  # about 10 k triangles
    layout = template_uv_layout(t)
    texture = torch.rand(1024, 1024, 3)
    colors = torch.rand(t.n_vertices, 3)
    with_tex = median_time(
        lambda: render(t.vertices, t.triangles, texture=texture, uv=layout.uv, size=512), repeats
    )
    with_col = median_time(
        lambda: render(t.vertices, t.triangles, colors=colors, size=512), repeats
    )
    return {
        "triangles": int(t.triangles.shape[0]),
        "texture_s": with_tex,
        "colors_s": with_col,
        "ratio": with_tex / with_col,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--scans", type=int, default=20)
    parser.add_argument("--resolution", type=int, default=30)
    parser.add_argument("--atlas", type=int, default=512)
    parser.add_argument("--uv-size", type=int, default=1024)
    parser.add_argument("--render-size", type=int, default=384)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", default=None)
    parser.add_argument(
        "--registered", type=int, default=0, help="also evaluate N scans registered by register()"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"load average: {os.getloadavg()}")
    speed = uv_speed(args.repeats)
    print(
        f"UV transfer 1024², {speed['triangles']} triangles: opencv {speed['opencv_warm_s']:.3f} s "
        f"(cold {speed['opencv_cold_s']:.3f}), torch {speed['torch_warm_s']:.3f} s (cold "
        f"{speed['torch_cold_s']:.3f}); torch / opencv = {speed['torch_over_opencv']:.2f}; "
        f"lookups alone: opencv {speed['lookup_opencv_s']:.3f} s, torch "
        f"{speed['lookup_torch_s']:.3f} s (ratio {speed['lookup_torch_over_opencv']:.2f})"
    )
    rs = render_speed(args.repeats)
    print(
        f"render 512², {rs['triangles']} triangles: texture {rs['texture_s']:.3f} s, colours "
        f"{rs['colors_s']:.3f} s (ratio {rs['ratio']:.2f})"
    )
    sizes = (args.resolution, args.atlas, args.uv_size, args.render_size)
    tables = {"ground truth": table_4_2(args.scans, *sizes)}
    if args.registered:
        tables["register()"] = table_4_2(args.registered, *sizes, registered=True)
    print("| correspondence | texture | SSIM | MS-SSIM | true-colour error |")
    print("|---|---|---|---|---|")
    for corr, table in tables.items():
        for name, label in (("vertex", "per-vertex colour"), ("uv", "UV texture map")):
            r = table[name]
            print(
                f"| {corr} ({table['settings']['scans']} scans) | {label} | "
                f"{r['ssim']['mean']:.4f} ± {r['ssim']['sd']:.4f} | "
                f"{r['ms_ssim']['mean']:.4f} ± {r['ms_ssim']['sd']:.4f} | "
                f"{r['true_colour_error']['mean']:.4f} ± {r['true_colour_error']['sd']:.4f} |"
            )
    print(f"load average: {os.getloadavg()}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"uv_speed": speed, "render_speed": rs, "table_4_2": tables}, fh, indent=1)


if __name__ == "__main__":
    main()
