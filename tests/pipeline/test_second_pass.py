"""The model-building job's second pass (``registration.passes: 2``) on small synthetic scans."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchcranio.errors import ParameterError
from torchcranio.pipeline import build_from_scans, load_config, read_registered
from torchcranio.pipeline.second_pass import (
    FIRST_PASS_SHAPES,
    SECOND_PASS_FOLDER,
    leave_one_out_model,
    merge_passes,
)

RES = 8
N = 5


@pytest.fixture(scope="module")
def scans(tmp_path_factory, scan_writer):
    folder = tmp_path_factory.mktemp("scans2")
    written = scan_writer(folder, N, population_seed=31, scan_seed=40, resolution=RES)
    truth = {f"head_{i}": v @ s.rotation.T + s.translation for i, (v, s) in enumerate(written)}
    return folder, truth


def _config(folder: Path, out: Path, passes: int = 2, **options) -> dict:
    return {
        "scans": str(folder),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": options, "passes": passes},
        "metrics": {"enabled": False},
        "execution": {"threads": 1},
    }


@pytest.fixture(scope="module")
def two_passes(scans, tmp_path_factory):
    folder, _ = scans
    out = tmp_path_factory.mktemp("job2")
    return out, build_from_scans(_config(folder, out))


def _median_error(path: str, truth: torch.Tensor) -> float:
    vertices, _ = read_registered(path, truth.shape[0])
    return float((vertices - truth.double()).norm(dim=1).median())


def test_every_scan_is_registered_again_from_the_first_pass_model(scans, two_passes):
    _, truth = scans
    out, res = two_passes
    second = res.report["second_pass"]
    assert second == {
        "run": True,
        "shapes": str(out / "cache" / FIRST_PASS_SHAPES),
        "first_pass_accepted": N,
        "first_pass_kept": 0,
    }
    # Each scan's model leaves it out: N - 1 shapes, N - 2 modes.
    own = leave_one_out_model(out / "cache" / FIRST_PASS_SHAPES, "head_0", res.model.triangles)
    assert own.n_components == N - 2
    for item in res.items:
        assert item["status"] == "done"
        assert Path(item["file"]).parent == out / SECOND_PASS_FOLDER / "registered"
        assert item["first_pass"]["status"] == "done"
        # Both passes land on the subject: the vertices are in the truth's topology.
        first = _median_error(item["first_pass"]["file"], truth[item["name"]])
        again = _median_error(item["file"], truth[item["name"]])
        assert again < 3.0 and first < 3.0
        assert again != first
    assert res.model.n_components == N - 1
    assert (
        "second pass: each scan from a model of the other 4 scans' first pass"
        in res.report_path.with_suffix(".md").read_text(encoding="utf-8")
    )


def test_a_rerun_resumes_both_passes(scans, two_passes):
    folder, _ = scans
    out, first = two_passes
    again = build_from_scans(_config(folder, out))
    assert [r["status"] for r in again.items] == ["resumed"] * N
    assert [r["first_pass"]["status"] for r in again.items] == ["resumed"] * N
    assert torch.equal(again.model.mean, first.model.mean)


def test_a_failed_second_pass_keeps_the_first_result():
    first = [
        {"name": "a", "status": "done", "file": "a1"},
        {"name": "b", "status": "done", "file": "b1"},
        {"name": "c", "status": "failed", "file": None},
    ]
    second = {
        "a": {"name": "a", "status": "done", "file": "a2"},
        "b": {"name": "b", "status": "rejected", "file": "b2", "error": "QC: flipped"},
        "c": {"name": "c", "status": "failed", "file": None, "error": "bad"},
    }
    merged = merge_passes(first, second)
    assert merged[0]["file"] == "a2" and merged[0]["first_pass"] == {"status": "done",
                                                                       "file": "a1"}  # fmt: skip
    assert merged[1]["file"] == "b1" and "second pass rejected (QC: flipped)" in merged[1]["note"]
    assert merged[2]["status"] == "failed" and merged[2]["error"] == "bad"


def test_configuration_errors_are_caught_before_any_scan(tmp_path):
    with pytest.raises(ParameterError, match="passes: expected 1 or 2"):
        load_config(_config(tmp_path, tmp_path / "o", passes=3))
    with pytest.raises(ParameterError, match="leaves no fine stage"):
        load_config(_config(tmp_path, tmp_path / "o", fine=False))
    with pytest.raises(ParameterError, match="choose one"):
        load_config(_config(tmp_path, tmp_path / "o", fine={"gp_prior": True}))
    with pytest.raises(ParameterError, match="needs options.model"):
        load_config(_config(tmp_path, tmp_path / "o", passes=1, fine={"model_prior": True}))
