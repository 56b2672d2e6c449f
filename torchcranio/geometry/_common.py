"""Helpers shared by the mesh operators.

Vertex validation (triangles go through :func:`torchcranio._checks.check_triangles`) and torch <->
scipy sparse conversion.

The operators in this package return ``torch`` sparse COO tensors; the direct solvers they feed
(scipy SuperLU, cholespy) work on scipy CSC/CSR matrices, so the two conversions live here once.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import torch

from torchcranio._checks import as_tensor, check_finite, check_shape, check_triangles

__all__ = ["check_vertices", "check_triangles", "to_scipy_sparse", "from_scipy_sparse"]


def check_vertices(vertices: Any, name: str = "vertices") -> torch.Tensor:
    """Validate an unbatched ``(V, 3)`` vertex array; integers become float64."""
    v = as_tensor(vertices, name)
    if not v.is_floating_point():
        v = v.double()
    check_shape(v, name, ["V", 3])
    check_finite(v, name)
    return v


def to_scipy_sparse(matrix: torch.Tensor, fmt: str = "csc") -> sp.spmatrix:
    """A scipy sparse copy (``fmt`` "csc", "csr" or "coo") of a torch sparse or dense 2-D tensor.

    Values are detached and moved to the CPU; the dtype is kept.

    Args:
        matrix: (R, C) torch sparse (COO or CSR) or dense tensor.
        fmt: "csc", "csr" or "coo".

    Returns:
        The (R, C) scipy sparse matrix.
    """
    check_shape(matrix, "matrix", ["R", "C"])
    m = matrix.detach().cpu()
    if m.layout == torch.strided:
        out = sp.coo_matrix(m.numpy())
    else:
        m = m.to_sparse_coo().coalesce()
        idx = m.indices().numpy()
        out = sp.coo_matrix((m.values().numpy(), (idx[0], idx[1])), shape=tuple(m.shape))
    return out.asformat(fmt)


def from_scipy_sparse(
    matrix: sp.spmatrix | sp.sparray,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """A coalesced torch sparse COO tensor holding the scipy sparse ``matrix``."""
    coo = sp.coo_matrix(matrix)
    idx = torch.from_numpy(np.vstack([coo.row, coo.col]).astype(np.int64))
    val = torch.from_numpy(np.ascontiguousarray(coo.data))
    if dtype is not None:
        val = val.to(dtype)
    return torch.sparse_coo_tensor(
        idx, val, coo.shape, device=device, check_invariants=False
    ).coalesce()
