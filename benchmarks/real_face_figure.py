"""README figure: a real face coloured by its distance to the registered template surface.

One facefuns composite (``../shared/data/real/``, skipped when absent) is registered
landmark-free as in ``benchmarks/real_faces.py`` (the face part of the synthetic template,
``cpd_lb`` + the fine stage). Each scan point's distance to the registered surface
(:func:`torchcranio.metrics.scan_to_surface_error`) colours the scan, rendered with
:func:`torchcranio.render` from the front and from a three-quarter view; points whose closest
point is on the template's rim or on a part the scan does not support are grey (they are left
out of the numbers). The numbers are printed for the README.

    python benchmarks/real_face_figure.py [--face m18] [--out docs/images/real_face_distance.png]
"""

from __future__ import annotations

import argparse
import importlib.util
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent


def _bench():
    spec = importlib.util.spec_from_file_location("real_faces", HERE / "real_faces.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main() -> None:
    """Register one face, render it coloured by distance, print the numbers."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--face", default="m18")
    parser.add_argument("--vmax", type=float, default=2.0, help="top of the colour scale, mm")
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--fill", default="template", help="register's fill: template or none")
    parser.add_argument("--out", default=str(HERE.parent / "docs/images/real_face_distance.png"))
    args = parser.parse_args()
    from _figures import save_small_png

    from torchcranio.metrics import scan_to_surface_error
    from torchcranio.rendering import add_colorbar, image_grid, render, scalar_colors

    bench = _bench()
    if not bench.DATA.exists():
        raise SystemExit(f"no real faces at {bench.DATA}")
    torch.set_num_threads(1)  # small solves: threads only contend on a loaded machine
    faces = bench.load_faces()
    v, t, lms = bench.face_template(24)
    tip = lms["pronasale"]
    scan_v, scan_f = faces[args.face], faces["triangles"]
    fill = None if args.fill == "none" else args.fill
    res, seconds = bench.register_face(v, t, tip, scan_v, scan_f, "cpd_lb", 15.0, fill=fill)
    _, pts, tri = bench.crop_scan(v, tip, scan_v, scan_f, 15.0)
    err = scan_to_surface_error(pts, res.vertices, t, observed=res.observed)
    d, ok = err.distance, err.counted
    colors = scalar_colors(d.clamp(max=args.vmax), vmin=0.0, vmax=args.vmax)
    colors[~ok.numpy()] = 0.75
    views = [render(pts, tri, view=view, colors=colors, size=args.size)
             for view in ("front", "three_quarter")]  # fmt: skip
    img = add_colorbar(image_grid([views]), 0.0, args.vmax, label="mm")
    path = save_small_png(img, args.out)
    e = d[ok]
    q = res.qc
    print(f"{args.face}: {pts.shape[0]} scan points, {100 * float(ok.double().mean()):.0f} % "
          f"counted; scan → registered surface median {float(e.median()):.2f} mm, "
          f"p95 {float(e.quantile(0.95)):.2f} mm, max {float(e.max()):.2f} mm; template → scan "
          f"p95 {q['template_to_scan_p95']:.2f} mm; {seconds:.1f} s; wrote {path}")  # fmt: skip
    print(
        f"share of counted points within 1 mm: {100 * float((e <= 1).double().mean()):.1f} %; "
        f"within 2 mm: {100 * float((e <= 2).double().mean()):.1f} %"
    )


if __name__ == "__main__":
    main()
