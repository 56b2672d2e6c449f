"""Register the template to one simulated scan (dense correspondence, thesis §4.3).

The scan has its own triangulation, pose, noise and a hole at the top; the template is placed by
its landmarks and deformed onto the scan by ``torchcranio.registration.register``. Because the
scan is simulated, the true position of every template vertex on it is known.

    python examples/register_scan.py --quick [--method cpd_lb|icpd|sacpd_lb]
"""

from __future__ import annotations

import argparse
import sys

import torch

from torchcranio.registration.register import register
from torchcranio.synthetic import head_template, population, scan


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a coarse template")
    parser.add_argument("--method", default="cpd_lb", choices=("cpd_lb", "icpd", "sacpd_lb"))
    args = parser.parse_args()
    res = 8 if args.quick else 16
    torch.set_num_threads(1)  # one registration: extra threads cost more than they give on CPU

    tpl = head_template(res)
    head = population(1, seed=4, resolution=res).vertices[0]
    s = scan(head, seed=2, noise=0.3, holes=("top",), density=res + 4)
    result = register(tpl, s, method=args.method)
    truth = head @ s.rotation.T + s.translation
    err = (result.vertices - truth).norm(dim=1)
    print(f"template {tpl.n_vertices} vertices, scan {s.vertices.shape[0]} vertices")
    print(result.summary())
    print(
        f"correspondence error against the truth: mean {float(err.mean()):.2f} mm, "
        f"median {float(err.median()):.2f} mm"
    )
    # Vertices over the hole have no surface under them; the median measures the fit elsewhere.
    ok = bool(torch.isfinite(result.vertices).all()) and result.qc["nearest_point_error_median"] < 1

    print(f"check: register_scan {'ok' if ok else 'FAILED'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
