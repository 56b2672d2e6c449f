"""Old argument names kept for one release: a decorator that maps them to the new ones.

The public API uses one name per concept (``docs/CONVENTIONS.md``, "Names"); a function whose
argument was renamed keeps accepting the old keyword, with a :class:`DeprecationWarning` that
names the new one.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["renamed_arguments"]

F = TypeVar("F", bound=Callable[..., Any])


def renamed_arguments(**old_to_new: str) -> Callable[[F], F]:
    """Accept the old keyword names of a function's arguments, warning that they are deprecated.

    Args:
        old_to_new: old keyword → its new name (a parameter of the decorated function).

    Returns:
        A decorator; the wrapped function keeps the signature of the new one.

    Raises:
        TypeError: (from the wrapped function) an old and its new name given together.

    Example:
        >>> @renamed_arguments(n_iter="max_iter")
        ... def f(max_iter=3):
        ...     return max_iter
        >>> import warnings
        >>> with warnings.catch_warnings(record=True):
        ...     f(n_iter=5)
        5
    """

    def decorate(fn: F) -> F:
        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            for old, new in old_to_new.items():
                if old not in kwargs:
                    continue
                if new in kwargs:
                    raise TypeError(
                        f"{fn.__name__}() got both {old!r} (the deprecated name) and {new!r}"
                    )
                warnings.warn(
                    f"{fn.__name__}({old}=...) is deprecated; use {new}=...",
                    DeprecationWarning,
                    stacklevel=2,
                )
                kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        wrapper.__renamed_arguments__ = dict(old_to_new)  # type: ignore[attr-defined]
        return wrapper  # type: ignore[return-value]

    return decorate
