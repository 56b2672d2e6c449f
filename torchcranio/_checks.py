"""Input validation shared by every public function.

Public entry points validate once, through these helpers, and raise typed errors whose messages
name the argument, what was expected and what was received. Inner functions trust their inputs.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from torchcranio.errors import (
    DegenerateInputError,
    MeshError,
    NonFiniteError,
    NotOrthonormalError,
    ParameterError,
    ShapeError,
    TorchcranioError,
)

__all__ = [
    "ORTHONORMAL_TOL",
    "as_tensor",
    "check_finite",
    "check_dtype",
    "check_points",
    "check_point_pair",
    "check_point_set",
    "check_indices",
    "check_shape",
    "check_triangles",
    "check_orthonormal",
    "check_spread",
    "check_landmark_indices",
    "check_mapping",
]

# Largest |VᵀWV - I| accepted as orthonormal (float32-stored bases of 10⁵ rows reach ~1e-5).
ORTHONORMAL_TOL = 1e-4

_Error = type[TorchcranioError]


def as_tensor(
    x: Any,
    name: str,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Convert ``x`` (tensor, numpy array or nested sequence) to a tensor.

    Float inputs keep their precision unless ``dtype`` is given; integer or boolean inputs are
    converted to ``dtype`` when it is given. Raises :class:`ShapeError` if ``x`` cannot be read as
    a numeric array.
    """
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            arr = np.asarray(x)
        except Exception as exc:  # ragged sequences and the like
            raise ShapeError(
                f"{name}: expected an array-like of numbers, got {type(x).__name__}"
            ) from exc
        if arr.dtype == object or not (
            np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_
        ):
            raise ShapeError(f"{name}: expected numbers, got an array of dtype {arr.dtype}")
        if np.issubdtype(arr.dtype, np.complexfloating):
            raise ShapeError(f"{name}: expected real numbers, got complex dtype {arr.dtype}")
        if arr.dtype.byteorder == ">" or arr.dtype.kind == "u" and arr.dtype.itemsize > 1:
            # torch reads neither big-endian nor wide unsigned arrays: widen to int64 / native.
            arr = arr.astype(arr.dtype.newbyteorder("=") if arr.dtype.kind == "f" else np.int64)
        # np.ascontiguousarray would promote 0-d arrays to 1-d; keep scalars scalar.
        t = torch.from_numpy(np.array(arr, order="C", copy=True))
    if t.is_complex():
        raise ShapeError(f"{name}: expected real numbers, got complex dtype {t.dtype}")
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype if dtype is not None else t.dtype, device=device)
    return t


def check_finite(x: torch.Tensor, name: str, error: _Error = NonFiniteError) -> None:
    """Raise :class:`NonFiniteError` (or ``error``) if ``x`` holds NaN or Inf."""
    if x.is_floating_point() and not bool(torch.isfinite(x).all()):
        n_bad = int((~torch.isfinite(x)).sum())
        raise error(f"{name}: {n_bad} of {x.numel()} values are NaN or infinite")


def check_dtype(x: torch.Tensor, name: str, kind: str, error: _Error = ShapeError) -> None:
    """Raise :class:`ShapeError` (or ``error``) unless ``x`` is of ``kind`` "float" or "int".

    Model files use it on their stored tensors: a basis read as integers (a header edited from
    F32 to I32) would otherwise be converted to floats of 1e9 without a word.
    """
    ok = (
        x.is_floating_point()
        if kind == "float"
        else not (x.is_floating_point() or x.is_complex() or x.dtype == torch.bool)
    )
    if not ok:
        want = "a floating dtype" if kind == "float" else "an integer dtype"
        raise error(f"{name}: expected {want}, got {x.dtype}")


# Pattern entries that match any number (≥ 0) of dimensions, kornia's "*".
_ANY_DIMS = ("*", "...")

ShapePattern = Sequence[int | str | None]


def _optional(entry: Any) -> bool:
    return isinstance(entry, str) and entry.endswith("?") and entry[:-1].isidentifier()


