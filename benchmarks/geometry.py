"""Mesh operators: ours against libigl, scipy's cKDTree and trimesh; the sparse solver choice.

    python benchmarks/geometry.py            # ~10k-vertex mesh, 30k query points
    python benchmarks/geometry.py --quick    # small sizes, one repeat

Meshes: a perturbed icosphere (10 242 vertices at full size) scaled to a 100 mm radius, query
points sampled near its surface plus 1 % far outliers. Timings are medians of repeats, seconds.
Prints one table: case | ours | peer | ratio (ratio < 1: ours is faster). The peers' own
threading (cKDTree ``workers=-1``, CHOLMOD) is left as it is.
"""

from __future__ import annotations

import argparse

import numpy as np
import scipy.sparse as sp
import torch
import trimesh
from _timing import median_time
from scipy.spatial import cKDTree

from torchcranio.geometry import (
    SparseLeastSquares,
    check_mesh,
    cotangent_laplacian,
    loop_subdivide,
    mass_matrix,
    nearest_neighbours,
    point_to_surface,
    to_scipy_sparse,
    vertex_normals,
)

ROWS: list[tuple[str, str, str, str]] = []


def row(case: str, ours: float, peer: float) -> None:
    ratio = ours / peer if peer else float("nan")
    ROWS.append((case, f"{ours * 1e3:.1f} ms", f"{peer * 1e3:.1f} ms", f"{ratio:.2f}"))


