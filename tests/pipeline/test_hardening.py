"""The model-building job on bad configurations and damaged outputs.

Each is refused before any work, or fails its item alone with the report written.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest
import torch

from torchcranio.errors import OutputError, ParameterError
from torchcranio.io import save_mesh
from torchcranio.pipeline import build as build_module
from torchcranio.pipeline import build_from_scans, jobs, load_config, read_registered

RES = 8
N = 3


@pytest.fixture(scope="module")
def scans(tmp_path_factory, scan_writer):
    folder = tmp_path_factory.mktemp("scans")
    scan_writer(folder, N, population_seed=4, scan_seed=20, resolution=RES)
    return folder


def _config(folder: Path, out: Path, **extra) -> dict:
    cfg = {
        "scans": str(folder),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"max_points": 600}},
        "metrics": {"enabled": False},
        "execution": {"threads": 1},
    }
    cfg.update(extra)
    return cfg


@pytest.fixture(scope="module")
def done(scans, tmp_path_factory):
    out = tmp_path_factory.mktemp("job")
    return build_from_scans(_config(scans, out)), out


def test_duplicate_stems_are_refused_before_any_work(scans, tmp_path):
    folder = tmp_path / "dup"
    folder.mkdir()
    for name in ("subject_001.ply", "head_1.ply"):
        (folder / name).write_bytes((scans / name.replace("subject_001", "head_0")).read_bytes())
    save_mesh(
        (torch.rand(10, 3), torch.tensor([[0, 1, 2]])), folder / "subject_001.obj"
    )  # a different scan under the same stem
    (folder / "Head_1.stl").write_bytes(b"solid x\nendsolid x\n")
    out = tmp_path / "out"
    with pytest.raises(ParameterError) as info:
        build_from_scans(_config(folder, out))
    text = str(info.value)
    assert "2 scan name(s)" in text
    for name in ("subject_001.ply", "subject_001.obj", "head_1.ply", "Head_1.stl"):
        assert str(folder / name) in text
    assert not out.exists()  # nothing was written
    with pytest.raises(ParameterError, match="scans\\[1\\]"):
        load_config(
            _config(
                folder, out, scans=[str(scans / "head_0.ply"), {"mesh": str(scans / "head_0.ply")}]
            )
        )


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"beta": -1}, "config.registration.options.beta"),
        ({"lam": 0}, "config.registration.options.lam"),
        ({"max_loops": 0}, "config.registration.options.max_loops"),
        ({"trim": "no"}, "config.registration.options.trim"),
    ],
)
def test_method_options_are_checked_before_any_work(scans, tmp_path, options, match):
    out = tmp_path / "out"
    with pytest.raises(ParameterError, match=match):
        build_from_scans(_config(scans, out, registration={"method": "cpd_lb", "options": options}))
    assert not out.exists()


def test_unwritable_output_is_an_output_error(scans, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the output's parent should be")
    with pytest.raises(OutputError, match="config.output: cannot write"):
        build_from_scans(_config(scans, blocker / "out"))


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes to read-only folders")
def test_read_only_output_folder(scans, tmp_path):
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        with pytest.raises(OutputError, match=str(out)):
            build_from_scans(_config(scans, out))
    finally:
        out.chmod(0o755)


def test_output_turning_read_only_after_resume(done, scans, tmp_path, monkeypatch):
    out = _copy(done[1], tmp_path / "job")

    def refuse(path, text):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(build_module, "_write_text", refuse)
    with pytest.raises(OutputError, match="report.json: cannot write the report"):
        build_from_scans(_config(scans, out))

    def refuse_save(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("torchcranio.io.model_files.save", refuse_save)
    # An intact model file of the same inputs is reused, not written: remove it so that the
    # resumed run has to write one.
    (out / "model.safetensors").unlink()
    with pytest.raises(OutputError, match="model.safetensors: cannot write the model"):
        build_from_scans(_config(scans, out))


def _copy(out: Path, dest: Path) -> Path:
    import shutil

    shutil.copytree(out, dest)
    return dest


def _counting(monkeypatch) -> list[str]:
    calls: list[str] = []
    original = build_module.register_item
    monkeypatch.setattr(
        build_module, "register_item", lambda t: calls.append(t["name"]) or original(t)
    )
    return calls


def test_damaged_results_are_recomputed_on_resume(done, scans, tmp_path, monkeypatch):
    res, out = done
    job = _copy(out, tmp_path / "job")
    reg = job / "registered"
    # head_0: a valid record over vertices edited afterwards (checksum mismatch).
    v, rec = read_registered(reg / "head_0.safetensors")
    from safetensors.torch import save_file

    save_file(
        {"vertices": v + 1.0}, str(reg / "head_0.safetensors"), {jobs._META_KEY: json.dumps(rec)}
    )
    # head_1: a NaN vertex with a matching checksum; head_2: the wrong vertex count.
    for name, bad in (
        ("head_1", v.clone().index_fill_(0, torch.tensor([5]), float("nan"))),
        ("head_2", v[:-7].clone()),
    ):
        rec2 = dict(rec, checksum=jobs.checksum(bad))
        save_file(
            {"vertices": bad}, str(reg / f"{name}.safetensors"), {jobs._META_KEY: json.dumps(rec2)}
        )
    calls = _counting(monkeypatch)
    again = build_from_scans(_config(scans, job))
    assert sorted(calls) == ["head_0", "head_1", "head_2"]
    notes = {r["name"]: r.get("note", "") for r in again.items}
    assert "checksum" in notes["head_0"]
    assert "NaN" in notes["head_1"]
    assert "vertices, the template has" in notes["head_2"]
    assert [r["status"] for r in again.items] == ["done"] * N
    torch.testing.assert_close(again.model.mean, res.model.mean, rtol=0, atol=1e-9)


def test_a_result_damaged_during_the_run_fails_its_item_only(scans, tmp_path, monkeypatch):
    original = build_module.register_item

    def damaging(task):
        record = original(task)
        if task["name"] == "head_2":
            from safetensors.torch import save_file

            path = Path(record["file"])
            v, rec = read_registered(path)
            bad = v.clone()
            bad[0, 0] = float("nan")
            save_file({"vertices": bad}, str(path), {jobs._META_KEY: json.dumps(rec)})
        return record

    monkeypatch.setattr(build_module, "register_item", damaging)
    got = build_from_scans(_config(scans, tmp_path / "out"))
    status = {r["name"]: r for r in got.items}
    assert status["head_2"]["status"] == "failed"
    assert "head_2.safetensors" in status["head_2"]["error"]
    assert got.model.metadata["scans"] == ["head_0", "head_1"]
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["summary"]["failed"] == 1


def test_stale_temporaries_are_removed(tmp_path):
    folder = tmp_path / "registered"
    folder.mkdir()
    dead = folder / ".head_0.999999999.tmp"  # no such process
    old = folder / f".head_1.{os.getpid()}.tmp.ply"  # alive, but an hour old
    fresh = folder / f".head_2.{os.getpid()}.tmp"  # being written right now
    other = folder / "head_3.safetensors"
    for p in (dead, old, fresh, other):
        p.write_bytes(b"x")
    os.utime(old, (time.time() - 3600, time.time() - 3600))
    removed = jobs.remove_stale_temporaries(folder)
    assert sorted(removed) == sorted([dead, old])
    assert fresh.exists() and other.exists()


def test_stale_temporaries_go_when_a_job_starts(done, scans, tmp_path):
    _, out = done
    job = _copy(out, tmp_path / "job")
    stale = job / "registered" / ".head_0.999999999.tmp"
    stale.write_bytes(b"half a file")
    build_from_scans(_config(scans, job))
    assert not stale.exists()


def test_interrupt_cancels_pending_and_writes_the_report(scans, tmp_path, monkeypatch):
    original = build_module.register_item

    def interrupted(task):
        if task["name"] == "head_1":
            raise KeyboardInterrupt
        return original(task)

    monkeypatch.setattr(build_module, "register_item", interrupted)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        build_from_scans(_config(scans, out))
    report = json.loads((out / "report.json").read_text())
    assert [r["status"] for r in report["items"]] == ["done", "cancelled", "cancelled"]
    assert report["summary"]["cancelled"] == 2
    assert (out / "registered" / "head_0.safetensors").is_file()
