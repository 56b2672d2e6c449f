"""Synthetic ears: template, population in correspondence, 2D landmarks under SOP cameras."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from torchcranio import ParameterError
from torchcranio.synthetic.ears import (
    EAR_LANDMARK_NAMES,
    EAR_PARAMETERS,
    ear_landmarks_2d,
    ear_population,
    ear_template,
)


def test_template_mesh_and_landmarks():
    t = ear_template()
    assert 2000 <= t.n_vertices <= 5000
    assert len(EAR_LANDMARK_NAMES) == 55 and len(set(t.landmarks.values())) == 55
    assert tuple(t.landmarks) == EAR_LANDMARK_NAMES
    m = trimesh.Trimesh(t.vertices.numpy(), t.triangles.numpy(), process=False)
    assert m.is_winding_consistent and m.euler_number == 1  # a disc
    assert np.rad2deg(m.face_angles.min()) > 5.0
    assert (m.face_normals[:, 2] > 0).mean() > 0.95  # facing out of the head (+z)
    # Ear length (top of the helix to the bottom of the lobe) of an adult ear, about 60 mm.
    lm = t.vertices[t.landmark_indices()]
    length = float(lm[:, 1].max() - lm[:, 1].min())
    assert 45.0 < length < 65.0
    # The helix crest stands above the scapha and the concha floor lies below the scalp.
    helix = t.vertices[[t.landmarks[f"helix_{i:02d}"] for i in range(4, 16)], 2]
    assert float(helix.min()) > 3.0
    assert float(t.vertices[:, 2].min()) < -3.0


def test_population_correspondence_and_parameters():
    pop = ear_population(40, seed=2)
    t = pop.template
    assert pop.vertices.shape == (40, t.n_vertices, 3)
    assert torch.equal(pop.triangles, t.triangles)
    torch.testing.assert_close(pop.landmarks, pop.vertices[:, t.landmark_indices()])
    names = [p[0] for p in EAR_PARAMETERS]
    top = pop.landmarks[:, EAR_LANDMARK_NAMES.index("helix_06"), 1]
    bottom = pop.landmarks[:, EAR_LANDMARK_NAMES.index("lobule_03"), 1]
    span = (top - bottom).numpy()
    half_len = pop.parameters[:, names.index("half_length_mm")].numpy()
    assert np.corrcoef(span, half_len)[0, 1] > 0.8  # size drives ear length
    assert pop.parameters[:, names.index("half_length_mm")].std() > 1.0


def test_landmarks_2d_follow_scaled_orthographic_cameras():
    data = ear_landmarks_2d(12, seed=4, noise=0.5)
    x = data.ears.landmarks.numpy()
    r, s, t = data.rotation.numpy(), data.scale.numpy(), data.translation.numpy()
    # Independent evaluation of eq. 6.3 per ear.
    for i in range(12):
        ref = s[i] * (x[i] @ r[i].T)[:, :2] + t[i]
        np.testing.assert_allclose(data.clean[i].numpy(), ref, atol=1e-9)
        assert np.allclose(r[i] @ r[i].T, np.eye(3)) and np.linalg.det(r[i]) > 0
        # An affine camera fitted by least squares explains the clean points exactly.
        a = np.c_[x[i], np.ones(55)]
        coef, *_ = np.linalg.lstsq(a, data.clean[i].numpy(), rcond=None)
        assert np.abs(a @ coef - data.clean[i].numpy()).max() < 1e-8
    resid = (data.points - data.clean).numpy()
    assert resid.std() == pytest.approx(0.5, rel=0.15)
    assert bool(((data.clean >= 0) & (data.clean <= 256)).all())


def test_bad_arguments():
    with pytest.raises(ParameterError):
        ear_template(spacing=10.0)
    with pytest.raises(ParameterError):
        ear_population(0)
    with pytest.raises(ParameterError):
        ear_landmarks_2d(2, noise=-1.0)
