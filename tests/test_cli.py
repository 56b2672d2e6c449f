"""The command line reports what went wrong and reuses finished work.

Failed scans are named with exit status 3, unknown landmark names with their closest known names,
resumed runs reuse the stored metrics, synth-scans feeds build.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from torchcranio.cli import EXIT_SCANS_FAILED, main


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("cli") / "scans"
    assert main(["synth-scans", str(folder), "--n", "3", "--resolution", "8", "--quiet"]) == 0
    return folder


def _config(tmp_path: Path, scans: Path) -> Path:
    cfg = {
        "scans": str(scans),
        "output": str(tmp_path / "build"),
        "template": {"synthetic": 8},
        "metrics": {"n_samples": 20},
    }
    path = tmp_path / "build.yaml"
    path.write_text(yaml.safe_dump(cfg), encoding="utf-8")
    return path


def test_synth_scans_writes_meshes_landmarks_and_metadata(synth):
    from torchcranio.io import load_landmarks, load_mesh
    from torchcranio.synthetic import LANDMARK_NAMES

    meshes = sorted(synth.glob("*.ply"))
    assert [p.stem for p in meshes] == ["scan_000", "scan_001", "scan_002"]
    lms = load_landmarks(synth / "scan_000.json")
    assert sorted(lms) == sorted(LANDMARK_NAMES)
    mesh = load_mesh(meshes[0])
    # Landmarks lie on the scan (up to the 0.2 mm noise and the scan's own triangulation).
    d = (mesh.vertices[:, None] - lms["nasion"]).norm(dim=-1).min()
    assert float(d) < 5.0
    rows = (synth / "metadata.csv").read_text().splitlines()
    assert rows[0] == "scan,sex,age" and len(rows) == 4


def test_failed_scan_is_named_and_exits_3_then_resumes(synth, tmp_path, capsys):
    import shutil

    scans = tmp_path / "scans"
    shutil.copytree(synth, scans)
    lm = json.loads((scans / "scan_002.json").read_text())
    lm["nasoin"] = lm.pop("nasion")  # a typo
    (scans / "scan_002.json").write_text(json.dumps(lm))
    cfg = _config(tmp_path, scans)

    assert main(["build", str(cfg), "--quiet"]) == EXIT_SCANS_FAILED == 3
    err = capsys.readouterr().err
    assert "failed: scan_002" in err and "'nasoin' (closest: nasion" in err
    assert "--allow-failures" in err

    # The rerun resumes both finished scans and reuses the stored metrics (same model).
    assert main(["build", str(cfg), "--quiet", "--allow-failures"]) == 0
    out = capsys.readouterr().out
    assert "resumed 2, failed 1" in out
    report = json.loads((tmp_path / "build" / "report.json").read_text())
    assert report["metrics"].get("reused") is True
    assert report["metrics"]["compactness"]
    md = (tmp_path / "build" / "report.md").read_text()
    assert "| time (s) |" in md


def test_export_more_components_than_the_model_has_is_an_error(tmp_path, capsys):
    import torchcranio as tc
    from torchcranio.synthetic import head_model

    path = tmp_path / "m.safetensors"
    tc.save(head_model(n=10, resolution=8, n_components=4), path)
    assert main(["export", str(path), str(tmp_path / "m.onnx"), "--components", "99"]) == 2
    err = capsys.readouterr().err
    assert "has 4 component(s), cannot keep 99" in err
    assert not (tmp_path / "m.onnx").exists()


def test_model_files_follow_the_umask(tmp_path):
    import os

    import torchcranio as tc
    from torchcranio.synthetic import head_model

    path = tmp_path / "m.safetensors"
    tc.save(head_model(n=10, resolution=8, n_components=2), path)
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask


def test_head_model_is_deterministic_and_a_copy():
    import torch

    from torchcranio.synthetic import head_model

    a = head_model(n=10, resolution=8, n_components=3)
    a.requires_grad_(True)
    b = head_model(n=10, resolution=8, n_components=3)
    assert not any(p.requires_grad for p in b.parameters())
    torch.testing.assert_close(a.mean.detach(), b.mean)
    # Its mean is the mean of the population it was built from, in the GPA frame (same size).
    from torchcranio.synthetic import population

    pop = population(10, seed=0, resolution=8)
    spread = lambda x: (x - x.mean(0)).norm(dim=-1).mean()  # noqa: E731
    assert abs(float(spread(b.mean) - spread(pop.vertices.mean(0)))) < 1.0


def test_info_reads_onnx_and_gives_units(tmp_path, capsys):
    import torchcranio as tc
    from torchcranio.synthetic import head_model

    path = tmp_path / "m.safetensors"
    tc.save(head_model(n=10, resolution=8, n_components=3), path)
    assert main(["info", str(path)]) == 0
    assert "stddev (mm, over all vertices): first" in capsys.readouterr().out
    assert main(["export", str(path), str(tmp_path / "m.onnx")]) == 0
    capsys.readouterr()
    assert main(["info", str(tmp_path / "m.onnx")]) == 0
    out = capsys.readouterr().out
    assert "format: onnx" in out and "input coeffs: (batch, 3)" in out
    (tmp_path / "bad.onnx").write_bytes(b"not a graph")
    assert main(["info", str(tmp_path / "bad.onnx")]) == 2
    assert "not an ONNX model" in capsys.readouterr().err
