"""A symmetry-factored head model: symmetric and asymmetric modes apart (thesis §5.4).

Heads with natural asymmetries (head roll, nose bend, plagiocephaly) give a model whose
symmetric part is exactly mirror-symmetric and whose asymmetric part holds the rest; the
asymmetry of a new head is then measured per vertex.

    python examples/symmetry_factored.py --quick
"""

from __future__ import annotations

import argparse
import sys

import torch

import torchcranio
from torchcranio.symmetry.topology import reflect
from torchcranio.synthetic import population

# README (Examples): with --quick, the asymmetric share of the variance (%) and the new head's
# mean per-vertex asymmetry (mm); the check allows 25 % either way. Symmetric samples are their
# own mirror image to round-off (1e-4 mm allowed).
README_QUICK = {"asymmetric_share_pct": 6.5, "mean_asymmetry_mm": 7.09}
MARGIN = 1.25


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer, coarser heads")
    args = parser.parse_args()
    res, n = (10, 20) if args.quick else (20, 80)

    pop = population(n + 1, seed=2, resolution=res, asymmetry=2.0)
    tpl = pop.template
    model = torchcranio.build_symmetry_factored_model(
        pop.vertices[:n], tpl.sym, pop.triangles, n_symmetric=8, n_asymmetric=6
    )
    meta = model.metadata if hasattr(model, "metadata") else {}
    b = torch.randn(3, model.n_symmetric, generator=torch.Generator().manual_seed(0))
    sym_heads = model.symmetric(b.to(model.dtype))
    # A symmetric head equals its own mirror image (reflection in x = 0 with the permutation).
    mirror_gap = float((reflect(sym_heads, tpl.sym) - sym_heads).abs().max())
    asym = model.asymmetry(pop.vertices[n].to(model.dtype))
    print(f"modes: {model.n_symmetric} symmetric, {model.n_asymmetric} asymmetric")
    if "symmetric_variance" in meta:
        share = meta["asymmetric_variance"] / meta["total_variance"]
        print(f"asymmetric share of the variance: {100 * share:.1f} %")
    print(f"symmetric samples: largest gap to their mirror image {mirror_gap:.1e} mm")
    print(f"new head: mean asymmetry {float(asym.mean()):.2f} mm, max {float(asym.max()):.2f} mm")
    ok = mirror_gap < 1e-4 and float(asym.mean()) > 0
    if args.quick and "symmetric_variance" in meta:
        share_pct = 100 * meta["asymmetric_variance"] / meta["total_variance"]
        for value, ref in (
            (share_pct, README_QUICK["asymmetric_share_pct"]),
            (float(asym.mean()), README_QUICK["mean_asymmetry_mm"]),
        ):
            ok = ok and ref / MARGIN <= value <= ref * MARGIN
        print(
            f"README (--quick): asymmetric share {README_QUICK['asymmetric_share_pct']} %, mean "
            f"asymmetry {README_QUICK['mean_asymmetry_mm']} mm (±25 % allowed)"
        )
    else:
        print("README figures are for --quick; this run checks only the basic properties")
    print(f"check: symmetry_factored {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
