"""Metadata tables, the safe subset-expression parser and the sub-model split."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.analysis import (
    MetadataTable,
    build_submodels,
    evaluate_expression,
    parse_submodel_specs,
    plot_submodel_metrics,
    read_metadata,
    submodel_metrics,
)
from torchcranio.errors import ExpressionError, FileFormatError, ParameterError
from torchcranio.synthetic import population

TABLE = {
    "age": np.array([4.0, 14.9, 15.0, 29.0, 30.0, 52.0, np.nan]),
    "sex": np.array(["M", "F", "M", "F", "F", "M", ""]),
}


@pytest.mark.parametrize(
    "expr, want",
    [
        ("sex == 'M'", [1, 0, 1, 0, 0, 1, 0]),
        ("age < 15", [1, 1, 0, 0, 0, 0, 0]),
        ("15 <= age < 30", [0, 0, 1, 1, 0, 0, 0]),
        ("age >= 30 or sex == 'F'", [0, 1, 0, 1, 1, 1, 0]),
        ("not (age < 15) and sex != 'F'", [0, 0, 1, 0, 0, 1, 1]),
        ("sex in ['F', 'X'] and age > -1.5", [0, 1, 0, 1, 1, 0, 0]),
        ("sex not in ('M',)", [0, 1, 0, 1, 1, 0, 1]),
    ],
)
def test_expressions_select_the_right_rows(expr, want):
    got = evaluate_expression(expr, TABLE)
    assert got.tolist() == [bool(w) for w in want]


@pytest.mark.parametrize(
    "expr, match",
    [
        ("__import__('os').system('echo hacked')", "Call is not allowed"),
        ("age.__class__ == 1", "Attribute is not allowed"),
        ("(lambda: 1)() == 1", "not allowed"),
        ("age + 1 < 3", "BinOp is not allowed"),
        ("[a for a in age] == 1", "ListComp is not allowed"),
        ("sex[0] == 'M'", "Subscript is not allowed"),
        ("height < 180", "unknown column 'height'"),
        ("age == 'M'", "compares a number with text"),
        ("sex < 'M'", "text can only be compared"),
        ("age <", "not valid syntax"),
        ("age", "Name is not allowed"),
        ("", "non-empty string"),
    ],
)
def test_unsafe_or_malformed_expressions_are_rejected(expr, match):
    with pytest.raises(ExpressionError, match=match):
        evaluate_expression(expr, TABLE)


def test_expression_error_is_a_parameter_error():
    assert issubclass(ExpressionError, ParameterError)


def test_read_metadata_csv(tmp_path):
    path = tmp_path / "meta.csv"
    path.write_text("scan,sex,age,site\nhead_0,M,4,York\nhead_1,F,,Leeds\nhead_2,F,31.5,York\n")
    table = read_metadata(path)
    assert table.names == ["head_0", "head_1", "head_2"]
    assert table.columns["age"].dtype == np.float64 and np.isnan(table.columns["age"][1])
    assert table.select("site == 'York' and age > 10").tolist() == [False, False, True]
    assert table.row("head_1") == {"scan": "head_1", "sex": "F", "age": None, "site": "Leeds"}
    # Reindexing to the scans actually used; a scan missing from the table matches nothing.
    sub = table.reindex(["head_2", "head_9"])
    assert sub.names == ["head_2", "head_9"]
    assert sub.select("sex == 'F'").tolist() == [True, False]
    bad = tmp_path / "bad.csv"
    bad.write_text("scan,age\nhead_0,3\nhead_0,4\n")
    with pytest.raises(FileFormatError, match="repeated"):
        read_metadata(bad)
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("scan,age\nhead_0,3,extra\n")
    with pytest.raises(FileFormatError, match="number of cells"):
        read_metadata(ragged)


def test_spec_parsing_checks_entries_up_front():
    specs = parse_submodel_specs(
        {"male": "sex == 'M'", "kids_cranium": {"where": "age < 15", "region": "cranium"}},
        columns=["sex", "age"],
    )
    assert specs[1].region == ("cranium",) and specs[1].where == "age < 15"
    with pytest.raises(ExpressionError, match="unknown column"):
        parse_submodel_specs({"tall": "height > 180"}, columns=["sex", "age"])
    with pytest.raises(ParameterError, match="unknown key"):
        parse_submodel_specs({"x": {"when": "age < 3"}})
    with pytest.raises(ParameterError, match="file names"):
        parse_submodel_specs({"a/b": "age < 3"})


@pytest.fixture(scope="module")
def heads():
    pop = population(24, seed=8, resolution=8)
    names = [f"h{i}" for i in range(len(pop))]
    sex = np.where(pop.sex.numpy() == 1, "M", "F")
    return pop, MetadataTable(names, {"age": pop.age.numpy(), "sex": sex})


def test_submodel_split_members_and_regions(heads):
    pop, table = heads
    subs = build_submodels(
        pop.vertices,
        {
            "male": "sex == 'M'",
            "adult": "age >= 18",
            "cranium": {"region": "cranium"},
            "adult_face": {"where": "age >= 18", "region": ["face", "nose"]},
            "nobody": "age > 200",
        },
        metadata=table,
        regions=pop.template.regions,
        triangles=pop.triangles,
        landmarks=pop.landmarks,
    )
    male = np.flatnonzero(pop.sex.numpy() == 1)
    adult = np.flatnonzero(pop.age.numpy() >= 18)
    assert subs["male"].members.tolist() == male.tolist()
    assert subs["adult"].members.tolist() == adult.tolist()
    assert subs["male"].model.metadata["n_members"] == male.size
    assert subs["male"].model.n_components == male.size - 1
    # The male model is the model of exactly those heads.
    from torchcranio.building.build import build_model

    ref = build_model(pop.vertices[torch.as_tensor(male)])
    torch.testing.assert_close(subs["male"].model.mean, ref.mean.to(subs["male"].model.dtype))
    # Region sub-models: the region's vertices, its own triangles and landmarks.
    cranium = pop.template.regions["cranium"]
    c = subs["cranium"]
    assert c.model.n_vertices == cranium.numel()
    assert c.model.triangles.max() < cranium.numel()
    assert "opisthocranion" in c.model.landmarks and "pronasale" not in c.model.landmarks
    want = torch.cat([pop.template.regions["face"], pop.template.regions["nose"]]).unique()
    assert torch.equal(subs["adult_face"].vertex_ids, want)
    assert subs["adult_face"].members.tolist() == adult.tolist()
    # A subset too small for a model is reported, not raised.
    assert subs["nobody"].model is None and "DegenerateInputError" in subs["nobody"].error


def test_submodel_metrics_and_plot(heads, tmp_path):
    pop, table = heads
    subs = build_submodels(
        pop.vertices,
        {"all": "age >= 0", "cranium": {"region": "cranium"}},
        metadata=table,
        regions=pop.template.regions,
        triangles=pop.triangles,
    )
    curves = {
        n: submodel_metrics(s, pop.vertices, max_components=5, n_samples=20)
        for n, s in subs.items()
    }
    for c in curves.values():
        comp = np.asarray(c["compactness"])
        assert np.all(np.diff(comp) >= -1e-9) and comp[-1] == pytest.approx(1.0, abs=1e-6)
        gen = np.asarray(c["generalisation_mm"])
        assert gen.shape == (5,) and gen[-1] < gen[0]
        assert len(c["specificity_mm"]) == 5 and min(c["specificity_mm"]) > 0
    path = tmp_path / "submodels.png"
    plot_submodel_metrics(curves, path)
    assert path.stat().st_size > 5000
