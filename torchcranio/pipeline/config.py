"""Configuration of the model-building job (:func:`torchcranio.pipeline.build_from_scans`).

A configuration is a YAML file (``configs/build_model.yaml`` documents every key) or the same
structure as a dict. :func:`load_config` reads it, fills the defaults and checks every key once,
raising :class:`~torchcranio.errors.ParameterError` that names the key and the value received;
the job itself then trusts the checked :class:`BuildConfig`.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchcranio.errors import FileFormatError, ParameterError

__all__ = [
    "BuildConfig",
    "DEFAULTS",
    "EXECUTORS",
    "SECTION_CHECKS",
    "landmark_file_for",
    "load_config",
    "registration_options",
]

EXECUTORS = ("serial", "processes", "dask")
# texture.mode: no colour model, per-vertex colours, or UV texture maps (thesis §4.5).
TEXTURE_MODES = (None, "vertex", "uv")

# Every key with its default; nested sections mirror configs/build_model.yaml.
DEFAULTS: dict[str, Any] = {
    "scans": None,
    "output": None,
    "template": {"synthetic": 30, "mesh": None, "landmarks": None, "regions": None},
    "require_landmarks": True,
    # passes: 2 registers every scan again from a model of the first pass's results.
    "registration": {"method": "cpd_lb", "options": {}, "passes": 1},
    # registration_checks: reject a scan whose registration QC failed (res.qc["passed"]);
    # min_vertex_support: without a fill, refuse a model in which a template vertex is
    # supported by fewer than this fraction of the accepted scans.
    "qc": {
        "max_nearest_point_error": None,
        "max_landmark_error": None,
        "registration_checks": True,
        "min_vertex_support": 0.5,
    },
    "model": {
        "file": "model.safetensors",
        "weighted": True,
        "scale": False,
        "n_components": None,
    },
    "metrics": {"enabled": True, "max_components": None, "n_samples": 200, "seed": 0},
    "execution": {
        "executor": "serial",
        "workers": 1,
        "threads": 1,
        "address": None,
        "dask_processes": True,
    },
    "texture": {"mode": None, "size": 1024, "dilation": 4},
    "resume": True,
    "save_meshes": True,
    "progress": False,
    # Relative paths of a YAML file: from its own folder ("config") or the current one ("cwd").
    "paths_relative_to": "config",
    # Sub-models (torchcranio.pipeline.submodels): a per-scan CSV and name → subset / region.
    "metadata": None,
    "submodels": None,
}

_SECTIONS = {k for k, v in DEFAULTS.items() if isinstance(v, dict)}


@dataclass
class BuildConfig:
    """A checked configuration (see ``configs/build_model.yaml`` for the meaning of each key).

    Attributes:
        scans: the items: ``(name, mesh, landmarks)`` triples where ``mesh`` is a path or an
            in-memory mesh and ``landmarks`` a path, a name → position mapping or None.
        output: the output folder.
        template, registration, qc, model, metrics, execution: the checked sections (dicts).
        require_landmarks, resume, save_meshes, progress: flags.
        source: the YAML file the configuration came from, if any.
    """

    scans: list[tuple[str, Any, Any]]
    output: Path
    template: dict[str, Any]
    registration: dict[str, Any]
    qc: dict[str, Any]
    model: dict[str, Any]
    metrics: dict[str, Any]
    execution: dict[str, Any]
    texture: dict[str, Any] = field(
        default_factory=lambda: {"mode": None, "size": 1024, "dilation": 4}
    )
    require_landmarks: bool = True
    resume: bool = True
    save_meshes: bool = True
    progress: bool = False
    source: Path | None = None
    raw: dict[str, Any] = field(default_factory=dict)
    metadata: Path | None = None
    submodels: list[Any] = field(default_factory=list)

    @property
    def registration_method(self) -> Any:
        """The registration method's options dataclass that the section maps onto.

        An :class:`~torchcranio.registration.options.ICPD`,
        :class:`~torchcranio.registration.options.CPDLB` or
        :class:`~torchcranio.registration.options.SACPDLB`.
        """
        return registration_options(self.registration)[0]

    def summary(self) -> dict[str, Any]:
        """The JSON-serialisable part of the configuration (for the report)."""
        return {
            "output": str(self.output),
            "n_scans": len(self.scans),
            "template": {
                k: (str(v) if isinstance(v, Path) else v) for k, v in self.template.items()
            },
            "registration": self.registration,
            "qc": self.qc,
            "model": self.model,
            "metrics": self.metrics,
            "execution": self.execution,
            "texture": self.texture,
            "require_landmarks": self.require_landmarks,
            "resume": self.resume,
            "source": None if self.source is None else str(self.source),
            "metadata": None if self.metadata is None else str(self.metadata),
            "submodels": {
                s.name: {"where": s.where, "region": None if s.region is None else list(s.region)}
                for s in self.submodels
            },
        }


def _merge(defaults: dict[str, Any], given: Mapping[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(given) - set(defaults), key=str)
    if unknown:
        raise ParameterError(f"config: unknown key(s) {unknown}; known keys: {sorted(defaults)}")
    out = copy.deepcopy(defaults)
    for key, value in given.items():
        if key in _SECTIONS and key != "template" and value is not None:
            if not isinstance(value, Mapping):
                raise ParameterError(
                    f"config.{key}: expected a mapping, got {type(value).__name__}"
                )
            extra = sorted(set(value) - set(defaults[key]), key=str)
            if extra:
                raise ParameterError(
                    f"config.{key}: unknown key(s) {extra}; known keys: {sorted(defaults[key])}"
                )
            out[key].update(value)
        elif value is not None or key in ("scans", "output"):
            out[key] = value
    return out


def _flag(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise ParameterError(f"config.{name}: expected true or false, got {value!r}")
    return value


def _int(value: Any, name: str, low: int, allow_none: bool = False) -> int | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        what = f"an integer >= {low}" + (" or null" if allow_none else "")
        raise ParameterError(f"config.{name}: expected {what}, got {value!r}")
    return value


def _positive(value: Any, name: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
        raise ParameterError(f"config.{name}: expected a positive number or null, got {value!r}")
    return float(value)


def _path(value: Any, name: str, base: Path | None) -> Path:
    if not isinstance(value, (str, os.PathLike)):
        raise ParameterError(f"config.{name}: expected a path, got {type(value).__name__}")
    p = Path(value).expanduser()
    return p if p.is_absolute() or base is None else base / p


def landmark_file_for(mesh_path: Path) -> Path | None:
    """The landmark file that goes with a scan.

    ``<stem>.json``, ``<stem>.pp`` or ``<stem>_landmarks.json`` next to it.
    """
    for candidate in (
        mesh_path.with_suffix(".json"),
        mesh_path.with_suffix(".pp"),
        mesh_path.with_name(mesh_path.stem + "_landmarks.json"),
    ):
        if candidate.is_file():
            return candidate
    return None


def _scan_items(value: Any, base: Path | None) -> list[tuple[str, Any, Any]]:
    """Items from a folder, a list of paths / entries / meshes, or a name → mesh mapping."""
    from torchcranio.io.meshes import MESH_SUFFIXES

    if value is None:
        raise ParameterError("config.scans: required (a folder, a list of scans or of meshes)")
    if isinstance(value, (str, os.PathLike)):
        folder = _path(value, "scans", base)
        if not folder.is_dir():
            raise ParameterError(f"config.scans: {folder} is not a folder")
        files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)
        if not files:
            raise ParameterError(
                f"config.scans: no mesh files ({', '.join(MESH_SUFFIXES)}) in {folder}"
            )
        items = [(p.stem, p, landmark_file_for(p)) for p in files]
        _check_names(items, [str(p) for p in files])
        return items
    return _listed_scan_items(value, base)


def _entry_item(entry: Mapping[str, Any], i: int, base: Path | None) -> tuple[str, Any, Any]:
    """One ``{mesh, landmarks, name}`` entry of the scan list as an item."""
    where = f"scans[{i}]"
    extra = sorted(set(entry) - {"name", "mesh", "landmarks"}, key=str)
    if extra:
        raise ParameterError(
            f"config.{where}: unknown key(s) {extra}; known: mesh, landmarks, name"
        )
    mesh = entry["mesh"]
    lms = entry.get("landmarks")
    if isinstance(mesh, (str, os.PathLike)):
        mesh = _path(mesh, f"{where}.mesh", base)
        if lms is None:
            lms = landmark_file_for(mesh)
    elif not hasattr(mesh, "vertices"):
        raise ParameterError(
            f"config.{where}.mesh: expected a path or a mesh, got {type(mesh).__name__}"
        )
    if isinstance(lms, (str, os.PathLike)):
        lms = _path(lms, f"{where}.landmarks", base)
    default = mesh.stem if isinstance(mesh, Path) else f"scan_{i:04d}"
    return str(entry.get("name") or default), mesh, lms


def _listed_scan_items(value: Any, base: Path | None) -> list[tuple[str, Any, Any]]:
    """Items from a list of paths / entries / meshes, or a name → mesh mapping."""
    if isinstance(value, Mapping):
        value = [{"name": str(k), "mesh": v} for k, v in value.items()]
    if not isinstance(value, (list, tuple)) or not value:
        raise ParameterError(
            f"config.scans: expected a folder, a non-empty list or a mapping, got {value!r}"
        )
    items: list[tuple[str, Any, Any]] = []
    sources: list[str] = []
    for i, entry in enumerate(value):
        sources.append(str(entry) if isinstance(entry, (str, os.PathLike)) else f"scans[{i}]")
        where = f"scans[{i}]"
        if isinstance(entry, (str, os.PathLike)):
            p = _path(entry, where, base)
            items.append((p.stem, p, landmark_file_for(p)))
            sources[-1] = str(p)
        elif isinstance(entry, Mapping) and "mesh" in entry:
            items.append(_entry_item(entry, i, base))
            mesh = items[-1][1]
            if isinstance(mesh, Path):
                sources[-1] = f"scans[{i}] ({mesh})"
        elif hasattr(entry, "vertices"):
            items.append((f"scan_{i:04d}", entry, None))
        else:
            raise ParameterError(
                f"config.{where}: expected a path, a {{mesh, landmarks, name}} mapping or a mesh, "
                f"got {type(entry).__name__}"
            )
    _check_names(items, sources)
    return items


def _check_names(items: list[tuple[str, Any, Any]], sources: list[str]) -> None:
    """Scan names become file names under ``registered/``.

    Each must be a plain name, and no two may be equal, even in case (``a.ply`` and ``A.obj`` would
    share one file on macOS and Windows). A clash lists every file involved.
    """
    names = [n for n, _, _ in items]
    bad = [n for n in names if not n or any(c in n for c in '/\\:*?"<>|') or n.startswith(".")]
    if bad:
        raise ParameterError(f"config.scans: names must be plain file names, got {bad}")
    groups: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        groups.setdefault(n.lower(), []).append(i)
    clashes = [idx for idx in groups.values() if len(idx) > 1]
    if clashes:
        lines = "; ".join(
            f"{names[idx[0]]!r}: " + ", ".join(sources[i] for i in idx) for idx in clashes
        )
        raise ParameterError(
            f"config.scans: {len(clashes)} scan name(s) are used by more than one scan, whose "
            f"results would overwrite each other in registered/ ({lines}); rename the files or "
            "give each entry a name"
        )


def _template(value: Any, base: Path | None) -> dict[str, Any]:
    if isinstance(value, int) and not isinstance(value, bool):
        value = {"synthetic": value}
    elif isinstance(value, (str, os.PathLike)):
        value = {"mesh": value}
    if not isinstance(value, Mapping):
        raise ParameterError(
            f"config.template: expected a mapping (synthetic: RES, or mesh: + landmarks:), got "
            f"{value!r}"
        )
    extra = sorted(set(value) - {"synthetic", "mesh", "landmarks", "regions"}, key=str)
    if extra:
        raise ParameterError(
            f"config.template: unknown key(s) {extra}; known: synthetic, mesh, landmarks, regions"
        )
    regions = value.get("regions")
    if regions is not None and (
        not isinstance(regions, (list, tuple))
        or not regions
        or not all(isinstance(r, str) for r in regions)
    ):
        raise ParameterError(
            f"config.template.regions: expected a list of region names (e.g. [face, eyes, nose, "
            f"mouth]) or null, got {regions!r}"
        )
    regions = None if regions is None else list(regions)
    if value.get("mesh") is not None:
        out: dict[str, Any] = {
            "synthetic": None,
            "mesh": _path(value["mesh"], "template.mesh", base),
        }
        lms = value.get("landmarks")
        out["landmarks"] = None if lms is None else _path(lms, "template.landmarks", base)
        for key in ("mesh", "landmarks"):
            if out[key] is not None and not out[key].is_file():
                raise ParameterError(f"config.template.{key}: no such file {out[key]}")
        out["regions"] = regions
        return out
    res = value.get("synthetic", DEFAULTS["template"]["synthetic"])
    return {
        "synthetic": _int(res, "template.synthetic", 4),
        "mesh": None,
        "landmarks": None,
        "regions": regions,
    }


def _registration(section: Mapping[str, Any]) -> dict[str, Any]:
    """Check the registration section.

    A method name and flat options that map onto the method's dataclass
    (:mod:`torchcranio.registration.options`) and register()'s stage keywords.
    """
    import inspect

    from torchcranio.registration.options import METHOD_KEYWORDS, split_options
    from torchcranio.registration.register import METHODS, register

    if section["method"] not in METHODS:
        raise ParameterError(
            f"config.registration.method: expected one of {METHODS}, got {section['method']!r}"
        )
    options = section["options"]
    if options is None:
        options = {}
    if not isinstance(options, Mapping):
        raise ParameterError(f"config.registration.options: expected a mapping, got {options!r}")
    allowed = METHOD_KEYWORDS | {
        n
        for n, p in inspect.signature(register).parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    }
    extra = sorted(set(options) - allowed, key=str)
    if extra:
        raise ParameterError(
            f"config.registration.options: unknown option(s) {extra}; register() takes "
            f"{sorted(allowed)}"
        )
    # Every value checked against the option table, the method's options by its dataclass.
    split_options(section["method"], options, "config.registration.options")
    from torchcranio.pipeline.second_pass import check_passes

    passes = check_passes(section["passes"], options)
    return {"method": section["method"], "options": dict(options), "passes": passes}


def registration_options(registration: Mapping[str, Any]) -> tuple[Any, dict[str, Any]]:
    """A checked registration section as register()'s arguments.

    Args:
        registration: ``{"method": name, "options": flat mapping}`` (:attr:`BuildConfig.
            registration`, or a job's task).

    Returns:
        ``(method, stage_options)``: the method's options dataclass
        (:class:`~torchcranio.registration.options.ICPD`, ...) for ``register(method=...)`` and
        the keywords of the stages every method shares.
    """
    from torchcranio.registration.options import split_options

    return split_options(
        registration["method"], registration.get("options") or {}, "registration.options"
    )


def _qc(section: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in section.items():
        if k == "registration_checks":
            out[k] = _flag(v, f"qc.{k}")
        elif k == "min_vertex_support":
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ParameterError(f"config.qc.{k}: expected a fraction in [0, 1], got {v!r}")
            out[k] = float(v)
        else:
            out[k] = _positive(v, f"qc.{k}")
    return out


def _model(section: Mapping[str, Any]) -> dict[str, Any]:
    model = dict(section)
    name = model["file"]
    if (
        not isinstance(name, str)
        or not name.endswith(".safetensors")
        or Path(name).name != name
        or name.startswith(".")
    ):
        raise ParameterError(
            f"config.model.file: expected a plain file name ending in .safetensors, got {name!r}"
        )
    model["weighted"] = _flag(model["weighted"], "model.weighted")
    model["scale"] = _flag(model["scale"], "model.scale")
    model["n_components"] = _int(model["n_components"], "model.n_components", 1, True)
    return model


def _metrics(section: Mapping[str, Any]) -> dict[str, Any]:
    metrics = dict(section)
    metrics["enabled"] = _flag(metrics["enabled"], "metrics.enabled")
    metrics["max_components"] = _int(metrics["max_components"], "metrics.max_components", 1, True)
    metrics["n_samples"] = _int(metrics["n_samples"], "metrics.n_samples", 1)
    metrics["seed"] = _int(metrics["seed"], "metrics.seed", 0)
    return metrics


def _execution(section: Mapping[str, Any]) -> dict[str, Any]:
    ex = dict(section)
    if ex["executor"] not in EXECUTORS:
        raise ParameterError(
            f"config.execution.executor: expected one of {EXECUTORS}, got {ex['executor']!r}"
        )
    ex["workers"] = _int(ex["workers"], "execution.workers", 1)
    ex["threads"] = _int(ex["threads"], "execution.threads", 1, True)
    ex["dask_processes"] = _flag(ex["dask_processes"], "execution.dask_processes")
    address = ex["address"]
    if address is not None and (
        not isinstance(address, str) or "://" not in address and ":" not in address
    ):
        raise ParameterError(
            f"config.execution.address: expected a scheduler address such as "
            f"'tcp://host:8786' or null, got {address!r}"
        )
    return ex


def _texture(section: Mapping[str, Any]) -> dict[str, Any]:
    tex = dict(section)
    if tex["mode"] not in TEXTURE_MODES:
        raise ParameterError(
            f"config.texture.mode: expected one of {TEXTURE_MODES}, got {tex['mode']!r}"
        )
    tex["size"] = _int(tex["size"], "texture.size", 8)
    tex["dilation"] = _int(tex["dilation"], "texture.dilation", 0)
    return tex


# Section name → check of its merged values (defaults filled in, unknown keys already refused)
# returning the checked dict that becomes the BuildConfig field of that name. load_config runs
# every check before the job touches a file; a new section joins with a DEFAULTS entry, a
# BuildConfig field and one line here.
SECTION_CHECKS: dict[str, Callable[[Mapping[str, Any]], dict[str, Any]]] = {
    "registration": _registration,
    "qc": _qc,
    "model": _model,
    "metrics": _metrics,
    "execution": _execution,
    "texture": _texture,
}
_FLAGS = ("require_landmarks", "resume", "save_meshes", "progress")


def load_config(config: str | os.PathLike | Mapping[str, Any], **overrides: Any) -> BuildConfig:
    """Read, complete and check a build configuration.

    Args:
        config: a YAML file path, or a dict with the same keys (relative paths in a YAML file
            are read from the file's folder; in a dict, from the working folder).
        overrides: top-level keys replacing the configuration's (e.g. ``output=...``); a
            section given here (``execution={"workers": 4}``) updates that section.

    Returns:
        :class:`BuildConfig`.

    Example:
        >>> cfg = load_config({"scans": "scans/", "output": "out/"})   # doctest: +SKIP
        >>> cfg.registration["method"]   # doctest: +SKIP
        'cpd_lb'
    """
    source = None
    base: Path | None = None
    if isinstance(config, (str, os.PathLike)):
        import yaml

        source = Path(config)
        if not source.is_file():
            raise FileFormatError(f"{source}: no such configuration file")
        try:
            data = yaml.safe_load(source.read_text(encoding="utf-8"))
        except yaml.YAMLError as exc:
            raise FileFormatError(f"{source}: not valid YAML ({exc})") from exc
        if not isinstance(data, Mapping):
            raise FileFormatError(f"{source}: expected a mapping of keys at the top level")
        base = source.resolve().parent
    elif isinstance(config, Mapping):
        data = config
    else:
        raise ParameterError(f"config: expected a YAML path or a dict, got {type(config).__name__}")
    data = dict(data)
    for key, value in overrides.items():
        if key in _SECTIONS and key != "template" and isinstance(data.get(key), Mapping):
            if not isinstance(value, Mapping):
                raise ParameterError(
                    f"overrides.{key}: expected a mapping, got {type(value).__name__}"
                )
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    merged = _merge(DEFAULTS, data)
    if merged["paths_relative_to"] not in ("config", "cwd"):
        raise ParameterError(
            "config.paths_relative_to: expected 'config' or 'cwd', got "
            f"{merged['paths_relative_to']!r}"
        )
    if source is not None and merged["paths_relative_to"] == "cwd":
        base = Path.cwd()

    if merged["output"] is None:
        raise ParameterError("config.output: required (the folder the job writes to)")
    output = _path(merged["output"], "output", base)
    if output.exists() and not output.is_dir():
        raise ParameterError(f"config.output: {output} exists and is not a folder")
    checked = {name: check(merged[name]) for name, check in SECTION_CHECKS.items()}
    flags = {name: _flag(merged[name], name) for name in _FLAGS}

    from torchcranio.pipeline.submodels import check_submodel_config

    metadata, submodels = check_submodel_config(merged["metadata"], merged["submodels"], base)
    return BuildConfig(
        scans=_scan_items(merged["scans"], base),
        output=output,
        template=_template(merged["template"], base),
        **checked,
        **flags,
        source=source,
        raw=merged,
        metadata=metadata,
        submodels=submodels,
    )
