"""Benchmark: true correspondence error on real faces (the facefuns composites, ../shared).

The 12 composite faces share one vertex layout, so a point given by (triangle, barycentric
coordinates) on face A is the same anatomical point on face B. The face part of the synthetic
template (regions face, eyes, nose and mouth) is registered to A and to B; each template vertex
registered on A is located on A's surface, carried to B through its barycentric coordinates,
and compared with where the registration put that vertex on B. Vertices that did not land on
A's surface (further than 1 mm) are left out and counted.

The faces carry no landmarks. They are in the head frame already, so the placement here is
rough: the template's face is moved so that its nose tip meets the scan's most forward point
(no rotation, no scale), the scan is cropped to the points within ``--crop`` mm of the placed
template (a face mask reaches round to the ears; the template's face region does not), and
``register`` runs without landmarks from there (its CPD-rigid start, then the method).

    python benchmarks/real_faces.py [--pairs f18-m66,f46-m36,f66-m18] [--method cpd_lb]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
FACE_REGIONS = ("face", "eyes", "nose", "mouth")


def load_faces(path: Path = DATA / "facefuns_composites.npz") -> dict[str, torch.Tensor]:
    """Map name → (30204, 3) float64 vertices, plus ``"triangles"`` (59697, 3) int64."""
    data = np.load(path, allow_pickle=False)
    out = {
        str(n): torch.from_numpy(v.astype(np.float64))
        for n, v in zip(data["names"], data["vertices"])
    }
    out["triangles"] = torch.from_numpy(data["triangles"].astype(np.int64))
    return out


def face_template(resolution: int = 24):
    """The face regions of the synthetic template.

    ((V', 3) vertices, (F', 3) triangles, the (V',) ids of its pronasale... as a dict name →
    sub-vertex id for the landmarks inside).
    """
    from torchcranio.synthetic import head_template

    tpl = head_template(resolution)
    keep = torch.zeros(tpl.n_vertices, dtype=torch.bool)
    for name in FACE_REGIONS:
        keep[tpl.regions[name]] = True
    new = torch.full((tpl.n_vertices,), -1, dtype=torch.int64)
    new[keep] = torch.arange(int(keep.sum()))
    tri = tpl.triangles[keep[tpl.triangles].all(1)]
    lms = {n: int(new[i]) for n, i in tpl.landmarks.items() if bool(keep[i])}
    return tpl.vertices[keep], new[tri], lms


def place(vertices: torch.Tensor, tip: int, scan: torch.Tensor, crop: float):
    """Translate the template's nose tip to the scan's most forward point; crop the scan."""
    from torchcranio.geometry import nearest_neighbours

    moved = vertices + (scan[int(scan[:, 2].argmax())] - vertices[tip])
    d = nearest_neighbours(scan, moved).distance
    return moved, d <= crop


def register_face(vertices, triangles, tip, scan_v, scan_f, method, crop, fine=True):
    """Register the face template to one face; returns (V', 3) vertices and seconds."""
    from torchcranio.registration import register

    start = time.perf_counter()
    moved, keep = place(vertices, tip, scan_v, crop)
    new = torch.full((scan_v.shape[0],), -1, dtype=torch.int64)
    new[keep] = torch.arange(int(keep.sum()))
    tri = new[scan_f[keep[scan_f].all(1)]]
    res = register((moved, triangles), (scan_v[keep], tri), method=method, fine=fine)
    return res, time.perf_counter() - start


def carried_error(on_a: torch.Tensor, on_b: torch.Tensor, face_a, face_b, triangles):
    """Per template vertex: |position on B − its A position carried to B|.

    Also returns the mask of vertices that landed on A (within 1 mm).
    """
    from torchcranio.geometry import point_to_surface

    proj = point_to_surface(on_a, face_a, triangles)
    corners = face_b[triangles[proj.triangle]]  # (V', 3, 3)
    carried = (proj.barycentric.unsqueeze(-1) * corners).sum(1)
    return (on_b - carried).norm(dim=1), proj.distance <= 1.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", default="f18-m66,f46-m36,f66-m18")
    parser.add_argument("--method", default="cpd_lb")
    parser.add_argument("--resolution", type=int, default=24)
    parser.add_argument("--crop", type=float, default=15.0, help="mm around the placed template")
    args = parser.parse_args()
    if not DATA.exists():
        raise SystemExit(f"no real faces at {DATA}")
    torch.set_num_threads(2)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    faces = load_faces()
    f = faces["triangles"]
    v, t, lms = face_template(args.resolution)
    tip = lms["pronasale"]
    print(f"face template {v.shape[0]} vertices; faces 30204 vertices; load average {load:.1f}")
    print("| pair | stage | median (mm) | p90 (mm) | vertices on A | time A + B (s) |")
    print("|---|---|---|---|---|---|")
    for pair in args.pairs.split(","):
        a, b = pair.split("-")
        ra, ta = register_face(v, t, tip, faces[a], f, args.method, args.crop)
        rb, tb = register_face(v, t, tip, faces[b], f, args.method, args.crop)
        for stage in ("projected", "fine"):
            pa = ra.stages["projected"] if stage == "projected" else ra.vertices
            pb = rb.stages["projected"] if stage == "projected" else rb.vertices
            err, ok = carried_error(pa, pb, faces[a], faces[b], f)
            e = err[ok]
            print(
                f"| {a} → {b} | {args.method}{'+fine' if stage == 'fine' else ''} | "
                f"{float(e.median()):.2f} | {float(e.quantile(0.9)):.2f} | "
                f"{int(ok.sum())} / {ok.numel()} | {ta + tb:.1f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
