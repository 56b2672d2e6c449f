"""One item of the model-building job: register the template to one scan and write the result.

:func:`register_item` is what every executor runs (a loop, a process pool, a Dask worker). It
takes and returns plain data (paths, arrays, JSON-like dicts), reads its scan and the template
itself, writes the registered vertices to ``<output>/registered/<name>.safetensors`` the moment
they exist (through a temporary file and an atomic rename, so a killed job never leaves a
half-written result that a rerun would trust) and never raises: a failure comes back as a record
with the error, so one bad scan cannot stop the batch.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
import traceback
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchcranio._files import TEMPORARY_NAME, atomic_write
from torchcranio.errors import DegenerateInputError, FileFormatError, ParameterError
from torchcranio.structures import Mesh

__all__ = [
    "REGISTERED_FOLDER",
    "checksum",
    "fingerprint",
    "load_template",
    "read_registered",
    "register_item",
    "registered_path",
    "remove_stale_temporaries",
]

REGISTERED_FOLDER = "registered"
_META_KEY = "torchcranio_registration"
_TEMPLATES: dict[str, Mesh] = {}


def registered_path(output: str | os.PathLike, name: str) -> Path:
    """Where the registered vertices of item ``name`` are written."""
    return Path(output) / REGISTERED_FOLDER / f"{name}.safetensors"


def load_template(spec: Mapping[str, Any]) -> Mesh:
    """The template mesh of a template section; cached per process.

    The section is ``synthetic: RES`` or ``mesh:`` + ``landmarks:``; the mesh has ``.landmarks`` as
    name → vertex index.
    """
    key = json.dumps(dict(spec), sort_keys=True, default=str)
    if key in _TEMPLATES:
        return _TEMPLATES[key]
    if spec.get("mesh") is None:
        from torchcranio.synthetic import head_template

        tpl: Mesh = head_template(int(spec["synthetic"]))
    else:
        from torchcranio.io import load_landmarks, load_mesh

        tpl = load_mesh(spec["mesh"], dtype=torch.float64)
        if spec.get("landmarks") is not None:
            tpl.landmarks = _as_indices(load_landmarks(spec["landmarks"]), tpl, spec["landmarks"])
    if spec.get("regions"):
        tpl = restrict_template(tpl, spec["regions"])
    _TEMPLATES[key] = tpl
    return tpl


def observed_runs(observed: torch.Tensor) -> list[list[int]]:
    """A (V,) bool mask as ``[[start, stop], ...]`` runs of True (compact in a JSON report)."""
    m = observed.detach().cpu().bool().numpy().astype(np.int8)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], m, [0]])))
    return [[int(a), int(b)] for a, b in zip(edges[::2], edges[1::2])]


def observed_mask(runs: Sequence[Sequence[int]], n_vertices: int) -> torch.Tensor:
    """The (V,) bool mask of :func:`observed_runs`."""
    out = torch.zeros(n_vertices, dtype=torch.bool)
    for a, b in runs:
        out[int(a) : int(b)] = True
    return out


def restrict_template(template: Mesh, regions: Sequence[str]) -> Mesh:
    """The part of a template made of the named regions (``template: {regions: [...]}``).

    Its vertices, the triangles with all three corners in it, and the landmarks, regions and mirror
    pairs that fall inside it, renumbered.

    Raises:
        ParameterError: a region the template does not have, or regions holding no triangle.
    """
    from torchcranio.registration.partial import region_mask

    keep = region_mask(template, list(regions))
    new = torch.full((template.n_vertices,), -1, dtype=torch.long)
    new[keep] = torch.arange(int(keep.sum()))
    tri = template.triangles[keep[template.triangles].all(1)]
    if tri.shape[0] == 0:
        raise ParameterError(f"template.regions: {list(regions)} hold no whole triangle")
    sym = None
    if template.sym is not None and bool(keep[template.sym].eq(keep).all()):
        sym = new[template.sym[keep]]
    return Mesh(
        vertices=template.vertices[keep].clone(),
        triangles=new[tri],
        landmarks={
            n: int(new[int(i)])
            for n, i in template.landmarks.items()
            if isinstance(i, int) and bool(keep[i])
        },  # fmt: skip
        regions={
            n: new[ids[keep[ids]]] for n, ids in template.regions.items() if bool(keep[ids].any())
        },  # fmt: skip
        sym=sym,
    )


def _as_indices(landmarks: Mapping[str, Any], mesh: Mesh, where: Any) -> dict[str, int]:
    """Template landmarks as vertex indices (positions snap to the nearest vertex)."""
    out: dict[str, int] = {}
    for name, value in landmarks.items():
        if isinstance(value, int):
            if value >= mesh.n_vertices:
                raise FileFormatError(
                    f"{where}: landmark {name!r} index {value} is out of range for a template "
                    f"of {mesh.n_vertices} vertices"
                )
            out[name] = value
        else:
            d = (mesh.vertices - torch.as_tensor(value, dtype=mesh.vertices.dtype)).norm(dim=1)
            out[name] = int(d.argmin())
    return out


def _check_landmark_names(scan: str, names: Any, known: Mapping[str, Any]) -> None:
    """A landmark name the template does not know is a typo until shown otherwise.

    Refuse it, with the closest known names, rather than drop it.
    """
    import difflib

    unknown = [str(n) for n in names if n not in known]
    if not unknown:
        return
    hints = []
    for n in unknown:
        close = difflib.get_close_matches(n, [str(k) for k in known], n=3, cutoff=0.5)
        hints.append(f"{n!r} (closest: {', '.join(close)})" if close else f"{n!r}")
    raise ParameterError(
        f"scan {scan!r}: unknown landmark name(s) {', '.join(hints)}; the template's are "
        f"{sorted(known)}"
    )


def _as_positions(landmarks: Mapping[str, Any], vertices: torch.Tensor) -> dict[str, torch.Tensor]:
    """Scan landmarks as (3,) positions (vertex indices look up the scan's vertices)."""
    out: dict[str, torch.Tensor] = {}
    for name, value in landmarks.items():
        if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
            if not 0 <= int(value) < vertices.shape[0]:
                raise FileFormatError(
                    f"landmark {name!r}: vertex index {value} is out of range for a scan of "
                    f"{vertices.shape[0]} vertices"
                )
            out[name] = vertices[int(value)]
        else:
            try:
                pos = np.asarray(value, dtype=np.float64).reshape(3)
            except (TypeError, ValueError) as exc:
                raise FileFormatError(
                    f"landmark {name!r}: expected a vertex index or an (x, y, z) position, got "
                    f"{value!r}"
                ) from exc
            if not np.isfinite(pos).all():
                raise FileFormatError(f"landmark {name!r}: NaN or infinite coordinates")
            out[name] = torch.from_numpy(pos)
    return out


def _hash_update(h: Any, obj: Any) -> None:
    if obj is None:
        h.update(b"none")
    elif isinstance(obj, (str, Path)) and Path(obj).is_file():
        h.update(Path(obj).read_bytes())
    elif isinstance(obj, np.ndarray):
        h.update(np.ascontiguousarray(obj).tobytes())
    elif isinstance(obj, Mapping):
        for k in sorted(obj):
            h.update(str(k).encode())
            _hash_update(h, obj[k])
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _hash_update(h, v)
    else:
        h.update(repr(obj).encode())


def fingerprint(task: Mapping[str, Any]) -> str:
    """A hash of what an item's result depends on.

    The scan and landmark data (file contents, not names or dates), the template and the
    registration settings. A rerun reuses a result only when its fingerprint matches.
    """
    h = hashlib.sha256()
    keys = ("mesh", "landmarks", "template", "method", "options", "require_landmarks")
    keys += ("texture", "colour") if task.get("texture", {}).get("mode") else ()
    keys += ("prior_checksum",) if task.get("prior_checksum") else ()  # the second pass's prior
    for key in keys:
        h.update(key.encode())
        _hash_update(h, task.get(key))
    return h.hexdigest()[:32]


def checksum(vertices: torch.Tensor) -> str:
    """SHA-256 of a registered result: its shape and float64 bytes.

    Stored in the record and verified whenever the file is read back, so a result edited or damaged
    after it was written is never trusted (the fingerprint covers the inputs only).
    """
    arr = np.ascontiguousarray(vertices.detach().double().cpu().numpy())
    h = hashlib.sha256(repr(arr.shape).encode())
    h.update(arr.tobytes())
    return h.hexdigest()


def read_registered(
    path: str | os.PathLike, n_vertices: int | None = None
) -> tuple[torch.Tensor, dict[str, Any]]:
    """The (V, 3) float64 vertices and the record stored in a registered-item file.

    The file is verified: readable, a JSON record with the checksum of the vertices it holds
    (:func:`checksum`), (V, 3) finite float64 vertices, and V == ``n_vertices`` when given.
    Any failure raises :class:`~torchcranio.errors.FileFormatError` naming the file.
    """
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as fh:
            meta = fh.metadata() or {}
            vertices = fh.get_tensor("vertices")
        record = json.loads(meta[_META_KEY])
    except (SafetensorError, OSError, KeyError, ValueError, TypeError) as exc:
        raise FileFormatError(f"{path}: not a readable registered-item file ({exc})") from exc
    if not isinstance(record, dict):
        raise FileFormatError(f"{path}: the stored record is not a JSON object")
    if vertices.dtype != torch.float64 or vertices.dim() != 2 or vertices.shape[1] != 3:
        raise FileFormatError(
            f"{path}: expected (V, 3) float64 vertices, got {tuple(vertices.shape)} "
            f"{vertices.dtype}"
        )
    if n_vertices is not None and vertices.shape[0] != n_vertices:
        raise FileFormatError(
            f"{path}: {vertices.shape[0]} vertices, the template has {n_vertices}"
        )
    if not bool(torch.isfinite(vertices).all()):
        raise FileFormatError(f"{path}: the vertices hold NaN or infinite values")
    stored = record.get("checksum")
    if stored is None:
        raise FileFormatError(f"{path}: no checksum in the record (written by an older version)")
    if stored != checksum(vertices):
        raise FileFormatError(
            f"{path}: the vertices do not match the stored checksum (edited or damaged)"
        )
    return vertices, record


def _write_registered(path: Path, vertices: torch.Tensor, record: dict[str, Any]) -> None:
    from safetensors.torch import save_file

    data = vertices.detach().double().cpu().contiguous()
    record["checksum"] = checksum(data)
    with atomic_write(path) as tmp:
        save_file({"vertices": data}, str(tmp), metadata={_META_KEY: json.dumps(record)})


def _alive(pid: int) -> bool:
    if os.name == "nt":  # os.kill would terminate the process there: rely on the age alone
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def remove_stale_temporaries(
    folder: str | os.PathLike, max_age: float = 60.0, names: Iterable[str] | None = None
) -> list[Path]:
    """Delete the temporary files a killed job left in ``folder`` (``.<name>.<pid>.tmp*``).

    A temporary is stale when the process that wrote it is gone, or when it is older than
    ``max_age`` seconds (a write takes milliseconds). ``names`` restricts the removal to those
    ``<name>`` parts (for a folder the job shares with other files). Returns the paths removed.
    """
    allowed = None if names is None else set(names)
    removed: list[Path] = []
    root = Path(folder)
    if not root.is_dir():
        return removed
    now = time.time()
    for p in root.iterdir():
        m = TEMPORARY_NAME.match(p.name)
        if m is None or not p.is_file() or (allowed is not None and m.group("stem") not in allowed):
            continue
        try:
            old = now - p.stat().st_mtime > max_age
            if old or not _alive(int(m.group("pid"))):
                p.unlink()
                removed.append(p)
        except OSError:  # raced with its writer, or not ours to delete: leave it
            continue
    return removed


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    # One registration per worker: more intra-op threads than cores only adds hand-off cost.
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _read_scan(task: Mapping[str, Any]) -> tuple[Mesh, dict[str, torch.Tensor] | None]:
    from torchcranio.io import load_landmarks, load_mesh
    from torchcranio.structures import as_mesh

    mesh_src = task["mesh"]
    if isinstance(mesh_src, (str, Path)):
        scan = load_mesh(mesh_src, dtype=torch.float64)
    else:
        scan = as_mesh((mesh_src["vertices"], mesh_src["triangles"]), "scan", dtype=torch.float64)
    if task.get("colour"):
        from torchcranio.pipeline.texture import scan_colour_source

        scan = scan_colour_source(scan, task["colour"])
    lms = task.get("landmarks")
    if isinstance(lms, (str, Path)):
        lms = load_landmarks(lms)
    if lms is None:
        return scan, None
    return scan, _as_positions(lms, scan.vertices)


def _landmark_pairs(
    name: str, lms: dict[str, torch.Tensor] | None, tpl: Mesh, required: bool
) -> tuple[dict[str, int] | None, dict[str, torch.Tensor] | None]:
    """The template's and the scan's landmarks on the names both have (None, None: no file).

    Raises:
        ParameterError: no landmark file while ``required``, or an unknown name.
        DegenerateInputError: fewer than 3 shared names (a similarity needs 3).
    """
    if lms is None:
        if required:
            raise ParameterError(
                f"scan {name!r}: no landmark file found (expected <name>.json, <name>.pp or "
                "<name>_landmarks.json next to the mesh; or set require_landmarks: false)"
            )
        return None, None
    _check_landmark_names(name, lms, tpl.landmarks)
    shared = [n for n in tpl.landmarks if n in lms]
    if len(shared) < 3:
        raise DegenerateInputError(
            f"scan {name!r}: {len(shared)} landmark name(s) shared with the template "
            f"(need 3 for the similarity alignment); scan has {sorted(lms)[:8]}"
        )
    return {n: int(tpl.landmarks[n]) for n in shared}, {n: lms[n] for n in shared}


def _qc_summary(qc: Mapping[str, Any]) -> dict[str, Any]:
    """A registration's QC as JSON values: its numbers, and its verdict with the failures."""
    out: dict[str, Any] = {k: float(v) for k, v in qc.items() if isinstance(v, (int, float))}
    if "passed" in qc:
        out["passed"] = bool(qc["passed"])
        out["failures"] = [str(r) for r in qc["failures"]]
    return out


def _write_outputs(
    task: Mapping[str, Any], tpl: Mesh, scan: Mesh, vertices: torch.Tensor, record: dict[str, Any]
) -> None:
    """Write the registered mesh, its colours and, last, the registered-item file."""
    out = Path(record["file"])
    if task.get("save_meshes", True):
        from torchcranio.io import save_mesh

        with atomic_write(out.with_suffix(".ply")) as tmp:
            save_mesh((vertices, tpl.triangles), tmp)
    if (task.get("texture") or {}).get("mode"):
        from torchcranio.pipeline.texture import write_item_texture

        record["texture_file"] = write_item_texture(task["texture"], tpl, scan, vertices, out)
    _write_registered(out, vertices, record)  # last: its presence means "finished"


def register_item(task: Mapping[str, Any]) -> dict[str, Any]:
    """Register the template to one scan and write the result (never raises).

    Args:
        task: plain data: ``name``; ``mesh`` (a path, or ``{"vertices", "triangles"}`` arrays);
            ``landmarks`` (a path, a name → position mapping or None); ``template`` (the
            template section); ``method`` and ``options`` (for
            :func:`torchcranio.registration.register`); ``output`` (the job folder);
            ``fingerprint``; ``require_landmarks``; ``save_meshes``; ``threads``; for the
            second pass (:mod:`torchcranio.pipeline.second_pass`) ``prior_shapes``, the
            first-pass shapes file (a model of the other scans' shapes is
            ``register(model=...)`` unless the options give one).

    Returns:
        A record: ``name``, ``status`` ("done" or "failed"), ``error`` (None or
        ``"Type: message"``), ``traceback``, ``qc`` and ``timings`` (from the registration),
        ``file`` (the registered-item file), ``seconds``.
    """
    start = time.perf_counter()
    name = str(task["name"])
    record: dict[str, Any] = {
        "name": name,
        "status": "failed",
        "error": None,
        "traceback": None,
        "qc": {},
        "timings": {},
        "file": None,
        "seconds": 0.0,
        "fingerprint": task.get("fingerprint"),
    }
    try:
        from torchcranio.pipeline.config import registration_options
        from torchcranio.registration.register import register

        with _torch_threads(task.get("threads")):
            tpl = load_template(task["template"])
            scan, lms = _read_scan(task)
            tpl_lms, lms = _landmark_pairs(name, lms, tpl, task.get("require_landmarks", True))
            method, stage_options = registration_options(task)
            if task.get("prior_shapes"):  # the second pass: a model of the others' first
                from torchcranio.pipeline.second_pass import leave_one_out_model

                prior = leave_one_out_model(task["prior_shapes"], name, tpl.triangles)
                stage_options.setdefault("model", prior)
            result = register(
                tpl,
                scan,
                template_landmarks=tpl_lms,
                scan_landmarks=lms,
                method=method,
                **stage_options,
            )
        vertices = result.vertices.detach().double()
        if not bool(torch.isfinite(vertices).all()):
            raise DegenerateInputError(f"scan {name!r}: the registration produced NaN vertices")
        if result.observed is not None:
            record["observed"] = observed_runs(result.observed)
        record.update(
            status="done",
            qc=_qc_summary(result.qc),
            timings={k: float(v) for k, v in result.timings.items()},
        )
        out = registered_path(task["output"], name)
        record["file"] = str(out)
        record["seconds"] = time.perf_counter() - start
        _write_outputs(task, tpl, scan, vertices, record)
    except Exception as exc:  # a bad scan is reported, never allowed to stop the batch
        record.update(
            status="failed",
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(limit=6),
            file=None,
        )
    record["seconds"] = time.perf_counter() - start
    return record
