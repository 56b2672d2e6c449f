"""Bilateral symmetry (thesis §5.1, §5.4).

Symmetric topology and the T operator, symmetry-plane alignment, point-set symmetrisation and
symmetry-plane aware GPA.
"""

from torchcranio.symmetry.plane import align_symmetry_plane, plane_alignment, symmetry_plane
from torchcranio.symmetry.sagpa import SAGPAResult, rotation_x, sa_gpa, x_rotation_angle
from torchcranio.symmetry.symmetrise import symmetrise
from torchcranio.symmetry.topology import (
    SymmetricTopology,
    check_symmetry,
    from_reduced,
    reduced_size,
    reflect,
    symmetric_topology,
    symmetrise_average,
    symmetry_index_sets,
    to_reduced,
)

__all__ = [
    "align_symmetry_plane",
    "plane_alignment",
    "symmetry_plane",
    "SAGPAResult",
    "rotation_x",
    "sa_gpa",
    "x_rotation_angle",
    "symmetrise",
    "SymmetricTopology",
    "check_symmetry",
    "from_reduced",
    "reduced_size",
    "reflect",
    "symmetric_topology",
    "symmetrise_average",
    "symmetry_index_sets",
    "to_reduced",
]
