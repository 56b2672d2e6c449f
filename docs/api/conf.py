"""Sphinx configuration of the torchcranio API reference (``sphinx-build -W -b html docs/api OUT``).

The pages are generated from the docstrings (autodoc, Google style through napoleon); the
conventions page is ``docs/CONVENTIONS.md``, read by myst-parser.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

import torchcranio  # noqa: E402

project = "torchcranio"
author = "torchcranio contributors"
copyright = "torchcranio contributors"
version = release = torchcranio.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build"]

# Google-style docstrings only (the ruff pydocstyle convention of the package).
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_rtype = False
# "Attributes:" sections become fields of the class entry, not separate entries that would
# repeat the ones autodoc makes for dataclass and NamedTuple fields.
napoleon_use_ivar = True

# Each page documents the objects defined in its modules (not the names a module re-exports), so
# that every object has one entry; ``__all__`` lists are not used for that reason.
autodoc_default_options = {
    "members": True,
    "undoc-members": False,
    "show-inheritance": True,
    "ignore-module-all": True,
}
autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
# Keep the signatures readable: the hints are strings (``from __future__ import annotations``).
autodoc_type_aliases: dict[str, str] = {}

myst_heading_anchors = 2

html_theme = "alabaster"
html_title = f"torchcranio {release}"
html_static_path: list[str] = []
