"""Imports run one way, down the layers of ``torchcranio._layers.LAYERS``, with no cycle.

Read statically (ast) from every module of the package, including imports inside functions and
module names handed to lazy loaders as strings.
"""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

from torchcranio._layers import LAYERS, layer_of

_TABLE = "torchcranio._layers"
PACKAGE = Path(__file__).resolve().parents[1] / "torchcranio"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The longest existing module that ``name`` (a module, or a module plus attribute) names."""
    while name:
        if name in MODULES:
            return name
        if "." not in name:
            return None
        name = name.rsplit(".", 1)[0]
    return None


def _imports(module: str, path: Path, eager_only: bool = False) -> list[tuple[str, int]]:
    """(imported module, line) for every import of the package that ``module`` makes."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    nodes = tree.body if eager_only else list(ast.walk(tree))
    found: list[tuple[str, int]] = []
    for node in nodes:
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                origin = ".".join(base + ([node.module] if node.module else []))
            else:
                origin = node.module or ""
            names = [f"{origin}.{alias.name}" for alias in node.names] or [origin]
        elif not eager_only and isinstance(node, ast.Constant) and isinstance(node.value, str):
            # A module named in a string: importlib.import_module("..."), lazy-name tables
            # (the layer table itself names modules without importing them).
            if node.value in MODULES and node.value != "torchcranio" and module != _TABLE:
                names = [node.value]
        for name in names:
            if name == "torchcranio" or name.startswith("torchcranio."):
                target = _resolve(name)
                if target is not None and target != module:
                    found.append((target, node.lineno))
    return found


@functools.cache
def _graph() -> dict[str, list[tuple[str, int]]]:
    return {module: _imports(module, path) for module, path in MODULES.items()}


def test_every_module_has_a_layer():
    unplaced = sorted(m for m in MODULES if layer_of(m) is None)
    assert not unplaced, f"modules with no layer in torchcranio._layers.LAYERS: {unplaced}"


def test_the_table_names_each_part_once():
    parts = [part for layer in LAYERS for part in layer]
    assert len(parts) == len(set(parts))
    assert [part for part in parts if part not in MODULES] == []  # no stale entry


def _upward(graph: dict[str, list[tuple[str, int]]]) -> list[str]:
    found = set()
    for module, imports in graph.items():
        here = layer_of(module)
        for target, line in imports:
            there = layer_of(target)
            if here is not None and there is not None and there[0] > here[0]:
                found.add(f"{module}:{line} imports {target} (layer {here[0]} -> {there[0]})")
    return sorted(found)


def _part_edges(graph: dict[str, list[tuple[str, int]]]) -> dict[str, set[str]]:
    edges: dict[str, set[str]] = {}
    for module, imports in graph.items():
        here = layer_of(module)
        for target, _ in imports:
            there = layer_of(target)
            if here and there and here[1] != there[1]:
                edges.setdefault(here[1], set()).add(there[1])
    return edges


def test_no_upward_import():
    upward = _upward(_graph())
    assert not upward, "imports that run up the layers:\n" + "\n".join(upward)


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in edges.get(node, ()):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(edges):
        if node not in index:
            visit(node)
    return found


def test_no_cycle_between_parts():
    assert _cycles(_part_edges(_graph())) == []


def test_the_checks_catch_a_planted_fault():
    # geometry importing the models runs up; registration and metrics importing each other is
    # a cycle inside one layer.
    graph = {
        "torchcranio.geometry.probe": [("torchcranio.models.linear", 7)],
        "torchcranio.registration.probe": [("torchcranio.metrics.model", 1)],
        "torchcranio.metrics.model": [("torchcranio.registration.probe", 2)],
    }
    assert _upward(graph) == [
        "torchcranio.geometry.probe:7 imports torchcranio.models.linear (layer 2 -> 4)"
    ]
    assert _cycles(_part_edges(graph)) == [["torchcranio.metrics", "torchcranio.registration"]]


def test_the_root_imports_only_the_bottom_at_import_time():
    # Importing any submodule runs the root's module-level code first; what it pulls in
    # eagerly must not reach past the bottom layers (the model-class table imports nothing
    # but the errors).
    seen: set[str] = set()
    todo = ["torchcranio"]
    heavy = []
    while todo:
        module = todo.pop()
        for target, line in _imports(module, MODULES[module], eager_only=True):
            if target in seen:
                continue
            seen.add(target)
            todo.append(target)
            if module != "torchcranio" and layer_of(target)[0] > 1:
                heavy.append(f"{module}:{line} imports {target}")
    assert not heavy, heavy


@pytest.mark.parametrize(
    "source, expected",
    [
        ("from torchcranio.geometry import laplacian", "torchcranio.geometry.laplacian"),
        ("from torchcranio.geometry import mass_matrix", "torchcranio.geometry"),
        ("from ..models.linear import LinearModel", "torchcranio.models.linear"),
        ("def f():\n    import torchcranio.io.meshes", "torchcranio.io.meshes"),
        ("_LAZY = {'x': 'torchcranio.models.profile'}", "torchcranio.models.profile"),
    ],
)
def test_the_reader_sees_each_form_of_import(tmp_path, source, expected):
    path = tmp_path / "probe.py"
    path.write_text(source)
    assert [t for t, _ in _imports("torchcranio.symmetry.probe", path)] == [expected]
