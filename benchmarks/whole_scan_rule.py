"""Whole or partial: the numbers behind ``register``'s whole-scan rule, per kind of scan.

For each subject (population seeds, default 5000-5009) and kind of synthetic scan (whole head;
whole head with ``holes`` top, chin, ears or all three; ``partial`` left, right, front, back;
face-only), the template is placed by the landmark similarity (12 landmarks, the five a face
scanner gives for face-only scans) and the coarse support mask is taken
(``registration.partial.support_mask``). Printed per scan: the fraction of supported vertices
(the former rule: whole at 0.95 or more), the supported area fraction, and
``partial.unsupported_area`` (the rule: whole below ``register._WHOLE_SCAN_FAR_AREA``); then per
kind the range over subjects and the verdict.

With ``--register``, the whole scans and those with holes are also registered (``cpd_lb``, fine
stage, 12 landmarks) once on each path (the coarse and fine stages over every vertex, or over
the supported ones only); printed are the median true correspondence error of each (at the
scan's points) and the median distance of the unsupported vertices (the gaps) to their true
positions.

    python benchmarks/whole_scan_rule.py [--resolution 12] [--seeds 5000-5009] [--register]
"""

from __future__ import annotations

import argparse
import importlib
import statistics

import torch

from torchcranio.metrics.correspondence import true_correspondence_error
from torchcranio.registration import register
from torchcranio.registration.partial import support_mask, unsupported_area
from torchcranio.synthetic import LANDMARK_NAMES, population
from torchcranio.synthetic.scan import scan as make_scan

FACE5 = ("exocanthion_l", "exocanthion_r", "endocanthion_l", "endocanthion_r", "pronasale")
KINDS = {
    "whole": {},
    "holes top": {"holes": ("top",)},
    "holes chin": {"holes": ("chin",)},
    "holes ears": {"holes": ("ears",)},
    "holes all three": {"holes": ("top", "chin", "ears")},
    "half left": {"partial": "left"},
    "half right": {"partial": "right"},
    "half front": {"partial": "front"},
    "half back": {"partial": "back"},
    "face only": {"partial": "face"},
}


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def _errors(res, tpl, sc, truth: torch.Tensor, gap: torch.Tensor) -> tuple[float, float]:
    """Median TCE (at the scan's points) and median distance to the true vertex in the gaps."""
    e = true_correspondence_error(
        res.vertices, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    d = (res.vertices - truth.to(res.vertices.dtype)).norm(dim=1)
    return float(e.median()), float(d[gap].median()) if bool(gap.any()) else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--resolution", type=int, default=12)
    ap.add_argument("--seeds", default="5000-5009")
    ap.add_argument("--register", action="store_true", help="TCE on each path (whole, holes)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rg = importlib.import_module("torchcranio.registration.register")
    limit = rg._WHOLE_SCAN_FAR_AREA
    rows: dict[str, list[tuple[float, float, float]]] = {k: [] for k in KINDS}
    regs: dict[str, list[list[tuple[float, float]]]] = {}
    for seed in _seeds(args.seeds):
        pop = population(1, seed=seed, resolution=args.resolution)
        tpl = pop.template
        for kind, kw in KINDS.items():
            sc = make_scan(pop.vertices[0], seed=0, template=tpl, atlas_size=0, **kw)
            names = FACE5 if kind == "face only" else LANDMARK_NAMES[:12]
            ids = torch.tensor([tpl.landmarks[n] for n in names])
            lm = torch.stack([sc.landmarks[n] for n in names])
            R, s, t = rg._similarity(tpl.vertices, ids, lm)
            aligned = (s * tpl.vertices @ R.T + t).double()
            m = support_mask(aligned, tpl.triangles, sc.vertices, sc.triangles)
            v_area = torch.zeros(tpl.n_vertices, dtype=torch.float64)
            tri = aligned[tpl.triangles]
            f_area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]).norm(dim=1)
            v_area.index_add_(0, tpl.triangles.reshape(-1), (f_area / 6).repeat_interleave(3))
            row = (
                float(m.double().mean()),
                float(v_area[m].sum() / v_area.sum()),
                unsupported_area(aligned, tpl.triangles, m),
            )
            rows[kind].append(row)
            line = (
                f"{args.resolution} {tpl.n_vertices} {seed} {kind:16s} vertices {row[0]:.4f} "
                f"area {row[1]:.4f} far area {row[2]:.4f}"
            )
            if args.register and kind.startswith(("whole", "holes")):
                # The subject's own vertices in the scan's frame: the truth where the scan has no
                # data (the gaps: the vertices unsupported after the alignment).
                truth = pop.vertices[0].double() @ sc.rotation.double().T + sc.translation.double()
                err = []
                for whole in (True, False):  # the rule overridden for the comparison
                    rg._WHOLE_SCAN_FAR_AREA = 2.0 if whole else -1.0
                    res = register(tpl, sc, ids, lm, method="cpd_lb", fine=True)
                    err.append(_errors(res, tpl, sc, truth, ~m))
                rg._WHOLE_SCAN_FAR_AREA = limit
                line += (
                    f"  as whole: TCE {err[0][0]:.2f}, gaps {err[0][1]:.2f}; as partial: TCE "
                    f"{err[1][0]:.2f}, gaps {err[1][1]:.2f}"
                )
                regs.setdefault(kind, []).append(err)
            print(line, flush=True)
    print(f"\nresolution {args.resolution}, seeds {args.seeds}; range over subjects")
    print("| scan | supported vertices | supported area | far unsupported area | rule says |")
    print("|---|---|---|---|---|")
    for kind, vals in rows.items():
        cols = [f"{min(c):.3f}-{max(c):.3f}" for c in zip(*vals)]
        whole = sum(v[2] < limit for v in vals)
        print(f"| {kind} | " + " | ".join(cols) + f" | whole {whole}/{len(vals)} |")

    if regs:
        print("\nmedian over subjects (mm): TCE at the scan's points; in the gaps, the distance")
        print("of the unsupported vertices to their true positions")
        print("| scan | TCE as whole | as partial | gaps as whole | as partial | whole better |")
        print("|---|---|---|---|---|---|")
        for kind, errs in regs.items():
            cols = [statistics.median(e[p][q] for e in errs) for q in (0, 1) for p in (0, 1)]
            better = sum(e[0][0] < e[1][0] for e in errs)
            cells = " | ".join(f"{c:.2f}" for c in cols)
            print(f"| {kind} | {cells} | {better}/{len(errs)} (TCE) |")


if __name__ == "__main__":
    main()
