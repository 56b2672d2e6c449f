"""Synthetic scans on disk, laid out as :func:`~torchcranio.pipeline.build_from_scans` reads them.

``<out>/scan_000.ply`` with ``scan_000.json`` (or MeshLab ``.pp``) landmarks beside it, and
``metadata.csv`` (scan, sex, age) for sub-models. ``torchcranio synth-scans`` runs it.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Any

from torchcranio.errors import OutputError, ParameterError

__all__ = ["write_synthetic_scans", "MESH_FORMATS", "LANDMARK_FORMATS"]

MESH_FORMATS = ("ply", "obj")
LANDMARK_FORMATS = ("json", "pp")


def write_synthetic_scans(
    out: str | os.PathLike,
    n: int = 10,
    *,
    seed: int = 0,
    resolution: int = 20,
    mesh_format: str = "ply",
    landmark_format: str = "json",
    noise: float = 0.2,
    holes: tuple[str, ...] = ("top",),
    progress: bool = False,
) -> list[Path]:
    """Write ``n`` simulated scans of synthetic heads, each with a landmark file.

    Args:
        out: the folder (created if missing).
        n: number of scans (1 to 10 000).
        seed: seed of the population and of each scan's pose, noise and triangulation.
        resolution: resolution of the heads' template (the scans are denser, see
            :func:`torchcranio.synthetic.scan`).
        mesh_format: "ply" or "obj".
        landmark_format: "json" (name → [x, y, z] mm) or "pp" (MeshLab picked points).
        noise: Gaussian noise per coordinate, millimetres.
        holes: holes in each scan (names among ``torchcranio.synthetic.HOLE_NAMES``).
        progress: show a progress bar.

    Returns:
        The mesh files written, in order.
    """
    from torchcranio.io import save_landmarks, save_mesh
    from torchcranio.synthetic import population, scan

    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 10_000:
        raise ParameterError(f"n: expected an integer in [1, 10000], got {n!r}")
    if mesh_format not in MESH_FORMATS:
        raise ParameterError(f"mesh_format: expected one of {MESH_FORMATS}, got {mesh_format!r}")
    if landmark_format not in LANDMARK_FORMATS:
        raise ParameterError(
            f"landmark_format: expected one of {LANDMARK_FORMATS}, got {landmark_format!r}"
        )
    folder = Path(out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"out: cannot create {folder} ({exc.strerror or exc})") from exc
    pop = population(n, seed=seed, resolution=resolution)
    steps: Any = range(n)
    if progress:
        from tqdm.auto import tqdm

        steps = tqdm(steps, desc="synthetic scans", unit="scan")
    paths = []
    rows = []
    for i in steps:
        s = scan(pop.vertices[i], seed=seed * 100_003 + i, noise=noise, holes=holes, atlas_size=0)
        name = f"scan_{i:03d}"
        mesh_path = save_mesh((s.vertices, s.triangles), folder / f"{name}.{mesh_format}")
        save_landmarks(s.landmarks, folder / f"{name}.{landmark_format}")
        paths.append(mesh_path)
        rows.append((name, "M" if int(pop.sex[i]) == 1 else "F", f"{float(pop.age[i]):.2f}"))
    with open(folder / "metadata.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(("scan", "sex", "age"))
        w.writerows(rows)
    return paths
