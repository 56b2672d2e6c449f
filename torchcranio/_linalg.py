"""Small dense linear-algebra helpers shared by model building and model metrics."""

from __future__ import annotations

import torch

__all__ = ["eigh_descending"]


def eigh_descending(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenvalues (descending) and eigenvectors (columns) of a symmetric matrix.

    Runs LAPACK on one thread: the S x S problems here are small next to the Gram products,
    and a threaded tridiagonalisation was measured 10x slower on a shared, busy machine
    (1 212 x 1 212: 19.6 s on two threads, 1.5 s on one).
    """
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        evals, evecs = torch.linalg.eigh(a)
    finally:
        torch.set_num_threads(threads)
    return evals.flip(0), evecs.flip(1)
