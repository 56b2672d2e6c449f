"""The options of each method of :func:`~torchcranio.registration.register`, as types.

One frozen dataclass per method holds that method's options and their defaults, checked once
when it is made:

- :class:`ICPD` (``method="icpd"``, thesis §4.3, Algorithm 1),
- :class:`CPDLB` (``method="cpd_lb"``, Appendix B),
- :class:`SACPDLB` (``method="sacpd_lb"``, §5.2).

``register(template, scan, method=ICPD(max_iter=10))`` runs the method with those options; the
options shared by every method (the LB projection, partial coverage, QC, the fine stage, units)
stay keyword arguments of :func:`~torchcranio.registration.register`. The older form, a method
name with flat keywords (``method="icpd", max_loops=10``), still works and warns.

The defaults of ``lam``: every method of ``register`` uses ``lam=3.0`` while the stand-alone
:func:`~torchcranio.registration.cpd.nonrigid`, :func:`~torchcranio.registration.icpd.icpd` and
:func:`~torchcranio.registration.sacpd.sacpd` default to ``lam=2.0``. They differ on purpose:
the stand-alone functions keep the value of the peer they are tested against (pycpd's
``DeformableRegistration`` uses 2 for both its kernel width and its regularisation), while
``register``'s coarse stage is followed by the LB projection and its value was chosen on the
synthetic population (``tests/registration/test_register.py``), where a stiffer prior keeps the
subsampled template from folding before the projection.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from torchcranio.errors import ParameterError
from torchcranio.registration._preflight import (
    OPTION_CHECKS,
    _flag,
    _integer,
    _number,
    check_register_options,
)
from torchcranio.registration.adaptive_template import DEFAULT_PARTS, adapt_method

__all__ = [
    "CPDLB",
    "ICPD",
    "METHOD_OPTIONS",
    "SACPDLB",
    "METHOD_KEYWORDS",
    "MethodOptions",
    "method_options",
    "split_options",
]


@dataclass(frozen=True, kw_only=True)
class MethodOptions:
    """The options every method of ``register`` shares (the base of the method dataclasses).

    Attributes:
        beta: CPD-nonrigid kernel width, in CPD's normalised units (data scaled to unit size).
        lam: CPD-nonrigid regularisation weight (normalised units; see the module notes on why
            it is 3 here and 2 in the stand-alone CPD functions).
        w: CPD's uniform outlier weight in [0, 1) (raise it for scans with many outliers).
        max_points: CPD runs on at most this many template vertices (and the scan points
            nearest to them) and its transformation is then applied to every vertex; None uses
            all points. At least 10.
        low_rank: rank of CPD-nonrigid's kernel approximation (its leading eigenpairs); None
            uses the full kernel.
        seed: seed of the subsampling and of the landmark-free placement.
    """

    name: ClassVar[str] = ""
    # Flat register() keyword → field name, where the two differ.
    flat_names: ClassVar[dict[str, str]] = {}

    beta: float = 2.0
    lam: float = 3.0
    w: float = 0.0
    max_points: int | None = 1000
    low_rank: int | None = 30
    seed: int = 0

    def __post_init__(self) -> None:
        """Check every field (ParameterError naming ``<Class>.<field>``)."""
        where = type(self).__name__
        _number(0.0)(f"{where}.beta", self.beta)
        _number(0.0)(f"{where}.lam", self.lam)
        _number(0.0, 1.0, closed=True)(f"{where}.w", self.w)
        _integer(10, none=True)(f"{where}.max_points", self.max_points)
        _integer(1, none=True)(f"{where}.low_rank", self.low_rank)
        _integer(0)(f"{where}.seed", self.seed)

    def replace(self, **changes: Any) -> MethodOptions:
        """A copy with some fields changed (checked again).

        Args:
            changes: field name → new value.

        Returns:
            A new instance of the same class.
        """
        return dataclasses.replace(self, **changes)

    def register_options(self) -> dict[str, Any]:
        """The options as ``register``'s internal keyword table (every method's keys present).

        Returns:
            Flat register keyword → value: this method's fields under their flat names, the
            other methods' keys at their defaults (unused by this method).
        """
        out = dict(_FLAT_DEFAULTS)
        for f in dataclasses.fields(self):
            out[_flat_name(type(self), f.name)] = getattr(self, f.name)
        out["adapt"] = adapt_method(out["adapt"])
        out["parts"] = DEFAULT_PARTS if out["parts"] is None else dict(out["parts"])
        return out


@dataclass(frozen=True, kw_only=True)
class ICPD(MethodOptions):
    """Options of ``method="icpd"``: adaptive template, ICPD loops, LB projection (§4.3).

    The fields shared by every method (``beta``, ``lam``, ``w``, ``max_points``, ``low_rank``,
    ``seed``) are those of :class:`MethodOptions`.

    Attributes:
        max_iter: cap on ICPD loops (flat keyword ``max_loops``). At least 1.
        tol: ICPD stops when fewer than this fraction (in [0, 1)) of the template's
            nearest-neighbour selections change in a loop (the thesis' 0.1 %; flat keyword
            ``icpd_tol``).
        hysteresis: a vertex keeps its previous scan point unless the nearest one is closer by
            more than this fraction (flat keyword ``icpd_hysteresis``). Without it near-tied
            neighbours flip from loop to loop and the changed fraction levels off at
            1-2.5 % on the synthetic scans; 0 gives the plain nearest neighbour of Algorithm 1.
        trim: leave out nearest-neighbour pairs longer than ``trim`` (> 1) × their median
            (holes, outliers); None keeps every pair as in the thesis.
        warm_start: the loops after the first refine instead of re-running a whole
            CPD-nonrigid: they start from the previous loop's σ² and use the kernel basis of
            the second loop (:func:`~torchcranio.registration.icpd.icpd`). On by default: on
            the 10 101-vertex benchmark scan (``benchmarks/registration.py``, 1 thread) the
            ICPD stage took 0.8 s instead of 3.7 s (12 loops of one or two EM iterations after
            the first, instead of 10 loops of 22), the final median TCE 0.812 mm against
            0.810; over fresh subjects 6000-6009 (``benchmarks/registration_accuracy.py``,
            1 423 vertices) the ICPD stage took 0.5 s instead of 6.9 s a scan, with the fine
            stage's median / worst subject 1.03 / 2.88 mm against 1.04 / 2.87 (before it:
            2.37 / 4.16 against 2.32 / 4.12); at 10 101 vertices (seeds 6000-6003) 0.96 /
            1.37 mm against 0.97 / 1.37. False: a whole CPD-nonrigid every loop, as
            Algorithm 1.
        adapt: the adaptive template (needs landmarks): "lb" (or True) LB mesh editing of the
            parts (eq. 4.1; needs the template's ``.regions``), "posterior" the GP posterior
            mean given the landmarks (eq. 4.2-4.3), None (or False) none. Stored as "lb",
            "posterior" or None.
        gp_fit: first fit a GP deformation of the (adapted) template to the scan
            (:func:`torchcranio.registration.gpmm.gp_fit`) and start ICPD from it.
        parts: part name → landmark names for the adaptive template; None uses
            :data:`torchcranio.registration.adaptive_template.DEFAULT_PARTS`. Stored as a
            tuple of ``(part, (names, ...))`` pairs so that the options stay hashable.
        adapt_stiffness: λ of the adaptive template's LB editing (eq. 4.1), > 0.

    Example:
        >>> ICPD(max_iter=10).tol
        0.001
        >>> ICPD(adapt=True).adapt
        'lb'
    """

    name: ClassVar[str] = "icpd"
    flat_names: ClassVar[dict[str, str]] = {
        "max_loops": "max_iter",
        "icpd_tol": "tol",
        "icpd_hysteresis": "hysteresis",
    }

    max_iter: int = 20
    tol: float = 1e-3
    hysteresis: float = 0.2
    trim: float | None = 3.0
    warm_start: bool = True
    adapt: bool | str | None = "lb"
    gp_fit: bool = False
    parts: Any = None
    adapt_stiffness: float = 1.0

    def __post_init__(self) -> None:
        """Check every field and store ``adapt`` and ``parts`` in their canonical forms."""
        super().__post_init__()
        _integer(1)("ICPD.max_iter", self.max_iter)
        _number(0.0, 1.0, closed=True)("ICPD.tol", self.tol)
        _number(0.0, closed=True)("ICPD.hysteresis", self.hysteresis)
        _number(1.0, none=True)("ICPD.trim", self.trim)
        _flag("ICPD.warm_start", self.warm_start)
        OPTION_CHECKS["adapt"]("ICPD.adapt", self.adapt)
        _flag("ICPD.gp_fit", self.gp_fit)
        OPTION_CHECKS["parts"]("ICPD.parts", None if self.parts is None else _as_mapping(self))
        _number(0.0)("ICPD.adapt_stiffness", self.adapt_stiffness)
        object.__setattr__(self, "adapt", adapt_method(self.adapt))
        if self.parts is not None:
            parts = _as_mapping(self)
            object.__setattr__(self, "parts", tuple((k, tuple(v)) for k, v in parts.items()))


@dataclass(frozen=True, kw_only=True)
class CPDLB(MethodOptions):
    """Options of ``method="cpd_lb"``: CPD-affine, CPD-nonrigid, LB projection (Appendix B).

    The fields shared by every method (``beta``, ``lam``, ``w``, ``max_points``, ``low_rank``,
    ``seed``) are those of :class:`MethodOptions`.

    Attributes:
        nonrigid: run CPD-nonrigid after CPD-affine (Appendix B, steps 1, 5 and 6 without the
            parts split); False stops at CPD-affine (flat keyword ``cpd_nonrigid``).

    Example:
        >>> CPDLB(nonrigid=False).lam
        3.0
    """

    name: ClassVar[str] = "cpd_lb"
    flat_names: ClassVar[dict[str, str]] = {"cpd_nonrigid": "nonrigid"}

    nonrigid: bool = True

    def __post_init__(self) -> None:
        """Check every field."""
        super().__post_init__()
        _flag("CPDLB.nonrigid", self.nonrigid)


@dataclass(frozen=True, kw_only=True)
class SACPDLB(MethodOptions):
    """Options of ``method="sacpd_lb"``: symmetry-aware CPD, LB projection (§5.2, Fig. 5.5).

    The fields shared by every method (``beta``, ``lam``, ``w``, ``max_points``, ``low_rank``,
    ``seed``) are those of :class:`MethodOptions`.

    Attributes:
        trim: leave out closest-point pairs longer than ``trim`` (> 1) × their median; None
            keeps every pair.

    Example:
        >>> SACPDLB(w=0.1).w
        0.1
    """

    name: ClassVar[str] = "sacpd_lb"

    trim: float | None = 3.0

    def __post_init__(self) -> None:
        """Check every field."""
        super().__post_init__()
        _number(1.0, none=True)("SACPDLB.trim", self.trim)


# Method name → its options class.
METHOD_OPTIONS: dict[str, type[MethodOptions]] = {c.name: c for c in (ICPD, CPDLB, SACPDLB)}


def _as_mapping(opts: ICPD) -> Mapping[str, Any]:
    parts = opts.parts
    if isinstance(parts, Mapping):
        return parts
    try:  # the stored form: (part, names) pairs
        return dict(parts)
    except (TypeError, ValueError):
        raise ParameterError(
            f"ICPD.parts: expected a mapping of part name → list of landmark names, got {parts!r}"
        ) from None


def _flat_name(cls: type[MethodOptions], field_name: str) -> str:
    for flat, name in cls.flat_names.items():
        if name == field_name:
            return flat
    return field_name


def _flat_defaults() -> dict[str, Any]:
    out: dict[str, Any] = {}
    for cls in (SACPDLB, CPDLB, ICPD):  # ICPD last: its trim is the documented default
        for f in dataclasses.fields(cls):
            out[_flat_name(cls, f.name)] = f.default
    return out


# Every flat method keyword of register() with its default (the fields of all methods).
_FLAT_DEFAULTS: dict[str, Any] = _flat_defaults()


def _field_names(cls: type[MethodOptions]) -> dict[str, str]:
    """Accepted keyword (flat name or field name) → field name."""
    names = {f.name: f.name for f in dataclasses.fields(cls)}
    names.update(cls.flat_names)
    return names


# Every keyword that names a method option (a field name or a flat register() name).
METHOD_KEYWORDS: frozenset[str] = frozenset(
    k for cls in METHOD_OPTIONS.values() for k in _field_names(cls)
)


def method_options(method: str | MethodOptions = "icpd", **keywords: Any) -> MethodOptions:
    """A method's options from its name and flat keywords (field names or the flat names).

    Keywords another method takes but this one does not are left out, as ``register`` always
    did (``trim`` for ``"cpd_lb"``), except ``gp_fit=True`` outside ``"icpd"``, which is refused.

    Args:
        method: "icpd", "cpd_lb" or "sacpd_lb", or an options instance (returned changed by the
            keywords).
        keywords: option name → value (``max_loops`` or ``max_iter``, ``beta``, ...).

    Returns:
        The method's :class:`MethodOptions` subclass instance.

    Raises:
        ParameterError: an unknown method, an unknown keyword, or a bad value.

    Example:
        >>> method_options("icpd", max_loops=5)
        ICPD(beta=2.0, lam=3.0, w=0.0, max_points=1000, low_rank=30, seed=0, max_iter=5, ...)
    """
    if isinstance(method, MethodOptions):
        cls, base = type(method), dataclasses.asdict(method)
    elif isinstance(method, str) and method in METHOD_OPTIONS:
        cls, base = METHOD_OPTIONS[method], {}
    else:
        raise ParameterError(f"method: expected one of {tuple(METHOD_OPTIONS)}, got {method!r}")
    unknown = sorted(set(keywords) - METHOD_KEYWORDS, key=str)
    if unknown:
        raise ParameterError(
            f"method options: unknown option(s) {unknown}; {cls.__name__} takes "
            f"{sorted(_field_names(cls))}"
        )
    if keywords.get("gp_fit") and cls is not ICPD:
        raise ParameterError(f"gp_fit: available with method='icpd', got method={cls.name!r}")
    names = _field_names(cls)
    # beta / lam None: the method's default (as register() always read them).
    fields = {
        names[k]: v
        for k, v in keywords.items()
        if k in names and not (k in ("beta", "lam") and v is None)
    }
    return cls(**{**base, **fields})


def split_options(
    method: str | MethodOptions, options: Mapping[str, Any], where: str = "options"
) -> tuple[MethodOptions, dict[str, Any]]:
    """Split a flat mapping of register keywords into the method's options and the rest.

    A pipeline configuration's ``registration: {method, options}`` section is such a mapping;
    this is how it maps onto the dataclasses (no deprecation warning: a YAML file has no
    dataclasses to name).

    Args:
        method: the method name (or an options instance the method keys then change).
        options: flat register keyword → value.
        where: the name errors give the mapping ("config.registration.options").

    Returns:
        ``(method_options, stage_options)``: the :class:`MethodOptions` instance and the
        keywords of the stages every method shares (``fill``, ``fine``, ...).

    Raises:
        ParameterError: an unknown method or a bad option value (of the method or of a stage
            option with a check in the option table), named under ``where``.
    """
    check_register_options(options, where)
    flat = METHOD_KEYWORDS
    mine = {k: v for k, v in options.items() if k in flat}
    rest = {k: v for k, v in options.items() if k not in flat}
    try:
        opts = method_options(method, **mine)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from None
    return opts, rest


def resolve_method(
    method: str | MethodOptions, keywords: Mapping[str, Any], caller: str = "register"
) -> MethodOptions:
    """``register``'s entry: its ``method`` argument and flat method keywords as one instance.

    Flat method keywords warn (DeprecationWarning) naming the dataclass to use instead.

    Args:
        method: a method name or a :class:`MethodOptions` instance.
        keywords: the flat keywords ``register`` received beyond its own.
        caller: the function's name, for the TypeError on an unknown keyword.

    Returns:
        The method's options.

    Raises:
        TypeError: a keyword that is no option of any method (as for any function).
        ParameterError: a bad method or value; flat keywords beside an options instance.
    """
    unknown = sorted(set(keywords) - METHOD_KEYWORDS, key=str)
    if unknown:
        raise TypeError(f"{caller}() got an unexpected keyword argument {unknown[0]!r}")
    if isinstance(method, MethodOptions):
        if type(method) not in METHOD_OPTIONS.values():
            known = [c.__name__ for c in METHOD_OPTIONS.values()]
            raise ParameterError(
                f"method: expected a method name or one of {known}, got {type(method).__name__}"
            )
        if keywords:
            raise ParameterError(
                f"{sorted(keywords)}: give the method's options in {type(method).__name__}(...) "
                "only, not also as keywords"
            )
        return method
    opts = method_options(method, **keywords)
    if keywords:
        cls = type(opts)
        names = _field_names(cls)
        given = ", ".join(f"{names[k]}=..." for k in keywords if k in names)
        warnings.warn(
            f"{caller}(method={cls.name!r}, {'=..., '.join(sorted(keywords))}=...): method options "
            f"as flat keywords are deprecated; pass method={cls.__name__}({given}) "
            "(torchcranio.registration.options)",
            DeprecationWarning,
            stacklevel=3,
        )
    return opts
