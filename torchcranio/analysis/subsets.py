"""Subject metadata tables and safe subset expressions for demographic sub-models (§4.7.2).

A metadata table is a CSV file with one row per scan: a key column (``scan``, ``name``, ``id`` or
``subject``, else the first column) and any others (``sex``, ``age``, ...). Columns whose every
non-empty cell is a number are numeric (empty cells become NaN); the others are text.

A subset is chosen by a small expression language over the columns, parsed with :mod:`ast` and
evaluated by walking a whitelist of node types, never by ``eval``:

- comparisons ``== != < <= > >=``, chained (``15 <= age < 30``), and ``in`` / ``not in`` with a
  list or tuple of constants (``site in ['York', 'Leeds']``);
- ``and``, ``or``, ``not`` and parentheses;
- column names, and string, number, True/False constants.

Anything else (calls, attributes, subscripts, arithmetic, lambdas, comprehensions, names that are
not columns) raises :class:`~torchcranio.errors.ExpressionError`. A NaN cell compares false.
"""

from __future__ import annotations

import ast
import csv
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from torchcranio.errors import ExpressionError, FileFormatError, ParameterError

__all__ = ["MetadataTable", "read_metadata", "parse_expression", "evaluate_expression"]

KEY_COLUMNS = ("scan", "name", "id", "subject")

_COMPARE = {
    ast.Eq: np.equal,
    ast.NotEq: np.not_equal,
    ast.Lt: np.less,
    ast.LtE: np.less_equal,
    ast.Gt: np.greater,
    ast.GtE: np.greater_equal,
}


def _reject(node: ast.AST, expr: str) -> ExpressionError:
    what = type(node).__name__
    return ExpressionError(
        f"expression {expr!r}: {what} is not allowed (use column names, constants, comparisons, "
        "'in' with a list of constants, and/or/not)"
    )


def _check_node(node: ast.AST, expr: str, columns: Sequence[str] | None) -> None:
    """Raise ExpressionError unless ``node`` and its children are in the whitelist."""
    if isinstance(node, ast.Expression):
        _check_node(node.body, expr, columns)
    elif isinstance(node, ast.BoolOp):
        for v in node.values:
            _check_node(v, expr, columns)
    elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        _check_node(node.operand, expr, columns)
    elif isinstance(node, ast.Compare):
        for op, right in zip(node.ops, node.comparators):
            if isinstance(op, (ast.In, ast.NotIn)):
                if not isinstance(right, (ast.List, ast.Tuple)):
                    raise ExpressionError(
                        f"expression {expr!r}: 'in' needs a list of constants, got "
                        f"{type(right).__name__}"
                    )
                for elt in right.elts:
                    _check_constant(elt, expr)
            elif type(op) not in _COMPARE:
                raise _reject(op, expr)
            else:
                _check_operand(right, expr, columns)
        _check_operand(node.left, expr, columns)
    else:
        raise _reject(node, expr)


def _check_constant(node: ast.AST, expr: str, numeric: bool = False) -> None:
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        node = node.operand
        numeric = True
    ok = isinstance(node, ast.Constant) and isinstance(node.value, (str, int, float, bool))
    if ok and numeric and not isinstance(node.value, (int, float)):
        ok = False
    if not ok:
        raise _reject(node, expr)


def _check_operand(node: ast.AST, expr: str, columns: Sequence[str] | None) -> None:
    if isinstance(node, ast.Name):
        if columns is not None and node.id not in columns:
            raise ExpressionError(
                f"expression {expr!r}: unknown column {node.id!r}; columns: {sorted(columns)}"
            )
    else:
        _check_constant(node, expr)


def parse_expression(expr: str, columns: Sequence[str] | None = None) -> ast.Expression:
    """Parse and check a subset expression; raises ExpressionError naming what is not allowed.

    Args:
        expr: e.g. ``"sex == 'M'"``, ``"age < 15"``, ``"15 <= age < 30 and sex == 'F'"``.
        columns: the known column names (None: any name is accepted, checked on evaluation).

    Returns:
        The checked :class:`ast.Expression`.
    """
    if not isinstance(expr, str) or not expr.strip():
        raise ExpressionError(f"expression: expected a non-empty string, got {expr!r}")
    try:
        tree = ast.parse(expr.strip(), mode="eval")
    except SyntaxError as exc:
        raise ExpressionError(f"expression {expr!r}: not valid syntax ({exc.msg})") from exc
    _check_node(tree, expr, columns)
    return tree


def _value(node: ast.AST, table: Mapping[str, np.ndarray], n: int) -> Any:
    if isinstance(node, ast.Name):
        return table[node.id]
    if isinstance(node, ast.UnaryOp):  # a signed number constant
        v = node.operand.value  # type: ignore[attr-defined]
        return -v if isinstance(node.op, ast.USub) else v
    return node.value  # type: ignore[attr-defined]


def _compare(op: ast.cmpop, left: Any, right: Any, expr: str) -> np.ndarray:
    lnum = isinstance(left, (int, float)) or (
        isinstance(left, np.ndarray) and left.dtype.kind == "f"
    )
    rnum = isinstance(right, (int, float)) or (
        isinstance(right, np.ndarray) and right.dtype.kind == "f"
    )
    if lnum != rnum:
        raise ExpressionError(
            f"expression {expr!r}: compares a number with text (check the column's values and "
            "the constant's quotes)"
        )
    if not lnum and not isinstance(op, (ast.Eq, ast.NotEq)):
        raise ExpressionError(f"expression {expr!r}: text can only be compared with == or !=")
    with np.errstate(invalid="ignore"):
        return np.asarray(_COMPARE[type(op)](left, right), dtype=bool)


