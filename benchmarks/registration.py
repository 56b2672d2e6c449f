"""Benchmark: dense correspondence of a template to a synthetic scan (thesis §4.3, §5.2).

Times ``torchcranio.registration.register`` for each method on a ~10 000-vertex template and a
~30 000-point scan (``--quick``: ~2 500 and ~6 000) and, as the peer, trimesh's non-rigid ICP
(Amberg et al. 2007, the NICP the thesis compares with) on the same aligned template and scan.
Prints the time of every stage, then one table: case | ours | peer | ratio, with the median true
correspondence error and mean nearest-point error of each result (synthetic ground truth).

    python benchmarks/registration.py [--quick] [--repeats N] [--no-peer]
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


def _errors(vertices: torch.Tensor, triangles: torch.Tensor, sc) -> tuple[float, float]:
    tce = true_correspondence_error(
        vertices, triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    npe = nearest_point_error(vertices, sc.vertices, sc.triangles)
    return float(tce.median()), float(npe)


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
    args = parser.parse_args()
    torch.set_num_threads(2)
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

    rows = []
    for method in ("icpd", "cpd_lb", "sacpd_lb"):
        times, res = [], None
        for _ in range(repeats):
            start = time.perf_counter()
            res = register(tpl, sc, method=method)
            times.append(time.perf_counter() - start)
        assert res is not None
        stages = ", ".join(f"{k} {v:.2f}" for k, v in res.timings.items())
        print(f"  {method:9s} stages (s): {stages}")
        rows.append((method, statistics.median(times), *_errors(res.vertices, tpl.triangles, sc)))

    peer_time, peer_err = float("nan"), (float("nan"), float("nan"))
    if not args.no_peer:
        peer_time, peer_v = _peer(tpl, sc)
        peer_err = _errors(peer_v.to(tpl.vertices.dtype), tpl.triangles, sc)

    print()
    print(
        "| case | ours (s) | peer: trimesh NICP (s) | ratio | ours TCE / NPE (mm) "
        "| peer TCE / NPE |"
    )
    print("|---|---|---|---|---|---|")
    for method, t_ours, tce, npe in rows:
        ratio = peer_time / t_ours if peer_time == peer_time else float("nan")
        print(
            f"| register {method}, {tpl.n_vertices} → {sc.vertices.shape[0]} | {t_ours:.1f} | "
            f"{peer_time:.1f} | {ratio:.1f}× | {tce:.2f} / {npe:.2f} | "
            f"{peer_err[0]:.2f} / {peer_err[1]:.2f} |"
        )


if __name__ == "__main__":
    main()
