"""Checks shared by the readers of PCA model files (LYHM ``.mat``, statismo ``.h5``).

Both formats store a flattened mean (3N,), a basis (3N, K) with one column per mode and the
variances (K,); the readers differ only in where those arrays live and what they are called.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from torchcranio._checks import check_orthonormal
from torchcranio.errors import FileFormatError, ModelError, NotOrthonormalError, TorchcranioError

__all__ = ["check_pca_arrays", "corrupt_content", "pca_components"]

# What HDF5 and MATLAB readers raise on damaged content, at any access, not only on open.
_READER_ERRORS = (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError, EOFError)


@contextmanager
def corrupt_content(path: Path, what: str) -> Iterator[None]:
    """Turn a reader's own exceptions inside the block into FileFormatError naming the file.

    The library's errors pass through.
    """
    try:
        yield
    except TorchcranioError:
        raise
    except _READER_ERRORS as exc:
        raise FileFormatError(
            f"{path}: corrupt or truncated {what} ({type(exc).__name__}: {exc})"
        ) from exc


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
    if var.size == 0 or basis.size == 0:
        raise ModelError(
            f"{path}: {basis_name} / {var_name} hold no component (shapes {basis.shape}, "
            f"{var.shape}); a model needs at least one"
        )
    if basis.ndim > 2:
        raise ModelError(f"{path}: {basis_name} must be a (3N, K) matrix, got shape {basis.shape}")
    if basis.ndim < 2:  # a single mode stored as a vector
        if basis.size != mean.size:
            raise ModelError(
                f"{path}: {basis_name} has {basis.size} values, expected ({mean.size}, "
                f"{var.size}) to match {mean_name} and {var_name}"
            )
        basis = basis.reshape(mean.size, 1)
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
    from torchcranio.models.linear import orthonormalise

    comps = torch.from_numpy(np.ascontiguousarray(basis.T)).reshape(var.size, n, 3)
    sd = torch.from_numpy(np.sqrt(var))
    try:
        check_orthonormal(
            comps,
            f"{path}: the columns of {basis_name}",
            tol=tol,
            hint="; load(..., reorthonormalise=True) re-diagonalises the covariance",
        )
    except NotOrthonormalError:
        if not reorthonormalise:
            raise
        comps, sd = orthonormalise(comps, sd)
    return comps, sd
