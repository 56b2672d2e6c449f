"""Benchmark: dense correspondence of a template to a synthetic scan (thesis §4.3, §5.2).

Times ``torchcranio.registration.register`` for each method (with its default final fine stage,
and without it) on a ~10 000-vertex template and a ~30 000-point scan (``--quick``: ~2 500 and
~6 000) and, as the peer, trimesh's non-rigid ICP (Amberg et al. 2007, the NICP the thesis
compares with) on the same aligned template and scan, in the same process. Prints the time of
every stage, then one table: case | ours | peer | ratio, with the median true correspondence
error (TCE) and the mean nearest-point error both ways (template → scan, scan → registered
surface) of each result (synthetic ground truth).

    python benchmarks/registration.py [--quick] [--repeats N] [--no-peer] [--methods cpd_lb]
        [--threads 2] [--fine-iterations 4]

``--threads 1`` suits a shared machine: threaded torch loses most there (a busy core stalls
every parallel region), so compare ratios from one run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from torchcranio.metrics.correspondence import nearest_point_error, true_correspondence_error
from torchcranio.registration import register
from torchcranio.synthetic import population
from torchcranio.synthetic.scan import scan as make_scan


def _errors(vertices: torch.Tensor, triangles: torch.Tensor, sc) -> tuple[float, float, float]:
    """Median TCE, mean nearest-point error template → scan and scan → registered surface."""
    tce = true_correspondence_error(
        vertices, triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    npe = nearest_point_error(vertices, sc.vertices, sc.triangles)
    back = nearest_point_error(sc.vertices, vertices, triangles)
    return float(tce.median()), float(npe), float(back)


def _peer(tpl, sc) -> tuple[float, torch.Tensor]:
    """Run trimesh's NICP from the landmark-aligned template, landmarks as constraints."""
    import trimesh
    from trimesh.registration import nricp_amberg

    from torchcranio.geometry.procrustes import procrustes

    names = list(tpl.landmarks)
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    lm = torch.stack([sc.landmarks[n] for n in names])
    R, s, t = procrustes(tpl.vertices[ids], lm)
    start = time.perf_counter()
    aligned = (s * tpl.vertices @ R.T + t).numpy()
    source = trimesh.Trimesh(aligned, tpl.triangles.numpy(), process=False)
    target = trimesh.Trimesh(sc.vertices.numpy(), sc.triangles.numpy(), process=False)
    out = nricp_amberg(source, target, source_landmarks=ids.numpy(), target_positions=lm.numpy())
    return time.perf_counter() - start, torch.as_tensor(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small template and scan")
    parser.add_argument("--repeats", type=int, default=None, help="runs per case (median)")
    parser.add_argument("--no-peer", action="store_true", help="skip trimesh's NICP")
    parser.add_argument("--methods", default="icpd,cpd_lb,sacpd_lb")
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--fine-iterations", type=int, default=None, help="fine stage's updates "
                        "per stiffness (default 2)")  # fmt: skip
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    resolution, density = (16, 25) if args.quick else (32, 55)
    repeats = args.repeats or (3 if args.quick else 1)

    pop = population(1, seed=7, resolution=resolution)
    tpl = pop.template
    sc = make_scan(pop.vertices[0], seed=1, template=tpl, density=density)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"template {tpl.n_vertices} vertices, scan {sc.vertices.shape[0]} points, "
        f"torch threads {torch.get_num_threads()}, load average {load:.1f}"
    )

    methods = args.methods.split(",")
    rows = []
    peer_times: list[float] = []
    peer_err = (float("nan"),) * 3
    with_fine = True if args.fine_iterations is None else {"iterations": args.fine_iterations}
    for method in methods:
        for fine in (with_fine, False):
            times, res = [], None
            for _ in range(repeats):
                start = time.perf_counter()
                res = register(tpl, sc, method=method, fine=fine)
                times.append(time.perf_counter() - start)
            assert res is not None
            stages = ", ".join(f"{k} {v:.2f}" for k, v in res.timings.items())
            case = method if fine else f"{method}, fine=False"
            print(f"  {case:20s} stages (s): {stages}", flush=True)
            errors = _errors(res.vertices, tpl.triangles, sc)
            rows.append((case, statistics.median(times), *errors))
        if not args.no_peer:  # interleaved, so that the load changes both alike
            peer_t, peer_v = _peer(tpl, sc)
            peer_times.append(peer_t)
            peer_err = _errors(peer_v.to(tpl.vertices.dtype), tpl.triangles, sc)
            print(f"  trimesh nricp_amberg {peer_t:.1f} s", flush=True)

    peer_time = statistics.median(peer_times) if peer_times else float("nan")
    print()
    print(
        f"template {tpl.n_vertices} vertices, scan {sc.vertices.shape[0]} points; "
        f"peer: trimesh nricp_amberg, median of {len(peer_times)} runs"
    )
    print(
        "| case | ours (s) | peer (s) | speed-up | ours TCE / NPE / scan→reg (mm) "
        "| peer TCE / NPE / scan→reg (mm) |"
    )
    print("|---|---|---|---|---|---|")
    for case, t_ours, tce, npe, back in rows:
        ratio = peer_time / t_ours if peer_time == peer_time else float("nan")
        print(
            f"| `{case}` | {t_ours:.1f} | {peer_time:.1f} | {ratio:.1f}× | "
            f"{tce:.2f} / {npe:.2f} / {back:.2f} | "
            f"{peer_err[0]:.2f} / {peer_err[1]:.2f} / {peer_err[2]:.2f} |"
        )


if __name__ == "__main__":
    main()
