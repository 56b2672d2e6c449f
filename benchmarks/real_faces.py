"""Benchmark: true correspondence error on real faces (the facefuns composites, ../shared).

The 12 composite faces share one vertex layout, so a point given by (triangle, barycentric
coordinates) on face A is the same anatomical point on face B. The face part of the synthetic
template (regions face, eyes, nose and mouth) is registered to every face once; for a pair
A → B each template vertex registered on A is located on A's surface, carried to B through its
barycentric coordinates, and compared with where the registration put that vertex on B.
Vertices that did not land on A's surface (further than 1 mm) are left out and counted.

The faces carry no landmarks. A face mask reaches round to the ears and under the chin, where
the template's face region does not, so the scan is first cropped: the template's face is moved
so that its nose tip meets the scan's most forward point (no rotation, no scale) and the scan
keeps the points within ``--crop`` mm of it. ``register`` then runs without landmarks: the
landmark-free placement (:func:`torchcranio.registration.placement.place`, any pose), the
method, and the fine stage.

    python benchmarks/real_faces.py                       # every face, every ordered pair
    python benchmarks/real_faces.py --faces f18,m66,f46,m36,f66,m18 --method cpd_lb
    python benchmarks/real_faces.py --schedule 30,10,3,1,0.3     # the fine stage's stiffnesses
    python benchmarks/real_faces.py --poses 3    # also each face turned and shifted 3 times
    python benchmarks/real_faces.py --whole-head # the whole head, face regions as template_region
    python benchmarks/real_faces.py --model-prior  # a second pass from a model of the others
    python benchmarks/real_faces.py --synthetic-prior 100  # the synthetic model as the prior

With ``--poses K`` every cropped face is registered again K times, turned by a uniformly random
rotation (scipy's ``Rotation.random``) and shifted (100 mm per axis, normal), and the result,
turned back, is compared with the upright one: the landmark-free placement must not care.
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
NAMED_PAIRS = ("f18-m66", "f46-m36", "f66-m18")


def load_faces(path: Path = DATA / "facefuns_composites.npz") -> dict[str, torch.Tensor]:
    """Read the composites: name → (30204, 3) float64 vertices, and ``"triangles"`` (59697, 3)."""
    data = np.load(path, allow_pickle=False)
    out = {
        str(n): torch.from_numpy(v.astype(np.float64))
        for n, v in zip(data["names"], data["vertices"])
    }
    out["triangles"] = torch.from_numpy(data["triangles"].astype(np.int64))
    return out


def face_template(resolution: int = 24, style: str = "classic"):
    """Cut the face regions out of the synthetic template (``head_template``'s ``style``).

    Returns:
        ((V', 3) vertices, (F', 3) triangles, landmark name → sub-vertex id for those inside).
    """
    from torchcranio.synthetic import head_template

    tpl = head_template(resolution, style=style)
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


def crop_scan(vertices, tip, scan_v, scan_f, crop):
    """The scan's points within ``crop`` mm of the moved template, and their triangles."""
    moved, keep = place(vertices, tip, scan_v, crop)
    new = torch.full((scan_v.shape[0],), -1, dtype=torch.int64)
    new[keep] = torch.arange(int(keep.sum()))
    return moved, scan_v[keep], new[scan_f[keep[scan_f].all(1)]]


def register_face(
    vertices, triangles, tip, scan_v, scan_f, method, crop, fine=True, fill="template", head=None,
    model=None,
):  # fmt: skip
    """Register the face template to one face (landmark-free); returns the result and seconds.

    ``fill=None`` fits every template vertex to the scan: the cropped scan covers the whole face
    template, so no vertex needs the partial-scan fill. ``head`` (the whole template head and
    the (V,) bool mask of its face vertices) registers the whole head instead, with the face
    regions as ``template_region`` and the rest filled; the result keeps the face vertices.
    """
    import dataclasses

    from torchcranio.registration import register
    from torchcranio.structures import Mesh

    start = time.perf_counter()
    moved, pts, tri = crop_scan(vertices, tip, scan_v, scan_f, crop)
    if head is None:
        res = register((moved, triangles), (pts, tri), method=method, fine=fine, fill=fill,
                       model=model)  # fmt: skip
        return res, time.perf_counter() - start
    tpl, face = head
    shifted = Mesh(tpl.vertices + (moved[0] - vertices[0]), tpl.triangles, landmarks=tpl.landmarks,
                   regions=tpl.regions, sym=tpl.sym)  # fmt: skip
    res = register(shifted, (pts, tri), method=method, fine=fine, fill=fill,
                   template_region=list(FACE_REGIONS))  # fmt: skip
    stages = {k: v[face] for k, v in res.stages.items() if v.shape[0] == face.shape[0]}
    res = dataclasses.replace(res, vertices=res.vertices[face], stages=stages)
    return res, time.perf_counter() - start


def pose_differences(vertices, triangles, tip, scan_v, scan_f, method, crop, upright, poses,
                     seed=0):  # fmt: skip
    """Register the face in ``poses`` random poses; per pose, |turned back − upright| (V',).

    Returns a list of ((V',) distances, QC passed) pairs.
    """
    from scipy.spatial.transform import Rotation

    from torchcranio.registration import register

    moved, pts, tri = crop_scan(vertices, tip, scan_v, scan_f, crop)
    out = []
    for k in range(poses):
        rot = torch.from_numpy(Rotation.random(random_state=seed + k).as_matrix())
        g = torch.Generator().manual_seed(seed + k)
        shift = 100.0 * torch.randn(3, generator=g, dtype=torch.float64)
        res = register((moved, triangles), (pts @ rot.T + shift, tri), method=method)
        back = (res.vertices.double() - shift) @ rot
        out.append(((back - upright.double()).norm(dim=1), bool(res.qc["passed"])))
    return out


def carried_error(on_a: torch.Tensor, on_b: torch.Tensor, face_a, face_b, triangles):
    """Measure per template vertex |position on B − its A position carried to B|.

    Returns the (V',) errors and the (V',) mask of vertices that landed on A (within 1 mm).
    """
    from torchcranio.geometry import point_to_surface

    proj = point_to_surface(on_a, face_a, triangles)
    corners = face_b[triangles[proj.triangle]]  # (V', 3, 3)
    carried = (proj.barycentric.unsqueeze(-1) * corners).sum(1)
    return (on_b - carried).norm(dim=1), proj.distance <= 1.0


def pair_rows(faces, reg, names, stage):
    """Every ordered pair A → B of ``names``: (median, p90, share of vertices on A).

    ``reg`` maps a name to its registration result; ``stage`` is "coarse" (before the fine
    stage) or "fine".
    """
    f = faces["triangles"]
    rows = {}
    for a in names:
        for b in names:
            if a == b:
                continue
            pa = reg[a].stages["projected"] if stage == "coarse" else reg[a].vertices
            pb = reg[b].stages["projected"] if stage == "coarse" else reg[b].vertices
            err, ok = carried_error(pa, pb, faces[a], faces[b], f)
            e = err[ok]
            on_a = float(ok.double().mean())
            rows[f"{a}-{b}"] = (float(e.median()), float(e.quantile(0.9)), on_a)
    return rows


def leave_two_out_rows(faces, reg, names, template, tip, method, crop, fine_kw, fill):
    """Every ordered pair A → B, both registered from a model of the other faces' registrations.

    For each pair, a shape model is built (:func:`~torchcranio.building.build.build_model`,
    GPA and PCA, every component) from the first-pass registrations ``reg`` of the faces other
    than A and B, and A and B are registered again with the fine stage started from its fit
    (``fine={"model_prior": True}``): a user's second pass with a model of their first, with
    neither face of the pair in the model. Returns the rows of :func:`pair_rows` and the
    median seconds a registration.
    """
    from torchcranio.building.build import build_model

    v, t = template
    rows, secs = {}, []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            others = torch.stack([reg[n].vertices.double() for n in names if n not in (a, b)])
            model = build_model(others, t, n_components=others.shape[0] - 1)
            pair = {}
            for n in (a, b):
                pair[n], dt = register_face(v, t, tip, faces[n], faces["triangles"], method, crop,
                                            fine={**fine_kw, "model_prior": True}, fill=fill,
                                            model=model)  # fmt: skip
                secs.append(dt)
            rows.update(pair_rows(faces, pair, [a, b], "fine"))
    return rows, float(np.median(secs))


def synthetic_face_model(n: int, resolution: int, style: str):
    """The face part of a synthetic head model of ``n`` heads (seed 6000), on the face template."""
    from torchcranio.synthetic import head_model, head_template

    if style != "classic":
        raise SystemExit("--synthetic-prior: the synthetic model is of the classic template")
    tpl = head_template(resolution)
    keep = torch.zeros(tpl.n_vertices, dtype=torch.bool)
    for name in FACE_REGIONS:
        keep[tpl.regions[name]] = True
    model = head_model(n=n, resolution=resolution, seed=6000, n_components=min(n - 1, 50))
    return model.subset(keep.nonzero()[:, 0])


def print_rows(label: str, rows: dict) -> None:
    """The pair table of one case: named pairs, the distribution over pairs, targets met."""
    print(f"\n{label}: pairs {len(rows)}")
    print("| pair | median (mm) | p90 (mm) | vertices on A |")
    print("|---|---|---|---|")
    for p in NAMED_PAIRS:
        if p in rows:
            med, p90, on = rows[p]
            print(f"| {p.replace('-', ' → ')} | {med:.2f} | {p90:.2f} | {100 * on:.0f} % |")
    med = np.array([r[0] for r in rows.values()])
    p90 = np.array([r[1] for r in rows.values()])
    worst = max(rows, key=lambda k: rows[k][0])
    print(f"| all {len(rows)} ordered pairs: median of medians | {np.median(med):.2f} | "
          f"{np.median(p90):.2f} | |")  # fmt: skip
    print(f"| p90 over pairs | {np.percentile(med, 90):.2f} | {np.percentile(p90, 90):.2f} | |")
    print(f"| worst pair ({worst.replace('-', ' → ')}) | {rows[worst][0]:.2f} | "
          f"{rows[worst][1]:.2f} | |")  # fmt: skip
    print(
        f"pairs meeting median ≤ 1.5 mm: {int((med <= 1.5).sum())} / {med.size}; "
        f"p90 ≤ 3 mm: {int((p90 <= 3).sum())} / {p90.size}; "
        f"both: {int(((med <= 1.5) & (p90 <= 3)).sum())} / {med.size}"
    )


def model_cases(args, faces, reg, names, template, tip, fine_kw, fill) -> None:
    """The --model-prior and --synthetic-prior cases, after the first pass ``reg``."""
    v, t = template
    if args.whole_head and (args.model_prior or args.synthetic_prior):
        raise SystemExit("--model-prior / --synthetic-prior register the face patch: leave out "
                         "--whole-head")  # fmt: skip
    if args.model_prior:
        rows, sec = leave_two_out_rows(faces, reg, names, template, tip, args.method, args.crop,
                                       fine_kw, fill)  # fmt: skip
        print(f"\nsecond pass: {sec:.1f} s a face (median)")
        print_rows(args.method + "+fine+model (leave two out)", rows)
    if args.synthetic_prior:
        model = synthetic_face_model(args.synthetic_prior, args.resolution, args.style)
        other = {}
        for n in names:
            other[n], _ = register_face(v, t, tip, faces[n], faces["triangles"], args.method,
                                        args.crop, fine={**fine_kw, "model_prior": True},
                                        fill=fill, model=model)  # fmt: skip
        failed = [n for n in names if not other[n].qc["passed"]]
        print(f"\nsynthetic model prior: QC failed for {len(failed)} faces {failed}")
        print_rows(args.method + "+fine+synthetic model", pair_rows(faces, other, names, "fine"))


def main() -> None:
    """Run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--faces", default="all", help="comma-separated names, or all")
    parser.add_argument("--method", default="cpd_lb")
    parser.add_argument("--resolution", type=int, default=24)
    parser.add_argument("--crop", type=float, default=15.0, help="mm around the moved template")
    parser.add_argument("--fill", default="template", help="register's fill: template or none")
    parser.add_argument("--schedule", default=None, help="fine stage stiffnesses, e.g. 30,10,3,1")
    parser.add_argument("--style", default="classic", help="template style: classic or detailed")
    parser.add_argument("--poses", type=int, default=0, help="random poses per face (0: none)")
    parser.add_argument("--fine-iterations", type=int, default=None, help="fine stage's updates "
                        "per stiffness (default 2)")  # fmt: skip
    parser.add_argument("--whole-head", action="store_true", help="the whole head, face regions "
                        "as template_region")  # fmt: skip
    parser.add_argument("--model-prior", action="store_true", help="also a second pass from a "
                        "model of the other faces' registrations (leave the pair out)")  # fmt: skip
    parser.add_argument("--synthetic-prior", type=int, default=0, help="also every face from "
                        "the face part of synthetic.head_model(N) as the model prior (0: not "
                        "run)")  # fmt: skip
    args = parser.parse_args()
    if args.whole_head and args.poses:
        raise SystemExit("--poses registers the face patch: leave out --whole-head")
    fill = None if args.fill == "none" else args.fill
    fine_kw: dict[str, object] = {}
    if args.schedule:
        fine_kw["schedule"] = [float(a) for a in args.schedule.split(",")]
    if args.fine_iterations is not None:
        fine_kw["iterations"] = args.fine_iterations
    fine = fine_kw or True
    if not DATA.exists():
        raise SystemExit(f"no real faces at {DATA}")
    torch.set_num_threads(1)  # small solves: threads only contend on a loaded machine
    faces = load_faces()
    names = [n for n in faces if n != "triangles"] if args.faces == "all" else args.faces.split(",")
    v, t, lms = face_template(args.resolution, args.style)
    tip = lms["pronasale"]
    head = None
    if args.whole_head:
        from torchcranio.synthetic import head_template

        whole = head_template(args.resolution, style=args.style)
        face = torch.zeros(whole.n_vertices, dtype=torch.bool)
        for name in FACE_REGIONS:
            face[whole.regions[name]] = True
        head = (whole, face)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"face template ({args.style}) {v.shape[0]} vertices; faces 30204 vertices; method "
          f"{args.method} + fine {fine}, fill={fill}; load average {load:.1f}")  # fmt: skip
    reg, secs = {}, []
    for n in names:
        reg[n], dt = register_face(v, t, tip, faces[n], faces["triangles"], args.method, args.crop,
                                   fine=fine, fill=fill, head=head)  # fmt: skip
        secs.append(dt)
        qc = reg[n].qc
        print(f"  {n}: {dt:.1f} s, two-sided p95 {qc['scan_to_surface_p95']:.2f} / "
              f"{qc['template_to_scan_p95']:.2f} mm, QC passed {qc['passed']}",
              flush=True)  # fmt: skip
    print(f"registration: median {np.median(secs):.1f} s a face")
    if args.poses:
        meds, maxs, passed = [], [], []
        for i, n in enumerate(names):
            tried = pose_differences(v, t, tip, faces[n], faces["triangles"], args.method,
                                     args.crop, reg[n].vertices, args.poses, 1000 * i)  # fmt: skip
            for d, ok in tried:
                meds.append(float(d.median()))
                maxs.append(float(d.max()))
                passed.append(ok)
        print(f"random poses ({len(meds)}): turned back, to the upright registration: median "
              f"{np.median(meds):.3f} mm (worst pose {max(meds):.3f}), max {max(maxs):.2f} mm; "
              f"QC passed {sum(passed)} / {len(passed)}")  # fmt: skip
    for stage in ("coarse", "fine"):
        rows = pair_rows(faces, reg, names, stage)
        print_rows(args.method + ("+fine" if stage == "fine" else ""), rows)
    model_cases(args, faces, reg, names, (v, t), tip, fine_kw, fill)


if __name__ == "__main__":
    main()