def _eval(node: ast.AST, table: Mapping[str, np.ndarray], n: int, expr: str) -> np.ndarray:
    if isinstance(node, ast.BoolOp):
        parts = [_eval(v, table, n, expr) for v in node.values]
        out = parts[0]
        for p in parts[1:]:
            out = (out & p) if isinstance(node.op, ast.And) else (out | p)
        return out
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.Not):
        return ~_eval(node.operand, table, n, expr)
    if isinstance(node, ast.Compare):
        out = np.ones(n, dtype=bool)
        left = _value(node.left, table, n)
        for op, right_node in zip(node.ops, node.comparators):
            if isinstance(op, (ast.In, ast.NotIn)):
                consts = [_value(e, table, n) for e in right_node.elts]  # type: ignore[attr-defined]
                vals = np.broadcast_to(np.asarray(left), (n,))
                for c in consts:
                    _compare(ast.Eq(), vals, c, expr)  # the same number/text check as ==
                hit = np.isin(vals, np.asarray(consts)) if consts else np.zeros(n, bool)
                out &= hit if isinstance(op, ast.In) else ~hit
                left = None
                continue
            right = _value(right_node, table, n)
            out &= np.broadcast_to(_compare(op, left, right, expr), (n,))
            left = right
        return out
    raise _reject(node, expr)  # pragma: no cover - the parse step rejects it first


def evaluate_expression(expr: str, table: Mapping[str, Any]) -> np.ndarray:
    """Evaluate a subset expression over the columns of a table → (S,) bool mask.

    Args:
        expr: see :func:`parse_expression`.
        table: column name → (S,) values (numbers as floats, NaN for missing; text as str).

    Returns:
        (S,) bool: which rows belong to the subset.

    Example:
        >>> evaluate_expression("age < 15", {"age": np.array([4.0, 30.0])}).tolist()
        [True, False]
    """
    cols = {k: np.asarray(v) for k, v in table.items()}
    sizes = {v.shape[0] for v in cols.values()}
    if len(sizes) > 1:
        raise ParameterError(f"table: columns of different lengths {sorted(sizes)}")
    n = sizes.pop() if sizes else 0
    tree = parse_expression(expr, list(cols))
    mask = _eval(tree.body, cols, n, expr)
    if mask.shape != (n,):  # a bare constant comparison
        mask = np.broadcast_to(mask, (n,)).copy()
    return mask


@dataclass
class MetadataTable:
    """Per-scan metadata: ``names`` (S,) scan keys and ``columns`` name → (S,) values."""

    names: list[str]
    columns: dict[str, np.ndarray]
    source: Path | None = None

    def __len__(self) -> int:
        """Return the number of scans in the table."""
        return len(self.names)

    def select(self, expr: str) -> np.ndarray:
        """(S,) bool mask of the rows matching ``expr`` (see :func:`evaluate_expression`)."""
        return evaluate_expression(expr, self.columns)

    def reindex(self, names: Sequence[str]) -> MetadataTable:
        """The rows for ``names`` in that order.

        A name missing from the table gets empty cells (NaN / ""), so it matches no condition on
        those columns.
        """
        pos = {n: i for i, n in enumerate(self.names)}
        cols: dict[str, np.ndarray] = {}
        for key, col in self.columns.items():
            fill: Any = np.nan if col.dtype.kind == "f" else ""
            out = np.array([col[pos[n]] if n in pos else fill for n in names], dtype=col.dtype)
            cols[key] = out
        return MetadataTable(list(names), cols, self.source)

    def row(self, name: str) -> dict[str, Any]:
        """One scan's values as plain Python (None for empty cells)."""
        i = self.names.index(name)
        out: dict[str, Any] = {}
        for key, col in self.columns.items():
            v = col[i]
            if col.dtype.kind == "f":
                out[key] = None if np.isnan(v) else float(v)
            else:
                out[key] = None if v == "" else str(v)
        return out


def read_metadata(path: str | os.PathLike) -> MetadataTable:
    """Read a per-scan metadata CSV (header row; one row per scan).

    Args:
        path: the CSV file. Its key column is ``scan``, ``name``, ``id`` or ``subject`` (the
            first present), else the first column; keys must be unique.

    Returns:
        :class:`MetadataTable` (numeric columns as float64 with NaN for empty cells).

    Raises:
        FileFormatError: unreadable file, no header, ragged rows or repeated keys.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise FileFormatError(f"{p}: cannot read the metadata table ({exc})") from exc
    rows = [r for r in csv.reader(text.splitlines()) if any(c.strip() for c in r)]
    if len(rows) < 1 or not rows[0]:
        raise FileFormatError(f"{p}: expected a header row (scan,sex,age,...)")
    header = [h.strip() for h in rows[0]]
    if len(set(header)) != len(header) or any(not h for h in header):
        raise FileFormatError(f"{p}: header names must be unique and non-empty, got {header}")
    body = rows[1:]
    bad = [i + 2 for i, r in enumerate(body) if len(r) != len(header)]
    if bad:
        raise FileFormatError(
            f"{p}: rows {bad[:5]} have a different number of cells than the header ({len(header)})"
        )
    key = next((k for k in KEY_COLUMNS if k in header), header[0])
    ki = header.index(key)
    names = [r[ki].strip() for r in body]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise FileFormatError(f"{p}: repeated {key!r} values {dup[:5]}")
    columns: dict[str, np.ndarray] = {}
    for j, h in enumerate(header):
        cells = [r[j].strip() for r in body]
        try:
            columns[h] = np.array([float(c) if c else np.nan for c in cells], dtype=np.float64)
        except ValueError:
            columns[h] = np.array(cells, dtype=str)
    return MetadataTable(names, columns, p)
