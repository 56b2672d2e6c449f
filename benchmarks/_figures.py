"""Small README figures: PNGs written with a 64-colour palette (plots have few colours)."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import numpy as np


def save_small_png(figure: Any, path: str | Path, dpi: int = 80, colors: int = 64) -> Path:
    """Write a matplotlib Figure or an (H, W, 3) uint8 image as a palette PNG; returns the path."""
    from PIL import Image

    if isinstance(figure, np.ndarray):
        img = Image.fromarray(figure)
    else:
        buf = io.BytesIO()
        figure.savefig(buf, format="png", dpi=dpi)
        buf.seek(0)
        img = Image.open(buf).convert("RGB")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    img.quantize(colors=colors).save(p, optimize=True)
    return p
