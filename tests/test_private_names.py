"""No module imports a private name (or a private module) of another subpackage.

What one part needs from another is public there. The package's own bottom-layer helpers
(``torchcranio._checks``, ``_files``, ...) are shared by every part and exempt.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchcranio"


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def test_no_private_names_cross_subpackages():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        here = _module_name(path)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.ImportFrom) or node.level or not node.module:
                continue
            if not node.module.startswith("torchcranio.") or _part(node.module).startswith("_"):
                continue  # outside the package, or its shared bottom-layer helpers
            if _part(node.module) == _part(here):
                continue
            private_module = any(p.startswith("_") for p in node.module.split(".")[2:])
            names = [a.name for a in node.names if a.name.startswith("_")]
            if private_module or names:
                found.append(f"{here}:{node.lineno}: from {node.module} import {names or '...'}")
    assert found == []
