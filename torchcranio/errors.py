"""The exceptions torchcranio raises.

Every error the library raises on purpose derives from :class:`TorchcranioError`, so a caller can
catch the whole family at once. Each subclass also derives from the builtin exception of the same
kind (``ValueError``, ``RuntimeError``, ...) so that generic handlers keep working.
"""

from __future__ import annotations

__all__ = [
    "TorchcranioError",
    "ShapeError",
    "NonFiniteError",
    "ParameterError",
    "ExpressionError",
    "ModelError",
    "NotOrthonormalError",
    "FileFormatError",
    "MeshError",
    "DegenerateInputError",
    "NumericalError",
    "ConvergenceError",
    "DependencyError",
    "OutputError",
    "UnitsError",
]


class TorchcranioError(Exception):
    """Root of every error raised by torchcranio."""


class ShapeError(TorchcranioError, ValueError):
    """A tensor or array has the wrong number of dimensions, sizes or dtype."""


class NonFiniteError(TorchcranioError, ValueError):
    """An input holds NaN or infinite values."""


class ParameterError(TorchcranioError, ValueError):
    """An argument has a value outside its allowed range or set."""


class ExpressionError(ParameterError):
    """A subset expression (e.g. a sub-model's ``"age < 15"``) is malformed or not allowed."""


class ModelError(TorchcranioError, ValueError):
    """A model's arrays are inconsistent with each other (sizes, indices, variances)."""


class NotOrthonormalError(ModelError):
    """A model basis that should be orthonormal is not."""


class FileFormatError(TorchcranioError, ValueError):
    """A file is truncated, corrupt, of an unknown format, or lacks a required field."""


class MeshError(TorchcranioError, ValueError):
    """A mesh is invalid: bad indices, degenerate or flipped faces, non-manifold edges."""


class DegenerateInputError(TorchcranioError, ValueError):
    """The input admits no meaningful answer (all points equal, too few points, ...)."""


class CoverageError(DegenerateInputError):
    """Scans do not cover the template: a model would hold vertices that no scan supports."""


class NumericalError(TorchcranioError, ArithmeticError):
    """A computation broke down numerically (singular system, loss of positive definiteness)."""


class ConvergenceError(TorchcranioError, RuntimeError):
    """An iterative method failed to converge where convergence was required."""


class DependencyError(TorchcranioError, ImportError):
    """An optional dependency needed for this feature is not installed."""


class OutputError(TorchcranioError, OSError):
    """An output file or folder cannot be written (permissions, a file in the way, disk full)."""


class UnitsError(TorchcranioError, ValueError):
    """A scan's size fits none of the length units it could be in (mm, cm, m).

    Its unit therefore cannot be read from it.
    """
