"""The template head's two styles side by side: build time, size, proportions and a picture.

    python benchmarks/template_figure.py            # resolution 30, writes the README figure
    python benchmarks/template_figure.py --resolution 16 --out /tmp/styles.png

Builds ``head_template(style="classic")`` (the default) and ``style="detailed"`` in the same
run (each several times, the cache cleared in between; median and best seconds and the ratio),
prints their vertex counts, median edge lengths on the face and on the cranium, and the
anthropometric distances between landmarks against the adult means of Farkas (1994) listed in
``../shared/data/anthropometry.md``; writes docs/images/template_styles.png (front, profile,
three-quarter and back views, classic above, detailed below).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _figures import save_small_png

from torchcranio.rendering import image_grid, render
from torchcranio.synthetic import template as template_module
from torchcranio.synthetic.template import head_template

# (measure, landmark a, landmark b, women's mean, men's mean), millimetres.
FARKAS = [
    ("head length", "glabella", "opisthocranion", 188, 197),
    ("head breadth", "eurion_l", "eurion_r", 145, 152),
    ("face height", "nasion", "gnathion", 111, 121),
    ("nose height", "nasion", "subnasale", 51, 55),
    ("nose breadth", "alare_l", "alare_r", 31, 35),
    ("nasal tip protrusion", "subnasale", "pronasale", 19, 20),
    ("intercanthal width", "endocanthion_l", "endocanthion_r", 32, 33),
    ("biocular width", "exocanthion_l", "exocanthion_r", 88, 91),
    ("mouth width", "cheilion_l", "cheilion_r", 50, 54),
    ("ear length", "superaurale_l", "subaurale_l", 59, 63),
]


def _time_build(resolution: int, style: str, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        template_module._build.cache_clear()
        start = time.perf_counter()
        head_template(resolution, style=style)
        out.append(time.perf_counter() - start)
    return out


def _edge_medians(t) -> tuple[float, float]:
    v, f = t.vertices.numpy(), t.triangles.numpy()
    e = np.unique(np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    length = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    lab = t.region_of().numpy()[e[:, 0]]
    return float(np.median(length[lab == 1])), float(np.median(length[lab == 0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default="docs/images/template_styles.png")
    args = ap.parse_args()

    times = {s: _time_build(args.resolution, s, args.repeats) for s in ("classic", "detailed")}
    for s, ts in times.items():
        print(f"{s:9s} build: median {statistics.median(ts):.2f} s, best {min(ts):.2f} s")
    ratio = statistics.median(times["detailed"]) / statistics.median(times["classic"])
    print(f"detailed / classic build time (medians): {ratio:.2f}")

    heads = {s: head_template(args.resolution, style=s) for s in ("classic", "detailed")}
    for s, t in heads.items():
        face, cranium = _edge_medians(t)
        print(
            f"{s:9s} {t.n_vertices} vertices; median edge: face {face:.2f} mm, "
            f"cranium {cranium:.2f} mm"
        )
    print(f"\n{'measure':22s} {'classic':>8s} {'detailed':>9s}   women / men (Farkas 1994)")
    for name, a, b, women, men in FARKAS:
        row = []
        for t in heads.values():
            row.append(
                float(np.linalg.norm(t.vertices[t.landmarks[a]] - t.vertices[t.landmarks[b]]))
            )
        print(f"{name:22s} {row[0]:8.1f} {row[1]:9.1f}   {women} / {men}")

    views = ["front", "side", "three_quarter", "back"]
    rows = [
        [render(t.vertices, t.triangles, view=w, size=300) for w in views] for t in heads.values()
    ]
    print("wrote", save_small_png(image_grid(rows), args.out))


if __name__ == "__main__":
    main()
