"""``torchcranio assess MODEL SCAN [SCAN2]``: registration, distances, JSON and pictures."""

from __future__ import annotations

import json

import pytest

from torchcranio.analysis import mahalanobis
from torchcranio.building.build import build_model
from torchcranio.cli import main
from torchcranio.io import save, save_landmarks, save_mesh
from torchcranio.synthetic import population, scan, scaphocephaly

RES = 10


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("assess")
    pop = population(40, seed=50, resolution=RES)
    model = build_model(
        pop.vertices,
        triangles=pop.triangles,
        weighted=True,
        landmarks=pop.landmarks,
        n_components=12,
    )
    save(model, folder / "model.safetensors")
    pair = scaphocephaly(1, seed=3, resolution=RES, age_range=(20.0, 30.0))
    for name, heads in (("pre", pair.pre), ("post", pair.post)):
        s = scan(heads.vertices[0], seed=4, noise=0.1, density=14)
        save_mesh(s, folder / f"{name}.ply")
        save_landmarks(s.landmarks, folder / f"{name}_marks.json")
    return folder, model, pair


def test_assess_two_scans_prints_writes_and_agrees_with_the_truth(files, capsys):
    folder, model, pair = files
    out = folder / "out"
    rc = main(
        [
            "assess",
            str(folder / "model.safetensors"),
            str(folder / "pre.ply"),
            str(folder / "post.ply"),
            "--landmarks",
            str(folder / "pre_marks.json"),
            str(folder / "post_marks.json"),
            "--components",
            "3",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert text.count("over the first 3 components") == 3 and "closer to the norm" in text
    record = json.loads((out / "assessment.json").read_text())
    a = record["assessment"]
    assert a["pre"]["n_components"] == 3 and len(a["pre"]["z"][0]) == 3
    for name in ("pc12.png", "deviation_pre.png", "deviation_post.png"):
        assert (out / name).stat().st_size > 5000, name
    # The registered scans score about what the true shapes (known correspondence) score:
    # registering the model mean to a scan pulls it a little towards the mean (over 12 fresh
    # scans of this set-up: 0.0 to 0.4 SD lower), never by more than 0.5 SD.
    for state, heads in (("pre", pair.pre), ("post", pair.post)):
        truth = mahalanobis(model, heads.vertices[0], n_components=3)
        got = a[state]["distance_sd"][0]
        assert abs(got - float(truth.distance)) < 0.5, state
        assert record["scans"][0]["registration_qc"]["nearest_point_error"] < 1.0
    assert a["post"]["distance_sd"][0] < a["pre"]["distance_sd"][0]


def test_assess_finds_landmarks_next_to_the_scan_and_checks_arguments(files, capsys, tmp_path):
    folder, _, _ = files
    (folder / "pre.json").write_text((folder / "pre_marks.json").read_text())
    rc = main(
        [
            "assess",
            str(folder / "model.safetensors"),
            str(folder / "pre.ply"),
            "--out",
            str(tmp_path / "one"),
        ]
    )
    assert rc == 0
    assert "over the first 2 components" in capsys.readouterr().out
    record = json.loads((tmp_path / "one" / "assessment.json").read_text())
    assert "landmark_error" in record["scans"][0]["registration_qc"]
    rc = main(
        [
            "assess",
            str(folder / "model.safetensors"),
            str(folder / "pre.ply"),
            "--landmarks",
            "a.json",
            "b.json",
        ]
    )
    assert rc == 2 and "--landmarks" in capsys.readouterr().err
