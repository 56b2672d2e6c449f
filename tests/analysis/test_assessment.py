"""Outcome assessment on synthetic craniosynostosis pairs (thesis §4.8.2)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from torchcranio.analysis import (
    MetadataTable,
    SubModelSpec,
    assess,
    build_submodel,
    format_outcome_table,
    outcome_table,
)
from torchcranio.errors import ShapeError
from torchcranio.synthetic import SURGICAL_CORRECTIONS, population, scaphocephaly


@pytest.fixture(scope="module")
def clinic():
    # A children's cranium sub-model, similarity-aligned (size irrelevant, as in the thesis).
    pop = population(60, seed=30, resolution=10, age_range=(0.0, 15.0), child_fraction=1.0)
    table = MetadataTable(
        [f"c{i}" for i in range(60)],
        {"age": pop.age.numpy(), "sex": np.where(pop.sex.numpy() == 1, "M", "F")},
    )
    sub = build_submodel(
        pop.vertices,
        SubModelSpec("children_cranium", "age < 15", ("cranium",)),
        metadata=table,
        regions=pop.template.regions,
        triangles=pop.triangles,
        scale=True,
    )
    # The same five patients corrected by each procedure: the pre-operative shapes are equal.
    pairs = {
        g: scaphocephaly(5, seed=9, resolution=10, correction=c)
        for g, c in SURGICAL_CORRECTIONS.items()
    }
    return sub, pop, pairs


def test_stronger_correction_gives_lower_distance_post_op(clinic, tmp_path):
    sub, pop, pairs = clinic
    ids = sub.vertex_ids
    res = {
        g: assess(sub.model, p.pre.vertices[:, ids], p.post.vertices[:, ids], reference=None)
        for g, p in pairs.items()
    }
    strong, mild = res["strong"], res["mild"]
    torch.testing.assert_close(strong.pre.distance, mild.pre.distance)
    # Both corrections bring the patients closer to the norm, the strong one closer still (per
    # patient in the PC1-PC2 plane that need not hold: a patient's own variation can point
    # against the condition).
    assert float(strong.post.distance.mean()) < float(strong.pre.distance.mean())
    assert float(mild.post.distance.mean()) < float(mild.pre.distance.mean())
    assert float(strong.post.distance.mean()) < float(mild.post.distance.mean())
    assert strong.summary()["change_percent"] > mild.summary()["change_percent"] > 0
    # The thesis' table form, with the component count.
    rows = outcome_table(res)
    assert [r["group"] for r in rows] == ["strong", "mild"] and rows[0]["n_components"] == 2
    text = format_outcome_table(res)
    assert "mean D pre (SD)" in text and f"{rows[0]['mean_pre_sd']:.2f}" in text
    # The PC1–PC2 plot with the reference population, and a JSON-serialisable record.
    path = tmp_path / "pc12.png"
    a = assess(
        sub.model,
        pairs["strong"].pre.vertices[:, ids],
        pairs["strong"].post.vertices[:, ids],
        reference=pop.vertices[:, ids],
        path=path,
    )
    assert path.stat().st_size > 10_000 and a.figure == str(path)
    record = json.loads(json.dumps(a.to_dict()))
    assert len(record["pre"]["z"]) == 5 and len(record["change_percent"]) == 5
    assert "D = " in a.describe() and "closer to the norm" in a.describe()


def test_controls_sit_inside_and_patients_outside(clinic):
    sub, _, pairs = clinic
    ids = sub.vertex_ids
    controls = population(40, seed=77, resolution=10, age_range=(1.0, 4.0), child_fraction=1.0)
    c = assess(sub.model, controls.vertices[:, ids], n_components=2)
    p = assess(sub.model, pairs["strong"].pre.vertices[:, ids], n_components=2)
    # Unseen controls of the same age: around the middle of the population by percentile;
    # the patients well above them.
    assert 25 < float(c.pre.percentile.median()) < 75
    assert float(p.pre.percentile.mean()) > float(c.pre.percentile.mean()) + 10
    with pytest.raises(ShapeError, match="post"):
        assess(sub.model, controls.vertices[:3, ids], controls.vertices[:2, ids])
