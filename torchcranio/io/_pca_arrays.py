"""Checks shared by the readers of PCA model files (LYHM ``.mat``, statismo ``.h5``).

Both formats store a flattened mean (3N,), a basis (3N, K) with one column per mode and the
variances (K,); the readers differ only in where those arrays live and what they are called.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torchcranio.errors import ModelError, NotOrthonormalError

__all__ = ["check_pca_arrays", "pca_components"]


def check_pca_arrays(
    mean: np.ndarray,
    basis: np.ndarray,
    var: np.ndarray,
    path: Path,
    names: tuple[str, str, str],
) -> tuple[int, np.ndarray]:
    """Check that mean (3N,), basis (3N, K) and var (K,) agree; return N and the 2-D basis.

    ``names`` are the file's names for the three arrays, used in the error messages.
    """
    mean_name, basis_name, var_name = names
    if mean.size == 0 or mean.size % 3:
        raise ModelError(f"{path}: {mean_name} must hold 3N values, got {mean.size}")
    basis = basis.reshape(mean.size, -1) if basis.ndim < 2 else basis
    if basis.shape != (mean.size, var.size):
        raise ModelError(
            f"{path}: {basis_name} has shape {basis.shape}, expected ({mean.size}, {var.size}) "
            f"to match {mean_name} and {var_name}"
        )
    if (var < 0).any():
        raise ModelError(f"{path}: {var_name} holds negative variances (min {var.min():.3g})")
    return mean.size // 3, basis


def pca_components(
    basis: np.ndarray,
    var: np.ndarray,
    n: int,
    path: Path,
    basis_name: str,
    reorthonormalise: bool,
    tol: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(K, N, 3) components and (K,) standard deviations from a checked basis and variances.

    A basis further than ``tol`` from orthonormal raises NotOrthonormalError unless
    ``reorthonormalise``, which re-diagonalises the covariance it spans.
    """
    from torchcranio.models.linear import orthonormalise, orthonormality_error

    comps = torch.from_numpy(np.ascontiguousarray(basis.T)).reshape(var.size, n, 3)
    sd = torch.from_numpy(np.sqrt(var))
    err = orthonormality_error(comps)
    if err > tol:
        if not reorthonormalise:
            raise NotOrthonormalError(
                f"{path}: the columns of {basis_name} are not orthonormal (max |VᵀV - I| = "
                f"{err:.3g}); load(..., reorthonormalise=True) re-diagonalises the covariance"
            )
        comps, sd = orthonormalise(comps, sd)
    return comps, sd
