"""Bilateral symmetry: symmetric topology and the T operator, symmetry-plane alignment,
point-set symmetrisation and symmetry-plane aware GPA (thesis §5.1, §5.4)."""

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
