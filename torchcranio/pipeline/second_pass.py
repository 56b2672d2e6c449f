"""The model-building job's second registration pass, from a model of its first (thesis §6.1.5).

With ``registration.passes: 2`` every scan is registered twice. The first pass is the ordinary
one. Its accepted registrations are stacked in ``cache/first_pass_shapes.safetensors``; every
scan is then registered again with the fine stage started from the fit of a shape model of the
*other* scans' first-pass registrations (aligned once by GPA, then a PCA per scan,
:func:`~torchcranio.building.build.build_model`, built in the worker;
``fine={"model_prior": True}``,
:func:`~torchcranio.registration.model_plane.model_plane_fit`), and the job's model is built
from the second pass. It is one round of the bootstrapping of §6.1.5: the population's model
places each scan's smooth, featureless parts where the other scans have them, so that the
registrations agree with one another more closely. The scan itself is left out of its model:
a model of all S scans has S − 1 modes and reproduces each scan's own first pass, and the
second pass then changed nothing measurable (the 12 real faces through this job,
``benchmarks/real_faces_pipeline.py``: 1.40 / 3.36 → 1.38 / 3.34 mm, median / p90 error
between two faces; 1.27 / 2.83 mm with the scan left out). With the pair left out
(``benchmarks/real_faces.py --model-prior``) the same error went from 1.39 / 3.53 to
1.21 / 2.70 mm; on synthetic whole heads against the
truth, less (1.49 / 2.73 → 1.43 / 2.67 mm with 30 scans), since a slide the first pass shares
across scans is in the model too.

The second pass writes to ``second_pass/registered/`` and resumes like the first: its
fingerprint covers the first-pass shapes' checksum, so a changed first pass is registered
again. A scan whose second pass fails or is rejected keeps its accepted first-pass result, with
a note.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "FIRST_PASS_SHAPES",
    "MAX_SHAPES",
    "MIN_SCANS",
    "SECOND_PASS_FOLDER",
    "check_passes",
    "first_pass_shapes",
    "leave_one_out_model",
    "merge_passes",
    "second_pass_tasks",
]

SECOND_PASS_FOLDER = "second_pass"
FIRST_PASS_SHAPES = "first_pass_shapes.safetensors"
# A scan's model is built from at most this many other scans (a fixed random choice per scan):
# the PCA of S shapes costs O(S² V), once per scan.
MAX_SHAPES = 200
# The fewest accepted first-pass scans whose model the second pass starts from: two make a
# one-mode model, which says little more than their mean.
MIN_SCANS = 3


def check_passes(passes: Any, options: Mapping[str, Any]) -> int:
    """Check ``registration.passes`` against the registration options; return it.

    Raises:
        ParameterError: not 1 or 2; two passes without a fine stage or with another start
            (``gp_prior``); ``fine.model_prior`` asked for without ``options.model`` in one pass.
    """
    from torchcranio.errors import ParameterError
    from torchcranio.registration.fine import check_stage_options

    if passes not in (1, 2) or isinstance(passes, bool):
        raise ParameterError(f"config.registration.passes: expected 1 or 2, got {passes!r}")
    fine = options.get("fine", True)
    extra = dict(fine) if isinstance(fine, Mapping) else {}
    if passes == 1:
        if extra.get("model_prior") and options.get("model") is None:
            raise ParameterError(
                "config.registration.options.fine.model_prior: needs options.model (a "
                "LinearModel on the template topology), or registration.passes: 2 (a model "
                "of the first pass)"
            )
        return 1
    if fine is False:
        raise ParameterError(
            "config.registration.passes: 2 starts the fine stage from the first pass's model; "
            "registration.options.fine: false leaves no fine stage"
        )
    # The second pass's model is built from the first pass: only its presence is checked here.
    check_stage_options({**extra, "model_prior": True}, model=True)
    return 2


def first_pass_shapes(x: torch.Tensor, names: list[str], folder: Path) -> tuple[Path, str]:
    """Stack the first pass's accepted registrations in one file, with their scans' names.

    They are aligned once, by GPA (rigid, :func:`~torchcranio.geometry.gpa.
    generalized_procrustes`), so that each scan's model is a PCA of the others alone: a GPA per
    scan cost 1.8 s of a 2.0 s model at 200 shapes of 10 101 vertices, S times over. The one
    alignment includes the scan itself; it moves the frame, not the modes.

    Args:
        x: (S, V, 3) the accepted registrations, S ≥ :data:`MIN_SCANS`.
        names: their S scan names.
        folder: where the file is written (the job's ``cache/``).

    Returns:
        The file's path and the SHA-256 of its bytes (what the second pass's results depend on).
    """
    from safetensors.torch import save_file

    from torchcranio._files import atomic_write
    from torchcranio.geometry.gpa import generalized_procrustes

    path = folder / FIRST_PASS_SHAPES
    aligned = generalized_procrustes(x.detach().double()).aligned.contiguous()
    with atomic_write(path) as tmp:
        save_file({"shapes": aligned}, str(tmp),
                  metadata={"names": json.dumps(list(names))})  # fmt: skip
    return path, hashlib.sha256(path.read_bytes()).hexdigest()


def leave_one_out_model(path: str | Path, name: str, triangles: torch.Tensor) -> Any:
    """The shape model of the first-pass registrations of every scan but ``name``.

    At most :data:`MAX_SHAPES` of them, a fixed random choice per scan. PCA of the shapes as
    :func:`first_pass_shapes` aligned them (:func:`~torchcranio.building.build.build_model`
    with ``align=None``), every component.

    Raises:
        FileFormatError: the file is not a readable first-pass shapes file.
        DegenerateInputError: fewer than two other scans.
    """
    from safetensors import SafetensorError, safe_open

    from torchcranio.building.build import build_model
    from torchcranio.errors import DegenerateInputError, FileFormatError

    try:
        with safe_open(str(path), framework="pt") as fh:
            names = json.loads((fh.metadata() or {})["names"])
            shapes = fh.get_tensor("shapes")
    except (SafetensorError, OSError, KeyError, ValueError, TypeError) as exc:
        raise FileFormatError(f"{path}: not a readable first-pass shapes file ({exc})") from exc
    if shapes.dim() != 3 or shapes.shape[0] != len(names) or shapes.shape[2] != 3:
        raise FileFormatError(f"{path}: {len(names)} names for shapes {tuple(shapes.shape)}")
    others = [k for k, n in enumerate(names) if n != name]
    if len(others) < 2:
        raise DegenerateInputError(f"second pass of {name!r}: fewer than two other scans")
    if len(others) > MAX_SHAPES:
        seed = int(hashlib.sha256(name.encode()).hexdigest()[:8], 16)
        g = torch.Generator().manual_seed(seed)
        others = sorted(
            others[int(i)] for i in torch.randperm(len(others), generator=g)[:MAX_SHAPES]
        )
    return build_model(shapes[others], triangles=triangles, align=None, dtype=torch.float64)


def second_pass_tasks(
    tasks: list[dict[str, Any]], output: Path, shapes_path: Path, shapes_checksum: str
) -> list[dict[str, Any]]:
    """The first pass's tasks, set to register again from the other scans' first pass.

    Items whose input was invalid are left out (they failed in the first pass already).
    """
    from torchcranio.pipeline.jobs import fingerprint

    out = []
    for task in tasks:
        if "invalid" in task:
            continue
        options = dict(task["options"])
        fine = options.get("fine", True)
        options["fine"] = {**(dict(fine) if isinstance(fine, Mapping) else {}), "model_prior": True}
        again = {k: v for k, v in task.items() if k not in ("fingerprint", "note")}
        again.update(
            options=options,
            output=str(output / SECOND_PASS_FOLDER),
            prior_shapes=str(shapes_path),
            prior_checksum=shapes_checksum,
        )
        again["fingerprint"] = fingerprint(again)
        out.append(again)
    return out


def merge_passes(
    first: list[dict[str, Any]], second: Mapping[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """Per scan, the second pass's record; the first's (with a note) where that one failed.

    Args:
        first: the first pass's records (QC verdicts applied), in input order.
        second: the second pass's records by scan name (QC verdicts applied).
    """
    accepted = ("done", "resumed")
    out = []
    for rec in first:
        again = second.get(rec["name"])
        if again is None:
            out.append(rec)
        elif again["status"] in accepted or rec["status"] not in accepted:
            out.append({**again, "first_pass": {"status": rec["status"], "file": rec.get("file")}})
        else:
            why = again.get("error") or again["status"]
            out.append({**rec, "note": f"second pass {again['status']} ({why}): the first "
                        "pass's result is used"})  # fmt: skip
    return out