def _pattern_text(pattern: ShapePattern) -> str:
    """The pattern as the docstrings write it: ``(B, N, 3)``, ``(N, 3) or (B, N, 3)``."""
    entries = list(pattern)
    n_opt = next((i for i, e in enumerate(entries) if not _optional(e)), len(entries))
    forms = []
    for k in range(n_opt, -1, -1):  # fewest dimensions first
        kept = [e[:-1] if _optional(e) else e for e in entries[k:]]
        text = ", ".join("*" if e is None else str(e) for e in kept)
        forms.append(f"({text},)" if len(kept) == 1 else f"({text})")
    return " or ".join(forms)


def _split_pattern(pattern: ShapePattern, ndim: int) -> list[tuple[int | str | None, int]] | None:
    """(entry, axis) pairs of a pattern laid over ``ndim`` axes; None when the rank cannot fit."""
    if isinstance(pattern, str):
        raise ParameterError(f"pattern: expected a sequence of entries, got the string {pattern!r}")
    entries = list(pattern)
    wild = [i for i, e in enumerate(entries) if isinstance(e, str) and e in _ANY_DIMS]
    n_opt = next((i for i, e in enumerate(entries) if not _optional(e)), len(entries))
    if len(wild) > 1 or (wild and n_opt) or any(_optional(e) for e in entries[n_opt:]):
        raise ParameterError(
            "pattern: at most one '*' or '...', or optional leading symbols ('B?'), got "
            f"{list(entries)}"
        )
    for e in entries:
        if not (isinstance(e, str) and e in _ANY_DIMS):
            _entry_size(e[:-1] if _optional(e) else e)  # a malformed entry is an error anyway
    if n_opt:
        # Optional leading symbols: the tensor may lack the first few of them.
        drop = len(entries) - ndim
        if not 0 <= drop <= n_opt:
            return None
        kept = [e[:-1] if _optional(e) else e for e in entries[drop:]]
        return list(zip(kept, range(ndim)))
    if not wild:
        return list(zip(entries, range(ndim))) if ndim == len(entries) else None
    i = wild[0]
    tail = len(entries) - i - 1
    if ndim < len(entries) - 1:
        return None
    return list(zip(entries[:i], range(i))) + list(zip(entries[i + 1 :], range(ndim - tail, ndim)))


def _entry_size(entry: int | str | None) -> int | str | None:
    """An entry as an exact size (int), a symbol (str) or a wildcard (None)."""
    if isinstance(entry, bool):
        raise ParameterError(f"pattern: expected sizes or symbols, got {entry!r}")
    if entry is None:
        return None
    if isinstance(entry, int):
        return entry
    if isinstance(entry, str) and entry.isdigit():
        return int(entry)
    if isinstance(entry, str) and entry.isidentifier():
        return entry
    raise ParameterError(f"pattern: expected sizes, symbols or '*', got {entry!r}")


@functools.lru_cache(maxsize=1024)
def _compiled(pattern: tuple, ndim: int) -> tuple[tuple[int | str | None, int], ...] | None:
    """The pattern laid over ``ndim`` axes as (size or symbol or None, axis); cached."""
    laid = _split_pattern(pattern, ndim)
    return None if laid is None else tuple((_entry_size(e), axis) for e, axis in laid)