def make_mesh(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(0)
    v = 100.0 * m.vertices + rng.normal(scale=0.2, size=m.vertices.shape)
    return np.asarray(v, float), np.asarray(m.faces, np.int64)


def queries(v: np.ndarray, f: np.ndarray, n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    q = trimesh.Trimesh(v, f, process=False).sample(n, seed=2) + rng.normal(scale=2.0, size=(n, 3))
    q[: n // 100] = rng.normal(scale=150.0, size=(n // 100, 3))
    return q


def bench_operators(v, f, repeats: int) -> None:
    import igl

    vt, ft = torch.from_numpy(v), torch.from_numpy(f)
    n = len(v)
    row(
        f"cotangent_laplacian, V={n} (vs igl.cotmatrix)",
        median_time(lambda: cotangent_laplacian(vt, ft), repeats),
        median_time(lambda: igl.cotmatrix(v, f), repeats),
    )
    err = abs(to_scipy_sparse(cotangent_laplacian(vt, ft)) - igl.cotmatrix(v, f)).max()
    print(f"  max |L_ours - L_igl| = {err:.1e}")
    for kind, t in (
        ("voronoi", igl.MASSMATRIX_TYPE_VORONOI),
        ("barycentric", igl.MASSMATRIX_TYPE_BARYCENTRIC),
    ):
        row(
            f"mass_matrix {kind}, V={n} (vs igl.massmatrix)",
            median_time(lambda k=kind: mass_matrix(vt, ft, k), repeats),
            median_time(lambda t=t: igl.massmatrix(v, f, t), repeats),
        )
    row(
        f"vertex_normals (area), V={n} (vs igl.per_vertex_normals)",
        median_time(lambda: vertex_normals(vt, ft), repeats),
        median_time(
            lambda: igl.per_vertex_normals(v, f, igl.PER_VERTEX_NORMALS_WEIGHTING_TYPE_AREA),
            repeats,
        ),
    )
    row(
        f"loop_subdivide x1, V={n} (vs trimesh.remesh.subdivide_loop)",
        median_time(lambda: loop_subdivide(vt, ft, 1), repeats),
        median_time(lambda: trimesh.remesh.subdivide_loop(v, f, 1), repeats),
    )
    row(
        f"check_mesh, V={n} (vs trimesh process + winding check)",
        median_time(lambda: check_mesh((vt, ft)), repeats),
        median_time(lambda: trimesh.Trimesh(v, f).is_winding_consistent, repeats),
    )


def bench_neighbours(sizes, repeats: int) -> None:
    g = torch.Generator().manual_seed(0)
    for m, n in sizes:
        q = torch.randn(m, 3, dtype=torch.float64, generator=g) * 50
        p = torch.randn(n, 3, dtype=torch.float64, generator=g) * 50
        t_kd = median_time(
            lambda q=q, p=p: cKDTree(p.numpy()).query(q.numpy(), workers=-1), repeats
        )
        row(
            f"NN brute-force torch, {m}x{n} (vs cKDTree)",
            median_time(lambda q=q, p=p: nearest_neighbours(q, p, method="torch"), repeats),
            t_kd,
        )
        row(
            f"NN auto, {m}x{n} (vs cKDTree)",
            median_time(lambda q=q, p=p: nearest_neighbours(q, p), repeats),
            t_kd,
        )


def bench_distance(v, f, n_points: int, repeats: int) -> None:
    q = queries(v, f, n_points)
    qt, vt, ft = torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f)
    mesh = trimesh.Trimesh(v, f, process=False)
    t_tm = median_time(lambda: trimesh.proximity.closest_point(mesh, q), repeats)
    for method in ("kdtree", "igl"):
        row(
            f"point_to_surface {method}, {n_points} pts, F={len(f)} (vs trimesh)",
            median_time(lambda m=method: point_to_surface(qt, vt, ft, method=m), repeats),
            t_tm,
        )
    ours = point_to_surface(qt, vt, ft).distance.numpy()
    ref = trimesh.proximity.closest_point(mesh, q)[1]
    print(f"  max |d_ours - d_trimesh| = {np.abs(ours - ref).max():.1e} mm")


def bench_solver(v, f, repeats: int) -> None:
    vt, ft = torch.from_numpy(v), torch.from_numpy(f)
    L = cotangent_laplacian(vt, ft)
    rng = np.random.default_rng(3)
    ids = torch.from_numpy(rng.choice(len(v), len(v) // 3, replace=False))
    c = vt[ids] * 1.05
    times = {}
    for backend in ("cholespy", "splu", "factorized"):
        t_fac = median_time(lambda b=backend: SparseLeastSquares(L, ids, 1.0, backend=b), repeats)
        solver = SparseLeastSquares(L, ids, 1.0, backend=backend)
        t3 = median_time(lambda s=solver: s.solve(vt, c), repeats)
        x10, c10 = vt.expand(10, -1, -1), c.expand(10, -1, -1)
        t30 = median_time(lambda s=solver, x=x10, y=c10: s.solve(x, y), repeats)
        times[backend] = (t_fac, t3, t30)
    print(f"  solver (V={len(v)}, K={len(ids)}): factorise | solve 3 cols | solve 30 cols")
    for b, (a, s3, s30) in times.items():
        print(f"    {b:10s} {a * 1e3:8.1f} ms | {s3 * 1e3:7.1f} ms | {s30 * 1e3:7.1f} ms")
    for peer in ("splu", "factorized"):
        row(f"LB solver factorise, cholespy (vs {peer})", times["cholespy"][0], times[peer][0])
        row(
            f"LB solver 30 right-hand sides, cholespy (vs {peer})",
            times["cholespy"][2],
            times[peer][2],
        )
    a = SparseLeastSquares(L, ids, 1.0, backend="cholespy").solve(vt, c)
    b = SparseLeastSquares(L, ids, 1.0, backend="splu").solve(vt, c)
    print(f"  max |X_cholespy - X_splu| = {float((a - b).abs().max()):.1e} mm")
    # Sparsity for the record.
    A = to_scipy_sparse(SparseLeastSquares(L, ids, 1.0).normal_matrix)
    print(f"  normal matrix: {A.shape[0]} x {A.shape[1]}, nnz={sp.csc_matrix(A).nnz}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, one repeat")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (default 1: on a shared, loaded machine more threads "
        "thrash and make every torch timing noisy)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats = 1 if args.quick else 5
    v, f = make_mesh(3 if args.quick else 5)
    print(f"torch threads: {torch.get_num_threads()}; mesh: V={len(v)}, F={len(f)}")
    bench_operators(v, f, repeats)
    sizes = [(300, 300), (2000, 2000)] if args.quick else [(500, 500), (3000, 3000), (30000, 10000)]
    bench_neighbours(sizes, repeats)
    bench_distance(v, f, 2000 if args.quick else 30000, 1 if args.quick else 3)
    bench_solver(v, f, 1 if args.quick else 3)
    w = [max(len(r[i]) for r in ROWS + [("case", "ours", "peer", "ratio")]) for i in range(4)]
    line = "| " + " | ".join("{:" + str(x) + "}" for x in w) + " |"
    print()
    print(line.format("case", "ours", "peer", "ratio"))
    print("|" + "|".join("-" * (x + 2) for x in w) + "|")
    for r in ROWS:
        print(line.format(*r))


if __name__ == "__main__":
    main()
