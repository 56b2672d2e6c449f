"""The model-building job on scans without landmark files, in any pose and unit.

Each is placed by the landmark-free placement and registered.
"""

from __future__ import annotations

import torch
from scipy.spatial.transform import Rotation

from torchcranio.io import save_mesh
from torchcranio.pipeline import build_from_scans
from torchcranio.pipeline.jobs import read_registered
from torchcranio.synthetic import population
from torchcranio.synthetic.scan import scan

RES = 8


def test_scans_without_landmarks_in_any_pose_are_registered(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    pop = population(2, seed=21, resolution=RES)
    truth = {}
    for i in range(2):
        s = scan(pop.vertices[i], seed=30 + i, density=12, atlas_size=0)
        rot = torch.from_numpy(Rotation.random(random_state=40 + i).as_matrix())
        unit = 10.0 if i == 1 else 1.0  # the second one in centimetres
        v = (s.vertices.double() @ rot.T) / unit
        save_mesh((v, s.triangles), folder / f"head_{i}.ply")  # no landmark file
        truth[f"head_{i}"] = pop.vertices[i] @ (rot @ s.rotation).T + s.translation @ rot.T
    cfg = {
        "scans": str(folder),
        "output": str(tmp_path / "out"),
        "template": {"synthetic": RES},
        "require_landmarks": False,
        "registration": {"method": "cpd_lb", "options": {"max_points": 600}},
        "metrics": {"enabled": False},
        "execution": {"threads": 1},
    }
    res = build_from_scans(cfg)
    assert [r["status"] for r in res.items] == ["done"] * 2
    for r in res.items:
        assert r["qc"]["nearest_point_error"] < 1.5
        assert r["qc"]["scan_to_mm"] == (10.0 if r["name"] == "head_1" else 1.0)
    # True correspondence: a wrong pose puts vertices tens of millimetres from their truth.
    for r in res.items:
        got, _ = read_registered(r["file"])
        err = (got - truth[r["name"]]).norm(dim=1)
        assert float(err.median()) < 6.0, r["name"]
