"""Register the template to one simulated scan (dense correspondence, thesis §4.3).

The scan has its own triangulation, pose, noise and a hole at the top; the template is placed by
its landmarks and deformed onto the scan by ``torchcranio.registration.register``. Because the
scan is simulated, the true position of every template vertex on it is known.

    python examples/register_scan.py --quick [--method cpd_lb|icpd|sacpd_lb]

The check compares the median true correspondence error (each scan point's true place on the
registered template against the point; thesis §4.7.1) with the README's figures for this
example, per method and resolution (8 302 vertices, or 1 423 with ``--quick``), with a 25 %
margin like every example.
"""

from __future__ import annotations

import argparse
import sys

import torch

from torchcranio.metrics import true_correspondence_error
from torchcranio.registration.register import register
from torchcranio.synthetic import head_template, population, scan

# Median true correspondence error (mm) of this example, as the README states it: (full, --quick).
README_TCE_MM = {"cpd_lb": (1.14, 1.29), "icpd": (1.20, 1.30), "sacpd_lb": (1.12, 1.29)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a coarse template")
    parser.add_argument("--method", default="cpd_lb", choices=("cpd_lb", "icpd", "sacpd_lb"))
    args = parser.parse_args()
    res = 12 if args.quick else 30
    torch.set_num_threads(1)  # one registration: extra threads cost more than they give on CPU

    tpl = head_template(res)
    head = population(1, seed=4, resolution=res).vertices[0]
    s = scan(head, seed=2, noise=0.3, holes=("top",), density=res + 4)
    result = register(tpl, s, method=args.method)
    tce = true_correspondence_error(
        result.vertices, tpl.triangles, s.vertices, s.source_triangle, s.source_barycentric
    )
    tce = tce[torch.isfinite(tce)]  # outliers have no true place
    print(f"template {tpl.n_vertices} vertices, scan {s.vertices.shape[0]} vertices")
    print(result.summary())
    stated = README_TCE_MM[args.method][1 if args.quick else 0]
    limit = 1.25 * stated
    median = float(tce.median())
    print(
        f"true correspondence error: mean {float(tce.mean()):.2f} mm, median {median:.2f} mm "
        f"(limit {limit:.2f} mm: README {stated} mm, {tpl.n_vertices} vertices)"
    )
    ok = (
        bool(torch.isfinite(result.vertices).all())
        and result.qc["nearest_point_error_median"] < 1
        and median < limit
    )

    print(f"check: register_scan {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
