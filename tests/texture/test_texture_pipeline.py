"""The pipeline builds a shape+texture model from coloured synthetic scans (both modes)."""

from __future__ import annotations

import pytest
import torch

import torchcranio
from torchcranio.pipeline import build_from_scans
from torchcranio.synthetic import population, scan

RES = 8


@pytest.fixture(scope="module")
def coloured_scans():
    pop = population(4, seed=5, resolution=RES)
    items = []
    for i in range(4):
        s = scan(
            pop.vertices[i], seed=20 + i, density=14, albedo=pop.albedo_fields[i], atlas_size=96
        )
        items.append({"name": f"head_{i}", "mesh": s, "landmarks": s.landmarks})
    return pop, items


@pytest.mark.parametrize("mode", ["vertex", "uv"])
def test_pipeline_builds_shape_texture_model(coloured_scans, tmp_path, mode):
    pop, items = coloured_scans
    cfg = {
        "scans": items,
        "output": str(tmp_path),
        "template": {"synthetic": RES},
        "registration": {"method": "cpd_lb", "options": {"max_points": 1500}},
        "metrics": {"n_samples": 20},
        "execution": {"threads": 1},
        "texture": {"mode": mode, "size": 64},
    }
    res = build_from_scans(cfg)
    assert res.n_failed == 0
    loaded = torchcranio.load(res.model_path)
    assert isinstance(loaded, torchcranio.ShapeTextureModel)
    assert loaded.texture.n_components == 3
    torch.testing.assert_close(loaded.texture.mean, res.model.texture.mean)
    tex = res.report["metrics"]["texture"]
    assert tex["compactness"][-1] == pytest.approx(1.0, abs=1e-6)
    assert len(tex["specificity"]) == 3 and tex["generalisation"] is not None
    if mode == "vertex":
        # The mean colour is the mean of the subjects' albedo up to registration error.
        err = (loaded.texture.mean - pop.albedo.mean(0).to(loaded.texture.mean)).abs().mean()
        assert float(err) < 0.05
        assert (tmp_path / "registered" / "head_0.colors.safetensors").is_file()
    else:
        assert loaded.texture.image_size == (64, 64)
        assert loaded.texture.uv.shape == (pop.triangles.shape[0], 3, 2)
        assert (tmp_path / "registered" / "head_0.texture.png").is_file()
        img = loaded.texture.images(torch.zeros(1, 3))[0]
        inside = img[loaded.texture.mask]
        assert float(inside.mean()) > 0.2  # skin, not background
    assert "Texture model quality" in (tmp_path / "report.md").read_text()
