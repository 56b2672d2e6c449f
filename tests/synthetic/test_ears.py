"""Synthetic ears: template, mirroring, population, 2D landmarks and the collection.

The template in the head frame, mirroring, the population in correspondence, 2D landmark sets under
SOP cameras and the ear collection.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchcranio import ParameterError
from torchcranio.synthetic.ears import (
    EAR_LANDMARK_NAMES,
    EAR_PARAMETERS,
    EAR_TO_HEAD,
    ear_collection,
    ear_landmarks_2d,
    ear_population,
    ear_template,
    from_canonical_right,
    mirror_ear,
    to_canonical_right,
)

SPACING = 1.2  # 1 531 vertices


def test_default_resolution_is_near_the_thesis():
    assert abs(ear_template().n_vertices - 7111) < 200


def test_template_mesh_and_landmarks_in_the_head_frame():
    t = ear_template(SPACING)
    assert len(EAR_LANDMARK_NAMES) == 55 and len(set(t.landmarks.values())) == 55
    assert tuple(t.landmarks) == EAR_LANDMARK_NAMES
    m = trimesh.Trimesh(t.vertices.numpy(), t.triangles.numpy(), process=False)
    assert m.is_winding_consistent and m.euler_number == 1  # a disc
    assert np.rad2deg(m.face_angles.min()) > 5.0
    # A right ear sits on the subject's right (x < 0) and faces out of the head (−x).
    assert float(t.vertices[:, 0].max()) < -50.0
    assert (m.face_normals[:, 0] < 0).mean() > 0.95
    # Ear length (top of the helix to the bottom of the lobe) of an adult ear, about 60 mm.
    lm = t.vertices[t.landmark_indices()]
    length = float(lm[:, 1].max() - lm[:, 1].min())
    assert 45.0 < length < 65.0
    R, _ = EAR_TO_HEAD
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_left_and_right_are_mirror_images_and_the_round_trip_is_exact():
    right, left = ear_template(SPACING, "right"), ear_template(SPACING, "left")
    torch.testing.assert_close(mirror_ear(left.vertices), right.vertices, rtol=0, atol=1e-12)
    assert torch.equal(left.triangles[:, [0, 2, 1]], right.triangles)
    assert torch.equal(to_canonical_right(right.vertices, "right"), right.vertices)
    torch.testing.assert_close(to_canonical_right(left.vertices, "left"), right.vertices)
    back = from_canonical_right(to_canonical_right(left.vertices, "left"), "left")
    assert torch.equal(back, left.vertices)
    pop_l = ear_population(3, seed=1, spacing=SPACING, side="left")
    pop_r = ear_population(3, seed=1, spacing=SPACING, side="right")
    torch.testing.assert_close(to_canonical_right(pop_l.vertices, "left"), pop_r.vertices)
    with pytest.raises(ParameterError):
        to_canonical_right(left.vertices, "up")


def test_population_correspondence_and_parameters():
    pop = ear_population(40, seed=2, spacing=SPACING)
    t = pop.template
    assert pop.vertices.shape == (40, t.n_vertices, 3)
    torch.testing.assert_close(pop.landmarks, pop.vertices[:, t.landmark_indices()])
    names = [p[0] for p in EAR_PARAMETERS]
    top = pop.landmarks[:, EAR_LANDMARK_NAMES.index("helix_06"), 1]
    bottom = pop.landmarks[:, EAR_LANDMARK_NAMES.index("lobule_03"), 1]
    span = (top - bottom).numpy()
    half_len = pop.parameters[:, names.index("half_length_mm")].numpy()
    assert np.corrcoef(span, half_len)[0, 1] > 0.8  # size drives ear length


def test_landmarks_2d_follow_scaled_orthographic_cameras():
    data = ear_landmarks_2d(12, seed=4, noise=0.5, spacing=SPACING)
    x = data.ears.landmarks.numpy()
    r, s, t = data.rotation.numpy(), data.scale.numpy(), data.translation.numpy()
    for i in range(12):  # independent evaluation of eq. 6.3 per ear
        ref = s[i] * (x[i] @ r[i].T)[:, :2] + t[i]
        np.testing.assert_allclose(data.clean[i].numpy(), ref, atol=1e-9)
        assert np.allclose(r[i] @ r[i].T, np.eye(3)) and np.linalg.det(r[i]) > 0
        # The camera looks at the right ear from outside: its viewing axis is near +x.
        assert r[i][2, 0] < -0.6
    resid = (data.points - data.clean).numpy()
    assert resid.std() == pytest.approx(0.5, rel=0.15)
    assert bool(((data.clean >= 0) & (data.clean <= 256)).all())


def test_ear_collection_shapes_pairs_and_ground_truth():
    c = ear_collection(3, n_train=40, n_test=12, n_pairs=4, spacing=SPACING)
    v = c.template.n_vertices
    assert c.meshes.shape == (20, v, 3) and c.subjects.tolist()[:4] == [0, 0, 1, 1]
    assert c.train_landmarks_2d.shape == (40, 55, 2) and c.test_landmarks_2d.shape == (12, 55, 2)
    assert c.train_ears.shape == (40, v, 3) and c.test_ears.shape == (12, v, 3)
    # Both ears of a subject are close (same coefficients up to the asymmetry), others not.
    d = (c.meshes[:, None] - c.meshes[None]).norm(dim=-1).mean(-1)
    same = d[torch.arange(0, 20, 2), torch.arange(1, 20, 2)]
    assert float(same.mean()) < 0.5 * float(d[d > 0].mean())
    # Pairs show the same true ear through different cameras.
    i, j = c.test_pairs.T
    assert torch.equal(c.test_ears[i], c.test_ears[j])
    assert float((c.test_cameras.R[i] - c.test_cameras.R[j]).abs().max()) > 1e-3
    # Every set is its true ear through its camera, plus noise of 1-2 px.
    R, s, t = c.train_cameras
    clean = s[:, None, None] * (c.train_ears[:, c.landmark_ids] @ R.transpose(1, 2))[..., :2]
    resid = c.train_landmarks_2d - clean - t[:, None]
    sd = resid.reshape(40, -1).std(-1)
    assert float((sd / c.train_noise - 1).abs().max()) < 0.35
    assert 1.0 <= float(c.train_noise.min()) and float(c.train_noise.max()) <= 2.0


def test_bad_arguments():
    with pytest.raises(ParameterError):
        ear_template(spacing=10.0)
    with pytest.raises(ParameterError):
        ear_population(0)
    with pytest.raises(ParameterError):
        ear_landmarks_2d(2, noise=-1.0)
    with pytest.raises(ParameterError):
        ear_collection(n_test=10, n_pairs=6, spacing=SPACING)