def check_shape(
    x: Any,
    name_or_pattern: str | ShapePattern,
    pattern: ShapePattern | None = None,
    *,
    name: str | None = None,
    dims: dict[str, int] | None = None,
) -> dict[str, int]:
    """Check ``x.shape`` against a symbolic pattern (kornia's ``KORNIA_CHECK_SHAPE``).

    Two call forms: ``check_shape(x, "points", ["B", "N", "3"])`` and
    ``check_shape(x, ["B", "N", "3"], name="points")``. Pattern entries:

    - an integer, or a string of digits (``"3"``): that exact size;
    - a symbol (``"B"``, ``"N"``): any size, but the same size everywhere the symbol appears,
      in this pattern and in ``dims``;
    - ``None``: any size;
    - ``"*"`` or ``"..."`` (at most once): any number of dimensions, leading ones say;
    - a symbol ending in ``?`` (leading entries only): a dimension that may be absent, as
      in the library's unbatched-or-batched inputs: ``["B?", "N", 3]`` is ``(N, 3) or
      (B, N, 3)``.

    Args:
        x: the tensor (anything with a ``.shape``).
        name_or_pattern: the argument's name (first form) or the pattern (second form).
        pattern: the pattern, in the first form.
        name: the argument's name, in the second form (default ``"x"``).
        dims: symbol → size bindings shared between calls (say a template's and a scan's
            ``"B"``). Symbols the check binds are added to it once the whole pattern matched.

    Returns:
        The bindings: ``dims`` itself when given (updated), else a new dict.

    Raises:
        ShapeError: the rank or a size does not match; the message names the argument, the
            pattern, the shape received and the symbol or dimension that disagreed.

    Example:
        >>> dims = check_shape(torch.zeros(2, 5, 3), "template", ["B", "N", "3"])
        >>> check_shape(torch.zeros(2, 7, 3), "scan", ["B", "M", "3"], dims=dims)
        {'B': 2, 'N': 5, 'M': 7}
    """
    if isinstance(name_or_pattern, str):
        if pattern is None:
            raise ParameterError("pattern: expected a shape pattern after the argument's name")
        label = name_or_pattern
    else:
        pattern, label = name_or_pattern, name or "x"
    shared = {} if dims is None else dims
    if not hasattr(x, "shape"):
        want = _pattern_text(pattern)
        raise ShapeError(f"{label}: expected a tensor of shape {want}, got {type(x).__name__}")
    shape = tuple(int(d) for d in x.shape)
    if isinstance(pattern, str):
        raise ParameterError(f"pattern: expected a sequence of entries, got the string {pattern!r}")
    if any(isinstance(e, bool) for e in pattern):  # True == 1 would share 1's cached entry
        raise ParameterError(f"pattern: expected sizes or symbols, got {list(pattern)}")
    laid = _compiled(tuple(pattern), len(shape))
    if laid is None:
        rank = f"{len(shape)} dimension{'' if len(shape) == 1 else 's'}"
        raise ShapeError(f"{label}: expected shape {_pattern_text(pattern)}, got {shape} ({rank})")
    bound: dict[str, tuple[int, int]] = {}  # symbol → (size, axis) in this pattern
    for want_size, axis in laid:
        size = shape[axis]
        if want_size is None or want_size == size:
            continue
        if isinstance(want_size, int):
            raise ShapeError(
                f"{label}: expected shape {_pattern_text(pattern)}, got {shape} (dimension {axis} "
                f"must be {want_size}, got {size})"
            )
        if want_size in bound:
            first, at = bound[want_size]
            if first != size:
                raise ShapeError(
                    f"{label}: expected shape {_pattern_text(pattern)}, got {shape} ({want_size} "
                    f"is {first} at dimension {at} but {size} at dimension {axis})"
                )
        elif want_size in shared and shared[want_size] != size:
            raise ShapeError(
                f"{label}: expected shape {_pattern_text(pattern)} with {want_size} = "
                f"{shared[want_size]} (as in the other arguments), got {shape} ({want_size} = "
                f"{size} at dimension {axis})"
            )
        else:
            bound[want_size] = (size, axis)
    for symbol, (size, _) in bound.items():
        shared.setdefault(symbol, size)
    return shared


def check_points(
    x: Any,
    name: str,
    dims: Sequence[int] = (2, 3),
    dtype: torch.dtype | None = None,
    min_points: int = 1,
) -> tuple[torch.Tensor, bool]:
    """Validate a point set given as ``(N, D)`` or batched ``(B, N, D)``.

    Returns the points as a floating tensor of shape ``(B, N, D)`` and whether the input was
    batched, so that callers can return unbatched results for unbatched inputs. Integer inputs
    become the default float dtype unless ``dtype`` is given.
    """
    t = as_tensor(x, name)
    if not t.is_floating_point():
        t = t.to(dtype or torch.get_default_dtype())
    elif dtype is not None:
        t = t.to(dtype)
    check_shape(t, name, ["B?", "N", "D"])
    if t.shape[-1] not in dims:
        raise ShapeError(
            f"{name}: expected the last dimension D in {tuple(dims)}, got shape {tuple(t.shape)}"
        )
    if t.shape[-2] < min_points:
        raise ShapeError(
            f"{name}: expected at least {min_points} points, got shape {tuple(t.shape)}"
        )
    check_finite(t, name)
    batched = t.dim() == 3
    return (t if batched else t.unsqueeze(0)), batched


