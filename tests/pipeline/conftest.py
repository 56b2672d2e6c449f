"""Shared helpers of the pipeline tests: folders of synthetic scans with landmark files."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from torchcranio.io import save_landmarks, save_mesh
from torchcranio.structures import Mesh
from torchcranio.synthetic import population, scan


def write_scans(
    folder: Path,
    n: int,
    *,
    population_seed: int,
    scan_seed: int,
    resolution: int,
    density: int = 12,
    name: str = "head_{i}",
) -> list[tuple[torch.Tensor, Mesh]]:
    """Write ``n`` noisy synthetic scans as ``<name>.ply`` with ``<name>.json`` landmarks.

    Returns:
        Per scan, the subject's (V, 3) true vertices in the head frame and the scan.
    """
    pop = population(n, seed=population_seed, resolution=resolution)
    out = []
    for i in range(n):
        s = scan(pop.vertices[i], seed=scan_seed + i, noise=0.2, density=density)
        stem = name.format(i=i)
        save_mesh(s, folder / f"{stem}.ply")
        save_landmarks(s.landmarks, folder / f"{stem}.json")
        out.append((pop.vertices[i], s))
    return out


@pytest.fixture(scope="session")
def scan_writer() -> Callable[..., list[tuple[torch.Tensor, Mesh]]]:
    """:func:`write_scans`, for the module-scoped scan folders of the pipeline tests."""
    return write_scans
