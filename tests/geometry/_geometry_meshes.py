"""Small test meshes for the geometry tests: closed, open (with boundary), obtuse, perturbed."""

from __future__ import annotations

import numpy as np
import trimesh


def grid_mesh(nx: int = 8, ny: int = 6, shear: float = 0.0, seed: int | None = None):
    """An open triangulated grid in the z = 0 plane (a boundary all round).

    Optionally sheared (shear > ~1 makes every triangle obtuse) and randomly lifted in z.
    """
    xs, ys = np.meshgrid(np.arange(nx, dtype=float), np.arange(ny, dtype=float), indexing="ij")
    v = np.stack([xs.ravel() + shear * ys.ravel(), ys.ravel(), np.zeros(nx * ny)], axis=1)
    if seed is not None:
        v[:, 2] = np.random.default_rng(seed).normal(scale=0.3, size=len(v))
    f = []
    for i in range(nx - 1):
        for j in range(ny - 1):
            a, b, c, d = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
            f += [[a, b, c], [a, c, d]]
    return v, np.asarray(f, dtype=np.int64)


def perturbed(mesh: trimesh.Trimesh, scale: float, seed: int):
    v = mesh.vertices + np.random.default_rng(seed).normal(scale=scale, size=mesh.vertices.shape)
    return np.asarray(v, dtype=float), np.asarray(mesh.faces, dtype=np.int64)


def hemisphere():
    """An icosphere with its bottom cut off: curved, open, one boundary loop."""
    m = trimesh.creation.icosphere(subdivisions=2)
    keep = (m.vertices[m.faces][:, :, 2] > -0.2).all(1)
    h = trimesh.Trimesh(m.vertices, m.faces[keep], process=False)
    h.remove_unreferenced_vertices()
    return np.asarray(h.vertices, float), np.asarray(h.faces, np.int64)


def _all_meshes():
    ico = trimesh.creation.icosphere(subdivisions=2)
    cap = trimesh.creation.capsule(height=2.0, radius=1.0, count=[8, 8])
    return {
        "icosphere": (np.asarray(ico.vertices, float), np.asarray(ico.faces, np.int64)),
        "icosphere_perturbed": perturbed(ico, 0.05, seed=1),
        "capsule": (np.asarray(cap.vertices, float), np.asarray(cap.faces, np.int64)),
        "hemisphere": hemisphere(),
        "grid": grid_mesh(),
        "grid_obtuse": grid_mesh(shear=2.5),
        "grid_perturbed": grid_mesh(7, 9, shear=0.7, seed=2),
    }


MESHES = _all_meshes()
