"""The model-building job on small synthetic scans written as files.

Model, report, per-scan outputs, a corrupt scan reported and skipped, resume without recomputation,
Dask executor.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

import torchcranio
from torchcranio.errors import DegenerateInputError, ParameterError
from torchcranio.geometry.procrustes import procrustes
from torchcranio.io import save_landmarks, save_mesh
from torchcranio.pipeline import build as build_module
from torchcranio.pipeline import build_from_scans, load_config, read_registered
from torchcranio.pipeline.jobs import fingerprint
from torchcranio.synthetic import population, scan

RES = 8  # 634-vertex template: registration takes well under a second per scan
N_GOOD = 4


@pytest.fixture(scope="module")
def scans(tmp_path_factory, scan_writer):
    folder = tmp_path_factory.mktemp("scans")
    written = scan_writer(folder, N_GOOD, population_seed=3, scan_seed=10, resolution=RES)
    truth = {
        f"head_{i}": (v @ s.rotation.T + s.translation, s.landmarks)
        for i, (v, s) in enumerate(written)
    }
    s = written[-1][1]
    # A corrupt scan: a PLY header followed by garbage, with a valid landmark file.
    (folder / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n\x00\x13garbage")
    save_landmarks(s.landmarks, folder / "broken.json")
    return folder, truth


def _config(folder: Path, out: Path, **extra) -> dict:
    cfg = {
        "scans": str(folder),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"max_points": 2000}},
        "metrics": {"n_samples": 50},
        "execution": {"threads": 1},
    }
    cfg.update(extra)
    return cfg


@pytest.fixture(scope="module")
def first_run(scans, tmp_path_factory):
    folder, _ = scans
    out = tmp_path_factory.mktemp("job")
    return build_from_scans(_config(folder, out)), out


def test_model_file_loads_and_matches(first_run):
    res, out = first_run
    assert res.model_path == out / "model.safetensors"
    loaded = torchcranio.load(res.model_path)
    tpl = torchcranio.synthetic.head_template(RES)
    assert loaded.n_vertices == tpl.n_vertices
    assert loaded.n_components == N_GOOD - 1  # S - 1 non-zero components
    torch.testing.assert_close(loaded.mean, res.model.mean)
    assert torch.equal(loaded.triangles, tpl.triangles)
    assert loaded.metadata["scans"] == [f"head_{i}" for i in range(N_GOOD)]
    assert loaded.landmarks["nasion"] == tpl.landmarks["nasion"]


def test_corrupt_scan_reported_rest_complete(first_run):
    res, out = first_run
    report = json.loads((out / "report.json").read_text())
    status = {r["name"]: r for r in report["items"]}
    assert status["broken"]["status"] == "failed"
    assert status["broken"]["error"].startswith("FileFormatError")
    assert all(status[f"head_{i}"]["status"] == "done" for i in range(N_GOOD))
    assert report["summary"] == {**report["summary"], "done": N_GOOD, "failed": 1}
    assert res.n_failed == 1
    md = (out / "report.md").read_text()
    assert "| broken | failed |" in md and "## Model quality" in md


def test_registered_outputs_are_accurate(first_run, scans):
    res, out = first_run
    _, truth = scans
    tpl = torchcranio.synthetic.head_template(RES)
    reg_err, base_err = [], []
    for name, (true_vertices, landmarks) in truth.items():
        vertices, record = read_registered(out / "registered" / f"{name}.safetensors")
        assert (out / "registered" / f"{name}.ply").is_file()
        # Reference: the template placed by the landmark similarity alone (no dense step).
        names = [n for n in tpl.landmarks if n in landmarks]
        ids = torch.tensor([tpl.landmarks[n] for n in names])
        R, s, t = procrustes(tpl.vertices[ids], torch.stack([landmarks[n] for n in names]))
        placed = s * tpl.vertices @ R.T + t
        # Correspondence error against the simulator's ground truth, millimetres.
        reg_err.append(float((vertices - true_vertices).norm(dim=1).mean()))
        base_err.append(float((placed - true_vertices).norm(dim=1).mean()))
        assert reg_err[-1] < 5.0, (name, reg_err[-1])
        assert record["qc"]["nearest_point_error"] < 1.0
        # The recorded QC numbers are those of the stored vertices.
        lm_err = (vertices[ids] - torch.stack([landmarks[n] for n in names])).norm(dim=1).mean()
        assert abs(record["qc"]["landmark_error"] - float(lm_err)) < 1e-6
    assert sum(reg_err) < 0.85 * sum(base_err), (reg_err, base_err)
    assert not (out / "registered" / "broken.safetensors").exists()


def test_metrics_curves(first_run):
    res, _ = first_run
    m = res.report["metrics"]
    comp = torch.tensor(m["compactness"])
    assert comp.shape == (N_GOOD - 1,)
    assert bool((comp.diff() > 0).all()) and 0 < float(comp[-1]) <= 1 + 1e-9
    assert len(m["generalisation_mm"]) == N_GOOD - 2
    assert len(m["specificity_mm"]) == N_GOOD - 1
    assert all(v > 0 for v in m["generalisation_mm"] + m["specificity_mm"])


def test_rerun_resumes_without_recomputing(first_run, scans, monkeypatch):
    res, out = first_run
    folder, _ = scans
    files = sorted((out / "registered").glob("*.safetensors"))
    stamps = {p: p.stat().st_mtime_ns for p in files}
    calls = []
    original = build_module.register_item

    def counting(task):
        calls.append(task["name"])
        return original(task)

    monkeypatch.setattr(build_module, "register_item", counting)
    again = build_from_scans(_config(folder, out))
    assert calls == ["broken"]  # only the failed item is tried again
    assert {p: p.stat().st_mtime_ns for p in files} == stamps
    statuses = {r["name"]: r["status"] for r in again.items}
    assert statuses == {**{f"head_{i}": "resumed" for i in range(N_GOOD)}, "broken": "failed"}
    torch.testing.assert_close(again.model.mean, res.model.mean, rtol=0, atol=1e-12)


def test_fingerprint_follows_settings_and_data(tmp_path):
    base = {
        "mesh": None,
        "landmarks": {"a": [0.0, 1.0, 2.0]},
        "template": {"synthetic": 8},
        "method": "cpd_lb",
        "options": {"max_points": 600},
        "require_landmarks": True,
    }
    fp = fingerprint(base)
    assert fingerprint(dict(base)) == fp
    assert fingerprint({**base, "options": {"max_points": 500}}) != fp
    assert fingerprint({**base, "landmarks": {"a": [0.0, 1.0, 2.5]}}) != fp


def test_dask_executor_gives_the_same_model(first_run, scans, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    res, _ = first_run
    folder, _ = scans
    with (
        distributed.LocalCluster(
            n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        cfg = _config(folder, tmp_path / "dask", execution={"executor": "dask", "threads": 1})
        got = build_from_scans(cfg, client=client)
    assert got.n_failed == 1
    torch.testing.assert_close(got.model.mean, res.model.mean, rtol=0, atol=1e-8)
    torch.testing.assert_close(got.model.stddev, res.model.stddev, rtol=1e-6, atol=1e-8)
    # Components agree up to sign.
    sign = (got.model.components * res.model.components).flatten(1).sum(1).sign()
    torch.testing.assert_close(
        got.model.components * sign[:, None, None], res.model.components, rtol=0, atol=1e-6
    )


def test_in_memory_meshes(tmp_path):
    pop = population(3, seed=5, resolution=RES)
    meshes = [scan(pop.vertices[i], seed=i, noise=0.1, density=12) for i in range(3)]
    cfg = _config(tmp_path, tmp_path / "mem", scans=meshes, metrics={"enabled": False})
    res = build_from_scans(cfg)
    assert [r["status"] for r in res.items] == ["done"] * 3
    assert res.model.n_components == 2 and res.report["metrics"] is None
    assert (tmp_path / "mem" / "registered" / "scan_0002.safetensors").is_file()


def test_all_failed_writes_report_then_raises(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "a.obj").write_text("this is not an obj\n")
    (folder / "b.ply").write_text("")
    with pytest.raises(DegenerateInputError, match="report.json"):
        build_from_scans(_config(folder, tmp_path / "out"))
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [r["status"] for r in report["items"]] == ["failed", "failed"]
    assert report["model"]["file"] is None


def test_missing_landmarks_is_an_item_error(tmp_path):
    pop = population(1, seed=1, resolution=RES)
    folder = tmp_path / "in"
    folder.mkdir()
    save_mesh(scan(pop.vertices[0], seed=1, density=12), folder / "x.ply")
    with pytest.raises(DegenerateInputError):
        build_from_scans(_config(folder, tmp_path / "out"))
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert "no landmark file" in report["items"][0]["error"]


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"colour": 1}, "unknown key"),
        ({"registration": {"method": "magic"}}, "registration.method"),
        ({"registration": {"options": {"speed": 2}}}, "unknown option"),
        ({"execution": {"executor": "spark"}}, "execution.executor"),
        ({"execution": {"workers": 0}}, "execution.workers"),
        ({"model": {"file": "model.pkl"}}, "model.file"),
        ({"model": {"n_components": -1}}, "model.n_components"),
        ({"qc": {"max_nearest_point_error": -2}}, "qc.max_nearest_point_error"),
        ({"output": None}, "config.output"),
        ({"scans": []}, "config.scans"),
        ({"template": {"synthetic": 8, "size": 3}}, "config.template"),
    ],
)
def test_config_errors_name_the_key(scans, tmp_path, change, match):
    folder, _ = scans
    cfg = {**_config(folder, tmp_path / "o"), **change}
    with pytest.raises(ParameterError, match=match):
        load_config(cfg)


def test_yaml_config_and_cli(first_run, scans, tmp_path, capsys):
    import yaml

    from torchcranio.cli import main

    res, out = first_run
    folder, _ = scans
    path = tmp_path / "build.yaml"
    path.write_text(yaml.safe_dump(_config(folder, out)))
    cfg = load_config(path)
    assert cfg.output == out and cfg.registration["options"] == {"max_points": 2000}
    # Everything but the corrupt scan is resumed; the corrupt one is named, status 3.
    assert main(["build", str(path)]) == 3
    captured = capsys.readouterr()
    assert "model.safetensors" in captured.out and "failed 1" in captured.out
    assert "failed: broken: FileFormatError" in captured.err
    assert main(["build", str(path), "--allow-failures"]) == 0
    assert os.path.getsize(out / "report.md") > 0


def test_process_pool_executor(scans, first_run, tmp_path):
    folder, _ = scans
    res, _ = first_run
    items = [str(folder / "head_0.ply"), str(folder / "head_1.ply"), str(folder / "broken.ply")]
    cfg = _config(
        folder,
        tmp_path / "pool",
        scans=items,
        metrics={"enabled": False},
        execution={"executor": "processes", "workers": 2, "threads": 1},
    )
    got = build_from_scans(cfg)
    statuses = [r["status"] for r in got.items]
    assert statuses == ["done", "done", "failed"], [(r["name"], r["error"]) for r in got.items]
    # Same registrations as the serial run (same code, same seeds, one thread).
    for name in ("head_0", "head_1"):
        a, _ = read_registered(tmp_path / "pool" / "registered" / f"{name}.safetensors")
        b, _ = read_registered(res.report_path.parent / "registered" / f"{name}.safetensors")
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_qc_limits_reject_scans_from_the_model(first_run, scans):
    res, out = first_run
    folder, _ = scans
    npe = {r["name"]: r["qc"]["nearest_point_error"] for r in res.items if r["qc"]}
    limit = sorted(npe.values())[-2]  # the worst scan is over the limit
    again = build_from_scans(_config(folder, out, qc={"max_nearest_point_error": limit}))
    rejected = [r["name"] for r in again.items if r["status"] == "rejected"]
    assert rejected == [max(npe, key=npe.get)]
    assert again.model.metadata["scans"] == sorted(set(npe) - set(rejected))
    assert again.report["summary"]["rejected"] == 1


def test_shipped_config_documents_the_defaults():
    import yaml

    from torchcranio.pipeline.config import DEFAULTS

    path = Path(__file__).resolve().parents[2] / "configs" / "build_model.yaml"
    shipped = yaml.safe_load(path.read_text())
    for key, default in DEFAULTS.items():
        if key in ("scans", "output"):
            assert shipped[key], key  # example values
        elif key == "paths_relative_to":
            assert shipped[key] == "cwd"  # ./scans and ./build beside the user, not the source
        elif key == "template":
            assert shipped[key] == {"synthetic": default["synthetic"]}
        else:
            assert shipped[key] == default, key


def test_truncated_result_and_bad_in_memory_mesh(first_run, scans, tmp_path, monkeypatch):
    import shutil

    res, out = first_run
    folder, _ = scans
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    target = copy / "registered" / "head_0.safetensors"
    target.write_bytes(target.read_bytes()[:100])  # a result cut short: computed again
    calls = []
    original = build_module.register_item
    monkeypatch.setattr(
        build_module, "register_item", lambda t: calls.append(t["name"]) or original(t)
    )
    again = build_from_scans(_config(folder, copy, metrics={"enabled": False}))
    assert sorted(calls) == ["broken", "head_0"]
    torch.testing.assert_close(again.model.mean, res.model.mean, rtol=0, atol=1e-9)

    from types import SimpleNamespace

    bad = SimpleNamespace(vertices=torch.zeros(4, 3), triangles=torch.tensor([[0, 1, 9]]))
    pop = population(2, seed=5, resolution=RES)
    meshes = [scan(pop.vertices[i], seed=i, density=12) for i in range(2)] + [bad]
    got = build_from_scans(
        _config(tmp_path, tmp_path / "mem", scans=meshes, metrics={"enabled": False})
    )
    assert [r["status"] for r in got.items] == ["done", "done", "failed"]
    assert got.items[2]["error"].startswith("MeshError")


def test_dask_missing_is_a_dependency_error(scans, tmp_path, monkeypatch):
    import sys

    from torchcranio.errors import DependencyError

    folder, _ = scans
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # import fails
    cfg = _config(folder, tmp_path / "o", execution={"executor": "dask"})
    with pytest.raises(DependencyError, match="torchcranio\\[cluster\\]"):
        build_from_scans(cfg)
