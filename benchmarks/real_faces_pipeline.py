"""Benchmark: the model-building job on the real faces, one registration pass against two.

The 12 composite faces of ``../shared/data/real`` are written as PLY files (to a temporary
folder) and handed, whole and without landmarks, to :func:`torchcranio.pipeline.build_from_scans`
with the face regions of the synthetic template (``template: {regions: [face, eyes, nose,
mouth]}``), once with ``registration.passes: 1`` and once with ``2`` (the second pass from a
model of the first, :mod:`torchcranio.pipeline.second_pass`). Every ordered pair of faces is then
scored as in ``benchmarks/real_faces.py``: each template vertex registered on face A is carried
to face B through the shared vertex layout and compared with where the job put it on B. Unlike
``real_faces.py --model-prior``, the scans are not cropped and each face's own first pass is in
the second pass's model, as in a user's job.

    python benchmarks/real_faces_pipeline.py [--resolution 24] [--method cpd_lb]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch


def main() -> None:
    """Run the benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--resolution", type=int, default=24)
    parser.add_argument("--method", default="cpd_lb")
    args = parser.parse_args()
    import real_faces as rf  # the sibling benchmark (benchmarks/ is on the path)

    if not rf.DATA.exists():
        raise SystemExit(f"no real faces at {rf.DATA}")
    from torchcranio.io import save_mesh
    from torchcranio.pipeline import build_from_scans, read_registered

    torch.set_num_threads(1)
    faces = rf.load_faces()
    names = [n for n in faces if n != "triangles"]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "scans"
        folder.mkdir()
        for n in names:
            save_mesh((faces[n], faces["triangles"]), folder / f"{n}.ply")
        for passes in (1, 2):
            start = time.perf_counter()
            res = build_from_scans(
                {
                    "scans": str(folder),
                    "output": str(Path(tmp) / f"build{passes}"),
                    "template": {"synthetic": args.resolution, "regions": list(rf.FACE_REGIONS)},
                    "require_landmarks": False,
                    "registration": {"method": args.method, "passes": passes},
                    "metrics": {"enabled": False},
                    "save_meshes": False,
                }
            )
            seconds = time.perf_counter() - start
            reg = {}
            for item in res.items:
                vertices, _ = read_registered(item["file"], res.model.n_vertices)
                reg[item["name"]] = SimpleNamespace(vertices=vertices)
            statuses = [r["status"] for r in res.items]
            print(f"\npasses {passes}: {seconds:.0f} s for {len(names)} faces; accepted "
                  f"{statuses.count('done')} of {len(statuses)}; second pass "
                  f"{res.report.get('second_pass')}")  # fmt: skip
            rows = rf.pair_rows(faces, reg, names, "fine")
            rf.print_rows(f"build_from_scans, passes {passes}", rows)


if __name__ == "__main__":
    main()
