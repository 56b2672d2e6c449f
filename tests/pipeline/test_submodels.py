"""The build job's metadata table and ``submodels:`` section: subsets, regions, report, plot."""

from __future__ import annotations

import json

import pytest
import torch

import torchcranio
from torchcranio.errors import ExpressionError, ParameterError
from torchcranio.io import save_landmarks, save_mesh
from torchcranio.pipeline import build_from_scans, load_config
from torchcranio.synthetic import population, scan

RES = 8
N = 6


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scans")
    pop = population(N, seed=5, resolution=RES)
    rows = ["scan,sex,age,site"]
    for i in range(N):
        s = scan(pop.vertices[i], seed=20 + i, noise=0.1, density=12)
        save_mesh(s, folder / f"head_{i}.ply")
        save_landmarks(s.landmarks, folder / f"head_{i}.json")
        rows.append(f"head_{i},{'M' if i % 2 else 'F'},{5 + 10 * i},{'York' if i < 3 else 'Leeds'}")
    (folder / "meta.csv").write_text("\n".join(rows) + "\n")
    return folder


def _config(folder, out, submodels, **extra):
    cfg = {
        "scans": str(folder),
        "output": str(out),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"max_points": 2000}},
        "metrics": {"n_samples": 20, "max_components": 3},
        "metadata": str(folder / "meta.csv"),
        "submodels": submodels,
    }
    cfg.update(extra)
    return cfg


def test_submodels_are_built_saved_reported_and_plotted(scans, tmp_path):
    res = build_from_scans(
        _config(
            scans,
            tmp_path / "job",
            {
                "male": "sex == 'M'",
                "york_female": "site == 'York' and sex == 'F'",
                "cranium": {"region": "cranium"},
                "young_cranium": {"where": "age < 40", "region": ["cranium"]},
                "nobody": "age > 200",
            },
        )
    )
    sub = res.report["submodels"]["models"]
    assert sub["male"]["scans"] == ["head_1", "head_3", "head_5"]
    assert sub["york_female"]["scans"] == ["head_0", "head_2"]
    assert sub["young_cranium"]["scans"] == ["head_0", "head_1", "head_2", "head_3"]
    assert sub["nobody"]["file"] is None and "DegenerateInputError" in sub["nobody"]["error"]
    tpl = torchcranio.synthetic.head_template(RES)
    cranium = torchcranio.load(sub["cranium"]["file"])
    assert cranium.n_vertices == tpl.regions["cranium"].numel()
    male = torchcranio.load(sub["male"]["file"])
    assert male.n_vertices == tpl.n_vertices and male.n_components == 2
    # The male sub-model is the model of those registered scans, built as the main model is.
    from torchcranio.building.build import build_model
    from torchcranio.pipeline import read_registered

    x = torch.stack(
        [
            read_registered(tmp_path / "job" / "registered" / f"{n}.safetensors")[0]
            for n in sub["male"]["scans"]
        ]
    )
    ref = build_model(x, triangles=tpl.triangles, weighted=True, dtype=torch.float64)
    torch.testing.assert_close(male.stddev, ref.stddev)
    assert len(sub["cranium"]["metrics"]["compactness"]) == N - 1
    plot = tmp_path / "job" / "submodels.png"
    assert plot.stat().st_size > 5000
    report = json.loads((tmp_path / "job" / "report.json").read_text())
    assert report["config"]["submodels"]["cranium"] == {"where": None, "region": ["cranium"]}
    md = (tmp_path / "job" / "report.md").read_text()
    assert "## Sub-models" in md and "submodels.png" in md and "| male | sex == 'M' |" in md


def test_submodel_config_is_checked_before_any_work(scans, tmp_path):
    with pytest.raises(ExpressionError, match="Call is not allowed"):
        load_config(_config(scans, tmp_path / "x", {"evil": "__import__('os').getcwd() == 1"}))
    with pytest.raises(ExpressionError, match="unknown column 'height'"):
        load_config(_config(scans, tmp_path / "x", {"tall": "height > 180"}))
    with pytest.raises(ParameterError, match="config.metadata"):
        load_config(_config(scans, tmp_path / "x", {"male": "sex == 'M'"}, metadata=None))
    with pytest.raises(ParameterError, match="no such file"):
        load_config(
            _config(scans, tmp_path / "x", {"m": "sex == 'M'"}, metadata=str(tmp_path / "n.csv"))
        )
    # Region-only sub-models need no metadata.
    cfg = load_config(_config(scans, tmp_path / "x", {"face": {"region": "face"}}, metadata=None))
    assert cfg.submodels[0].region == ("face",)
