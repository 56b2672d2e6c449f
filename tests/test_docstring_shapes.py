"""Every public function that takes a tensor states the shapes it expects in its docstring.

"Public" is what a subpackage's ``__all__`` lists. A function takes a tensor when a parameter is
annotated with a tensor or array type, or with ``Any``, the library's annotation for the
array-likes that ``as_tensor`` reads (except the parameters that by their name hold an object:
a model, a path, a client or overrides). Its docstring must then hold a parenthesised shape such
as ``(B, N, 3)`` or ``(N,)``.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
import re

import torchcranio

# A parenthesised, comma-separated shape: (B, N, 3), (N,), (..., 3, 3), (2·n, V, 3).
SHAPE = re.compile(r"\((?:\s*[\w·+*.\-…']+\s*,)+\s*(?:[\w·+*.\-…']+)?\s*\)")
ARRAY_ANNOTATION = re.compile(r"Tensor|ndarray|ArrayLike|^Any$")
OBJECT_NAMES = {"model", "path", "client", "overrides"}


def _subpackages() -> list[str]:
    return sorted(
        m.name
        for m in pkgutil.iter_modules(torchcranio.__path__)
        if m.ispkg and not m.name.startswith("_")
    )


def _takes_a_tensor(func: object) -> bool:
    for p in inspect.signature(func).parameters.values():
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD) or p.name in OBJECT_NAMES:
            continue
        if isinstance(p.annotation, str) and ARRAY_ANNOTATION.search(p.annotation):
            return True
    return False


def _public_functions():
    for sub in _subpackages():
        module = importlib.import_module(f"torchcranio.{sub}")
        for name in getattr(module, "__all__", []):
            obj = getattr(module, name)
            if inspect.isfunction(obj):
                yield f"torchcranio.{sub}.{name}", obj


def test_the_shape_pattern_reads_the_docstring_forms():
    for text in ("(B, N, 3)", "(N,)", "(..., 3, 3)", "(2·n_subjects, V, 3)", "(B, k) or (k,)"):
        assert SHAPE.search(text), text
    for text in ("(default 0.5)", "(millimetres)", "()", "no shape here"):
        assert not SHAPE.search(text), text


def test_every_public_function_taking_a_tensor_documents_its_shapes():
    checked, offenders = 0, []
    for qualname, func in _public_functions():
        if not _takes_a_tensor(func):
            continue
        checked += 1
        if not SHAPE.search(inspect.getdoc(func) or ""):
            offenders.append(f"{qualname} ({func.__module__})")
    assert checked > 100  # the scan found the library's functions
    assert offenders == [], "no shape in the docstring of:\n" + "\n".join(offenders)
