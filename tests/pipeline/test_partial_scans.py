"""The model-building job with face-only scans.

The observed mask per scan, a template restricted to regions, and the refusal to build from vertices
no scan supports without a fill.
"""

from __future__ import annotations

import json

import pytest
import torch

from torchcranio.errors import CoverageError, ParameterError
from torchcranio.io import save_landmarks, save_mesh
from torchcranio.pipeline import build_from_scans, load_config
from torchcranio.pipeline.jobs import observed_mask, observed_runs, restrict_template
from torchcranio.synthetic import head_template, population, scan

RES = 8
FACE = ["face", "eyes", "nose", "mouth"]
FACE_LANDMARKS = ("exocanthion_l", "exocanthion_r", "endocanthion_l", "endocanthion_r", "pronasale")


@pytest.fixture(scope="module")
def face_scans(tmp_path_factory):
    folder = tmp_path_factory.mktemp("faces")
    pop = population(2, seed=3, resolution=RES)
    for i in range(2):
        s = scan(pop.vertices[i], seed=20 + i, partial="face", atlas_size=0)
        save_mesh(s, folder / f"face_{i}.ply")
        save_landmarks({n: s.landmarks[n] for n in FACE_LANDMARKS}, folder / f"face_{i}.json")
    return folder


def _config(folder, out, **extra) -> dict:
    cfg = {
        "scans": str(folder),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"cpd_nonrigid": False}},
        "metrics": {"enabled": False},
    }
    cfg.update(extra)
    return cfg


def test_config_checks_regions_and_support(tmp_path):
    t = head_template(6)
    save_mesh((t.vertices, t.triangles), tmp_path / "a.ply")
    cfg = load_config(
        _config(tmp_path, tmp_path / "o", template={"synthetic": RES, "regions": FACE})
    )
    assert cfg.template["regions"] == FACE
    assert cfg.qc["registration_checks"] is True and cfg.qc["min_vertex_support"] == 0.5
    with pytest.raises(ParameterError, match="template.regions"):
        load_config(
            _config(tmp_path, tmp_path / "o", template={"synthetic": RES, "regions": "face"})
        )
    with pytest.raises(ParameterError, match="qc.min_vertex_support"):
        load_config(_config(tmp_path, tmp_path / "o", qc={"min_vertex_support": 1.5}))
    with pytest.raises(ParameterError, match="options.fill"):
        load_config(_config(tmp_path, tmp_path / "o", registration={"options": {"fill": "mean"}}))


def test_restricted_template_and_observed_runs():
    tpl = head_template(RES)
    face = restrict_template(tpl, FACE)
    ids = torch.unique(torch.cat([tpl.regions[r] for r in FACE]))
    assert face.n_vertices == ids.numel()
    torch.testing.assert_close(face.vertices, tpl.vertices[ids])
    assert int(face.triangles.max()) < face.n_vertices
    assert set(face.landmarks) >= set(FACE_LANDMARKS) and "opisthocranion" not in face.landmarks
    for n, i in face.landmarks.items():
        torch.testing.assert_close(face.vertices[i], tpl.vertices[tpl.landmarks[n]])
    assert face.sym is not None and torch.equal(face.sym[face.sym], torch.arange(face.n_vertices))
    mask = torch.rand(50, generator=torch.Generator().manual_seed(0)) > 0.5
    assert torch.equal(observed_mask(observed_runs(mask), 50), mask)


@pytest.mark.slow
def test_face_model_from_face_scans(face_scans, tmp_path):
    tpl = restrict_template(head_template(RES), FACE)
    res = build_from_scans(
        _config(face_scans, tmp_path / "job", template={"synthetic": RES, "regions": FACE})
    )
    assert res.model.n_vertices == tpl.n_vertices
    report = json.loads(res.report_path.read_text())
    for item in report["items"]:
        assert item["status"] == "done", item["error"]
        mask = observed_mask(item["observed"], tpl.n_vertices)
        assert float(mask.double().mean()) == pytest.approx(item["qc"]["supported_fraction"])
        assert item["qc"]["passed"] is True


@pytest.mark.slow
def test_no_fill_and_no_support_is_refused(face_scans, tmp_path):
    base = _config(face_scans, tmp_path / "a", registration={
        "method": "cpd_lb", "options": {"cpd_nonrigid": False, "fill": None}})  # fmt: skip
    # The registration QC rejects each folded head ...
    with pytest.raises(Exception, match="scan"):
        build_from_scans(base)
    report = json.loads((tmp_path / "a" / "report.json").read_text())
    assert all(r["status"] == "rejected" for r in report["items"])
    assert any("supported_fraction" in r["error"] for r in report["items"])
    # ... and without that check the model is refused for its unsupported vertices.
    with pytest.raises(CoverageError, match="fill"):
        build_from_scans({**base, "output": str(tmp_path / "b"),
                          "qc": {"registration_checks": False}})  # fmt: skip
