"""What kind of model file a path holds, read from its first bytes (no reader imported)."""

from __future__ import annotations

import os
from pathlib import Path

from torchcranio.errors import FileFormatError

__all__ = ["detect_format"]

_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def _check_file(path: str | os.PathLike) -> Path:
    p = Path(path)
    if not p.exists():
        raise FileFormatError(f"{p}: no such file")
    if not p.is_file():
        raise FileFormatError(f"{p}: not a regular file")
    return p


def detect_format(path: str | os.PathLike) -> str:
    """``"native"``, ``"mat5"``, ``"mat73"`` or ``"statismo"``, read from the file's first bytes."""
    p = _check_file(path)
    with p.open("rb") as fh:
        head = fh.read(1024)
    if head.startswith(b"MATLAB 5.0 MAT-file") or head[:116].startswith(b"MATLAB 5"):
        return "mat5"
    if head.startswith(b"MATLAB 7.3 MAT-file") or head[512:520] == _HDF5_SIGNATURE:
        return "mat73"
    if head.startswith(_HDF5_SIGNATURE):
        return "statismo"
    if len(head) >= 10:
        size = int.from_bytes(head[:8], "little")
        if 0 < size < 100_000_000 and head[8:9] == b"{":
            return "native"
    if len(head) == 0:
        raise FileFormatError(f"{p}: the file is empty")
    raise FileFormatError(
        f"{p}: unknown model format (expected native .safetensors, LYHM .mat or statismo .h5)"
    )
