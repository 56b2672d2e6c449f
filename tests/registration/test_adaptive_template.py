"""The adaptive template (thesis §4.3.1, eq. 4.1): parts follow their landmarks, the rest stays."""

from __future__ import annotations

import pytest
import torch

from torchcranio.errors import ShapeError
from torchcranio.registration.adaptive_template import (
    DEFAULT_PARTS,
    adaptive_template,
    part_landmarks,
)


@pytest.fixture(scope="module")
def head():
    from torchcranio.synthetic import head_template

    return head_template(10)


def _landmarks(head):
    names = list(head.landmarks)
    ids = torch.tensor([head.landmarks[n] for n in names])
    return names, ids, head.vertices[ids].clone()


def test_part_landmarks_follow_the_names():
    names = ["nasion", "pronasale", "vertex", "tragion_l", "subaurale_l", "superaurale_l"]
    out = part_landmarks(names)
    assert out["nose"] == [0, 1]
    assert out["ear_l"] == [5, 4, 3]  # in the order of DEFAULT_PARTS
    assert "eyes" not in out
    assert set(DEFAULT_PARTS) == {"eyes", "nose", "mouth", "ear_l", "ear_r"}


def test_a_moved_part_moves_and_the_cranium_stays(head):
    names, ids, lm = _landmarks(head)
    parts = part_landmarks(names)
    shift = torch.tensor([0.0, -3.0, 4.0], dtype=torch.float64)
    nose = torch.tensor(parts["nose"])
    lm[nose] += shift
    out = adaptive_template(
        head.vertices, head.triangles, head.regions, ids, lm, parts, stiffness=0.05
    )
    moved = out.vertices - head.vertices
    # The nose region is carried by its landmarks' rigid motion (a pure translation here).
    R, t = out.transforms["nose"]
    torch.testing.assert_close(R, torch.eye(3, dtype=torch.float64), atol=1e-9, rtol=0)
    torch.testing.assert_close(t, shift, atol=1e-9, rtol=0)
    nose_v = head.regions["nose"]
    assert float((moved[nose_v] - shift).norm(dim=1).max()) < 0.2
    # The other parts keep their place; the unconstrained back of the head follows a little.
    for part in ("eyes", "mouth", "ear_l", "ear_r"):
        assert float(moved[head.regions[part]].norm(dim=1).max()) < 0.2
    back = head.vertices[:, 2] < -40.0
    assert float(moved[back].norm(dim=1).median()) < 0.5
    assert float(moved[back].norm(dim=1).max()) < 0.2 * float(shift.norm())


def test_rigid_part_motion_is_recovered(head):
    names, ids, lm = _landmarks(head)
    parts = part_landmarks(names)
    c, s = torch.cos(torch.tensor(0.1)).item(), torch.sin(torch.tensor(0.1)).item()
    R0 = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    ear = torch.tensor(parts["ear_l"])
    centre = lm[ear].mean(0)
    lm[ear] = (lm[ear] - centre) @ R0.T + centre
    out = adaptive_template(head.vertices, head.triangles, head.regions, ids, lm, parts)
    R, t = out.transforms["ear_l"]
    torch.testing.assert_close(R, R0, atol=1e-6, rtol=0)


def test_without_parts_the_template_is_unchanged(head):
    _, ids, lm = _landmarks(head)
    out = adaptive_template(head.vertices, head.triangles, {}, ids, lm, {"nose": [0, 1, 2]})
    assert torch.equal(out.vertices, head.vertices)
    with pytest.raises(ShapeError, match="scan_landmarks"):
        adaptive_template(head.vertices, head.triangles, head.regions, ids, lm[:3], {})