def check_point_set(
    x: Any,
    name: str,
    dims: Sequence[int] = (2, 3),
    dtype: torch.dtype | None = None,
    min_points: int = 1,
) -> torch.Tensor:
    """Validate one point set ``(N, D)`` (a mesh's vertices, an outline) where no batch is allowed.

    Returns it as a floating ``(N, D)`` tensor.

    The same checks as :func:`check_points`; a ``(B, N, D)`` input raises :class:`ShapeError`.
    """
    t, batched = check_points(x, name, dims, dtype, min_points)
    if batched:
        d = str(dims[0]) if len(dims) == 1 else "D"
        raise ShapeError(f"{name}: expected one (N, {d}) point set, got shape {tuple(t.shape)}")
    return t[0]


def check_point_pair(
    a: Any,
    b: Any,
    names: tuple[str, str] = ("a", "b"),
    dims: Sequence[int] = (2, 3),
    *,
    dims_b: Sequence[int] | None = None,
    dtype: torch.dtype | None = None,
    promote: bool = True,
    min_points: int = 1,
    expand: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Validate two point sets and broadcast their batches: the library's one batching rule.

    Each set is ``(N, D)`` or ``(B, N, D)`` (checked by :func:`check_points`). An unbatched set,
    or a batch of one, is shared by every item of the other set's batch: ``(N, D)`` against
    ``(B, M, D)`` gives ``(B, N, D)`` and ``(B, M, D)``; two batches of different sizes B ≠ B'
    (neither 1) raise :class:`ShapeError`, as do different D unless ``dims_b`` is given.

    Args:
        a: the first set, ``(N, D)`` or ``(B, N, D)``.
        b: the second set, ``(M, D)`` or ``(B, M, D)``.
        names: the two arguments' names, for the messages.
        dims: allowed D of ``a`` (and of ``b`` unless ``dims_b`` is given).
        dims_b: allowed D of ``b`` when it differs from ``a``'s (image and model points), in
            which case the two D are not compared.
        dtype: the floating dtype of both; None keeps theirs (integers become the default).
        promote: with ``dtype`` None, True casts both to their promoted dtype, False casts
            ``b`` to ``a``'s.
        min_points: fewest points in each set.
        expand: broadcast both to the common batch (views, no copy); False returns them as
            checked, ``(1 or B, N, D)`` and ``(1 or B, M, D)``.

    Returns:
        ``(a (B, N, D), b (B, M, D), batched)``, on ``a``'s device; ``batched`` is whether
        either input was batched (return unbatched results otherwise).

    Example:
        >>> a, b, batched = check_point_pair(torch.zeros(5, 3), torch.ones(4, 7, 3), ("a", "b"))
        >>> a.shape, b.shape, batched
        (torch.Size([4, 5, 3]), torch.Size([4, 7, 3]), True)
    """
    name_a, name_b = names
    x, xb = check_points(a, name_a, dims, dtype, min_points)
    y_dtype = dtype if dtype is not None or promote else x.dtype
    y, yb = check_points(b, name_b, dims if dims_b is None else dims_b, y_dtype, min_points)
    if promote and dtype is None:
        common = torch.promote_types(x.dtype, y.dtype)
        x = x.to(common)
        y = y.to(common)
    y = y.to(x.device)
    if dims_b is None and x.shape[-1] != y.shape[-1]:
        raise ShapeError(
            f"{name_a} and {name_b}: dimensions differ, got {tuple(x.shape)} and {tuple(y.shape)}"
        )
    if x.shape[0] != y.shape[0] and 1 not in (x.shape[0], y.shape[0]):
        raise ShapeError(
            f"{name_a} and {name_b}: batch sizes differ, got {tuple(x.shape)} and {tuple(y.shape)}"
        )
    if expand:
        n = max(x.shape[0], y.shape[0])
        x, y = x.expand(n, -1, -1), y.expand(n, -1, -1)
    return x, y, xb or yb


def check_vertex_mask(mask: Any, n: int, name: str) -> torch.Tensor:
    """Read a per-vertex mask as an (n,) bool tensor (nonzero is True); else a ShapeError."""
    m = as_tensor(mask, name).bool().reshape(-1)
    if m.shape != (n,):
        raise ShapeError(f"{name}: expected ({n},) bool, got {tuple(m.shape)}")
    return m


def check_indices(idx: Any, n: int, name: str) -> torch.Tensor:
    """Validate a 1-D integer index tensor into a range of size ``n``; returns it as int64."""
    t = as_tensor(idx, name)
    if t.is_floating_point() or t.dtype == torch.bool:
        raise ShapeError(f"{name}: expected integer indices, got dtype {t.dtype}")
    t = t.long().reshape(-1) if t.dim() == 0 else t.long()
    if t.dim() != 1:
        raise ShapeError(f"{name}: expected a 1-D index array, got shape {tuple(t.shape)}")
    if t.numel() and (int(t.min()) < 0 or int(t.max()) >= n):
        raise ParameterError(
            f"{name}: indices must lie in [0, {n}), got range [{int(t.min())}, {int(t.max())}]"
        )
    return t


def check_triangles(
    triangles: Any,
    n_vertices: int | None,
    name: str = "triangles",
    *,
    device: torch.device | str | None = None,
    integral_floats: bool = False,
    error: _Error | None = None,
) -> torch.Tensor:
    """Validate an ``(F, 3)`` triangle index array against ``n_vertices``; returns int64.

    The one triangle check of the library: meshes, models, model files and the mesh operators
    all use it. Shape and dtype faults raise :class:`ShapeError`, indices out of range
    :class:`MeshError` (both replaced by ``error`` when given, e.g. ``ModelError`` in a model
    file). ``integral_floats`` accepts float arrays holding whole numbers (MATLAB stores faces
    as doubles); a fractional index is always an error, never truncated. A transposed (3, F)
    array is an error too: reshaping it would scramble the triangles.
    """
    f = as_tensor(triangles, name)
    if f.numel() == 0 and tuple(f.shape) in ((0,), (0, 3)):
        # An empty list reads as float64 in numpy: "no triangles" whatever its dtype.
        return torch.zeros((0, 3), dtype=torch.long, device=device or f.device)
    if f.is_floating_point() and integral_floats:
        check_finite(f, name, error or ShapeError)
        if not bool((f == f.round()).all()):
            raise (error or ShapeError)(
                f"{name}: expected whole-number vertex indices, got fractional values such as "
                f"{float(f[f != f.round()][0])!r}"
            )
        f = f.long()
    if f.is_floating_point() or f.dtype == torch.bool:
        raise (error or ShapeError)(f"{name}: expected integer vertex indices, got dtype {f.dtype}")
    if f.dim() != 2 or f.shape[1] != 3:
        hint = (
            " (stored transposed? expected one row per triangle)"
            if f.dim() == 2 and (f.shape[0] == 3)
            else ""
        )
        raise (error or ShapeError)(f"{name}: expected shape (F, 3), got {tuple(f.shape)}{hint}")
    f = f.long()
    if device is not None:
        f = f.to(device)
    if f.numel():
        lo, hi = int(f.min()), int(f.max())
        if lo < 0 or (n_vertices is not None and hi >= n_vertices):
            hint = (
                " (1-based indices? subtract 1)"
                if n_vertices is not None and (hi >= n_vertices and lo >= 1)
                else ""
            )
            want = "≥ 0" if n_vertices is None else f"in [0, {n_vertices})"
            raise (error or MeshError)(
                f"{name}: indices must lie {want}, got range [{lo}, {hi}]{hint}"
            )
    return f


def check_orthonormal(
    components: torch.Tensor,
    name: str,
    weights: torch.Tensor | None = None,
    tol: float = ORTHONORMAL_TOL,
    error: _Error = NotOrthonormalError,
    hint: str = "",
) -> None:
    """Raise :class:`NotOrthonormalError` unless the basis (K, N, D) is orthonormal.

    Orthonormal in the metric of the per-vertex ``weights`` (N,): ``max |Cᵀ W C − I| ≤ tol``,
    accumulated in float64.
    """
    k, _, d = components.shape
    flat = components.detach().reshape(k, -1).double()
    if weights is not None:
        wc = weights.detach().double().repeat_interleave(d)
        gram = (flat * wc) @ flat.T
    else:
        gram = flat @ flat.T
    err = float((gram - torch.eye(k, dtype=gram.dtype, device=gram.device)).abs().max())
    if not err <= tol:
        raise error(
            f"{name}: the basis is not orthonormal (max |VᵀV - I| = {err:.3g} > {tol:g}){hint}"
        )


def check_spread(
    points: torch.Tensor,
    name: str,
    min_rank: int = 1,
    rtol: float = 1e-3,
) -> torch.Tensor:
    """Check that a point set (N, D) is spread over at least ``min_rank`` dimensions.

    Computed in float64 on the centred points: the set "coincides" when its RMS radius is at the
    rounding level of its coordinates (whatever the units), and spans fewer than ``min_rank``
    dimensions when the ``min_rank``-th singular value is below ``rtol`` times the first
    (collinear landmarks: ``min_rank=2``; a flat scan: 3). Raises
    :class:`DegenerateInputError` naming ``name``; returns the (D,) singular values.
    """
    x = points.detach().double()
    if x.shape[0] == 0:
        raise DegenerateInputError(f"{name}: expected points, got none")
    centred = x - x.mean(0)
    radius = float(centred.square().sum(-1).mean().sqrt())
    magnitude = float(x.abs().max())
    eps = torch.finfo(points.dtype if points.is_floating_point() else torch.float64).eps
    if not radius > 16 * eps * magnitude or radius == 0.0:
        raise DegenerateInputError(
            f"{name}: all {x.shape[0]} points coincide (RMS spread {radius:.3g} at coordinates "
            f"of magnitude {magnitude:.3g})"
        )
    sv = torch.linalg.svdvals(centred)
    if min_rank > 1:
        shape = {2: "on one line (collinear)", 3: "on one plane"}.get(
            min_rank, f"in fewer than {min_rank} dimensions"
        )
        if x.shape[0] < min_rank + 1 or sv.numel() < min_rank:
            raise DegenerateInputError(
                f"{name}: expected at least {min_rank + 1} points spanning {min_rank} dimensions, "
                f"got {x.shape[0]}"
            )
        if not float(sv[min_rank - 1]) > rtol * float(sv[0]):
            ratio = float(sv[min_rank - 1]) / float(sv[0])
            raise DegenerateInputError(
                f"{name}: the {x.shape[0]} points lie {shape} (singular-value ratio {ratio:.2g} ≤ "
                f"{rtol:g})"
            )
    return sv


def check_mapping(value: Any, name: str, error: _Error = ParameterError) -> dict[str, Any]:
    """``value`` as a dict (None gives ``{}``).

    Raises ``error`` naming ``name`` for lists, strings and other non-mappings (JSON metadata that
    is not an object, say).
    """
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise error(f"{name}: expected a mapping (JSON object), got {type(value).__name__}")
    return dict(value)


def check_landmark_indices(
    landmarks: Any, n: int, name: str = "landmarks", error: _Error = ParameterError
) -> dict[str, int]:
    """A name → vertex index mapping checked against ``n`` vertices; returns ``{str: int}``.

    Whole numbers (Python, numpy or 0-d torch integers, or floats such as 3.0) are accepted;
    strings, booleans, fractions, sequences and indices outside [0, n) raise ``error``.
    """
    out: dict[str, int] = {}
    for key, value in check_mapping(landmarks, name, error).items():
        idx = (
            value.item()
            if isinstance(value, (torch.Tensor, np.ndarray))
            and (value.size == 1 if isinstance(value, np.ndarray) else value.numel() == 1)
            else value
        )
        if isinstance(idx, float) and idx.is_integer():
            idx = int(idx)
        if isinstance(idx, bool) or not isinstance(idx, (int, np.integer)):
            raise error(f"{name}[{key!r}]: expected a vertex index, got {value!r}")
        if not 0 <= int(idx) < n:
            raise error(f"{name}[{key!r}]: vertex index {int(idx)} outside [0, {n})")
        out[str(key)] = int(idx)
    return out
