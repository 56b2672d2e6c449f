"""A fully resumed build reuses its stored template, model file and metrics, and only then.

The resumed run gives the model file and the report of a full run (bit for bit, the run's
seconds and statuses aside); a changed scan, a changed setting, an edited model file or a damaged
template cache computes again.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

import torchcranio
from torchcranio.cli import main
from torchcranio.io import load_mesh, save_mesh
from torchcranio.pipeline import build as build_module
from torchcranio.pipeline import build_from_scans, modelling, template_cache
from torchcranio.pipeline.template_cache import CACHE_FOLDER, cached_template, template_key
from torchcranio.synthetic import head_template

RES = 8  # 634-vertex template: registration well under a second per scan
N = 3


@pytest.fixture(scope="module")
def scans(tmp_path_factory, scan_writer):
    folder = tmp_path_factory.mktemp("scans")
    scan_writer(folder, N, population_seed=41, scan_seed=50, resolution=RES, density=8)
    return folder


def _config(folder: Path, out: Path, **extra) -> dict:
    cfg = {
        "scans": str(folder),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"max_points": 1500, "fine": False}},
        "metrics": {"n_samples": 20},
        "execution": {"threads": 1},
    }
    cfg.update(extra)
    return cfg


@pytest.fixture(scope="module")
def done(scans, tmp_path_factory):
    out = tmp_path_factory.mktemp("job")
    return build_from_scans(_config(scans, out)), out


def _copy(out: Path, dest: Path) -> Path:
    shutil.copytree(out, dest)
    return dest


class _Calls:
    """Counts the expensive steps of a run: registration, template, model, metrics."""

    def __init__(self, monkeypatch):
        self.names: list[str] = []
        for owner, name in (
            (build_module, "register_item"),
            (template_cache, "load_template"),
            (modelling, "_built_model"),
            (modelling, "_metrics"),
        ):
            original = getattr(owner, name)
            monkeypatch.setattr(owner, name, self._counting(name, original))

    def _counting(self, name, original):
        def wrapper(*args, **kwargs):
            self.names.append(name)
            return original(*args, **kwargs)

        return wrapper


def _comparable(report: dict) -> dict:
    """A report without what differs between a full and a resumed run by design."""
    out = json.loads(json.dumps(report, default=str))
    out["summary"] = {k: v for k, v in out["summary"].items() if k not in ("done", "resumed")}
    out["summary"].pop("seconds")
    out["config"].pop("output")
    for r in out["items"]:
        r["status"] = "finished" if r["status"] in ("done", "resumed") else r["status"]
        r.pop("file", None)
        r.pop("seconds")  # the stored record's, a moment before the full run's
    if out.get("metrics"):
        out["metrics"].pop("reused", None)
    return out


def test_resumed_run_computes_nothing_and_equals_the_full_run(done, scans, tmp_path, monkeypatch):
    res, out = done
    job = _copy(out, tmp_path / "job")
    calls = _Calls(monkeypatch)
    again = build_from_scans(_config(scans, job))
    assert calls.names == []  # no registration, template, model or metrics computed
    assert (job / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()
    for name in ("mean", "components", "stddev"):
        torch.testing.assert_close(
            getattr(again.model, name), getattr(res.model, name), rtol=0, atol=1e-10
        )
    assert again.report["metrics"]["reused"] is True
    full = {**res.report, "model": {**res.report["model"], "file": None}}
    resumed = {**again.report, "model": {**again.report["model"], "file": None}}
    assert _comparable(resumed) == _comparable(full)
    assert {r["status"] for r in again.items} == {"resumed"}


def test_model_built_again_from_the_registered_scans_is_bit_identical(done, scans, tmp_path):
    res, out = done
    job = _copy(out, tmp_path / "job")
    for name in ("model.safetensors", "report.json"):
        (job / name).unlink()
    shutil.rmtree(job / CACHE_FOLDER)
    again = build_from_scans(_config(scans, job))
    assert "reused" not in again.report["metrics"]  # measured afresh
    assert (job / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()
    for key in ("compactness", "generalisation_mm", "specificity_mm"):
        torch.testing.assert_close(
            torch.tensor(again.report["metrics"][key], dtype=torch.float64),
            torch.tensor(res.report["metrics"][key], dtype=torch.float64),
            rtol=0,
            atol=1e-10,
        )


def test_changed_setting_builds_and_measures_again(done, scans, tmp_path, monkeypatch):
    _, out = done
    job = _copy(out, tmp_path / "job")
    calls = _Calls(monkeypatch)
    again = build_from_scans(_config(scans, job, model={"n_components": 1}))
    assert calls.names == ["_built_model", "_metrics"]  # template and scans reused
    assert torchcranio.load(job / "model.safetensors").n_components == again.model.n_components == 1
    assert "reused" not in again.report["metrics"]
    assert len(again.report["metrics"]["compactness"]) == 1


def test_changed_scan_registers_builds_and_measures_again(done, scans, tmp_path, monkeypatch):
    _, out = done
    folder = _copy(scans, tmp_path / "scans")
    mesh = load_mesh(folder / "head_1.ply")
    mesh.vertices = mesh.vertices * 1.02  # a slightly larger head
    save_mesh(mesh, folder / "head_1.ply")
    job = _copy(out, tmp_path / "job")
    calls = _Calls(monkeypatch)
    again = build_from_scans(_config(folder, job))
    assert sorted(calls.names) == ["_built_model", "_metrics", "register_item"]
    assert {r["name"]: r["status"] for r in again.items} == {
        "head_0": "resumed",
        "head_1": "done",
        "head_2": "resumed",
    }
    old = (out / "model.safetensors").read_bytes()
    assert (job / "model.safetensors").read_bytes() != old


def test_edited_model_file_is_written_again(done, scans, tmp_path, monkeypatch):
    _, out = done
    job = _copy(out, tmp_path / "job")
    (job / "model.safetensors").write_bytes(b"not a model")
    calls = _Calls(monkeypatch)
    build_from_scans(_config(scans, job))
    assert calls.names == ["_built_model"]  # metrics of the same fingerprint are still good
    assert (job / "model.safetensors").read_bytes() == (out / "model.safetensors").read_bytes()


def test_cli_resumed_run_uses_the_cache(done, scans, tmp_path, monkeypatch, capsys):
    _, out = done
    job = _copy(out, tmp_path / "job")
    cfg = tmp_path / "build.yaml"
    cfg.write_text(json.dumps(_config(scans, job)))  # JSON is YAML
    stamp = (job / "model.safetensors").stat().st_mtime_ns
    calls = _Calls(monkeypatch)
    assert main(["build", str(cfg), "--quiet"]) == 0
    assert calls.names == []
    assert f"resumed {N}, failed 0" in capsys.readouterr().out
    assert (job / "model.safetensors").stat().st_mtime_ns == stamp  # not rewritten
    report = json.loads((job / "report.json").read_text())
    assert report["metrics"]["reused"] is True


def test_template_cache_reads_back_the_same_template(tmp_path, monkeypatch):
    spec = {"synthetic": RES, "mesh": None, "landmarks": None, "regions": None}
    fresh = head_template(RES)
    first = cached_template(spec, tmp_path)
    stored = list((tmp_path / CACHE_FOLDER).glob("template-*.safetensors"))
    assert [p.name for p in stored] == [f"template-{template_key(spec)}.safetensors"]

    def refuse(spec):
        raise AssertionError("the template was made again")

    monkeypatch.setattr(template_cache, "load_template", refuse)
    second = cached_template(spec, tmp_path)
    for mesh in (first, second):
        assert torch.equal(mesh.vertices, fresh.vertices) and mesh.vertices.dtype == torch.float64
        assert torch.equal(mesh.triangles, fresh.triangles) and torch.equal(mesh.sym, fresh.sym)
        assert mesh.landmarks == fresh.landmarks
        assert list(mesh.regions) == list(fresh.regions)
        assert all(torch.equal(mesh.regions[n], fresh.regions[n]) for n in fresh.regions)
    monkeypatch.undo()

    # A damaged file is made again; another section has another key.
    stored[0].write_bytes(stored[0].read_bytes()[:-64])
    again = cached_template(spec, tmp_path)
    assert torch.equal(again.vertices, fresh.vertices)
    assert template_key({**spec, "synthetic": RES + 1}) != template_key(spec)
    assert template_key({**spec, "regions": ["face"]}) != template_key(spec)
