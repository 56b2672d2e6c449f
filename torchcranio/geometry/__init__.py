"""Mesh operators and point-set geometry.

Laplacians, mass matrices, neighbours, distances, normals, subdivision, mesh checks and the
factorised sparse least-squares solver.
"""

from torchcranio.geometry._common import from_scipy_sparse, to_scipy_sparse
from torchcranio.geometry.cleaning import MeshReport, check_mesh
from torchcranio.geometry.distance import (
    SurfaceProjection,
    closest_point_on_triangles,
    point_to_surface,
)
from torchcranio.geometry.gpa import GPAResult, generalized_procrustes
from torchcranio.geometry.laplacian import (
    cotangent_laplacian,
    edges,
    mass_matrix,
    triangle_areas,
    uniform_laplacian,
    vertex_mass,
)
from torchcranio.geometry.neighbours import (
    MutualNeighbours,
    NearestNeighbourIndex,
    Neighbours,
    mutual_nearest_neighbours,
    nearest_neighbours,
)
from torchcranio.geometry.normals import face_normals, vertex_normals

# Not re-bound: ``torchcranio.geometry.procrustes`` stays the module of ``procrustes``.
from torchcranio.geometry.procrustes import Similarity, apply_similarity, procrustes_align
from torchcranio.geometry.sparse_solve import (
    CoordinateLeastSquares,
    SparseLeastSquares,
    selection_matrix,
    sparse_least_squares,
)
from torchcranio.geometry.subdivision import loop_subdivide, loop_subdivision_matrix

__all__ = [
    "procrustes_align",
    "apply_similarity",
    "Similarity",
    "cotangent_laplacian",
    "mass_matrix",
    "vertex_mass",
    "generalized_procrustes",
    "GPAResult",
    "uniform_laplacian",
    "edges",
    "triangle_areas",
    "to_scipy_sparse",
    "from_scipy_sparse",
    "nearest_neighbours",
    "mutual_nearest_neighbours",
    "NearestNeighbourIndex",
    "Neighbours",
    "MutualNeighbours",
    "SparseLeastSquares",
    "CoordinateLeastSquares",
    "sparse_least_squares",
    "selection_matrix",
    "point_to_surface",
    "closest_point_on_triangles",
    "SurfaceProjection",
    "face_normals",
    "vertex_normals",
    "loop_subdivide",
    "loop_subdivision_matrix",
    "check_mesh",
    "MeshReport",
]
