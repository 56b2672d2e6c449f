"""registration."""

# Dense correspondence (thesis §4.3, §5.2, Appendix B). The public names are loaded on first
# use, so that ``torchcranio.registration.options`` (what a build configuration is checked with)
# does not pull in every method's dependencies (scipy.spatial, the symmetry package).
#
# Several functions share their module's name (``register``, ``icpd``, ``sacpd``, ...):
# ``torchcranio.registration.register(...)`` is the function, as it was when these names were
# bound eagerly, and the modules stay importable by their full paths.

from __future__ import annotations

import importlib
import sys
import types
from typing import Any

_LAZY: dict[str, str] = {
    "CPDLB": "torchcranio.registration.options",
    "ICPD": "torchcranio.registration.options",
    "MethodOptions": "torchcranio.registration.options",
    "SACPDLB": "torchcranio.registration.options",
    "adaptive_template": "torchcranio.registration.adaptive_template",
    "icpd": "torchcranio.registration.icpd",
    "laplacian_editing": "torchcranio.registration.lb_projection",
    "lb_projection": "torchcranio.registration.lb_projection",
    "place": "torchcranio.registration.placement",
    "register": "torchcranio.registration.register",
    "RegistrationResult": "torchcranio.registration.register",
    "RegistrationBatch": "torchcranio.registration.register",
    "sacpd": "torchcranio.registration.sacpd",
}
# Names that are both a submodule and the function in it.
_SHARED = {name for name, module in _LAZY.items() if module.rsplit(".", 1)[1] == name}


class _Package(types.ModuleType):
    def __setattr__(self, name: str, value: Any) -> None:
        # The import system binds each imported submodule onto its package; for the shared
        # names the package keeps the function instead.
        if name in _SHARED and isinstance(value, types.ModuleType):
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        setattr(sys.modules[__name__], name, value)
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "CPDLB",
    "ICPD",
    "MethodOptions",
    "SACPDLB",
    "adaptive_template",
    "icpd",
    "laplacian_editing",
    "lb_projection",
    "place",
    "register",
    "RegistrationResult",
    "RegistrationBatch",
    "sacpd",
]
