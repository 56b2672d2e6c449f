"""The symmetry-factored pipeline on the synthetic head population (thesis §5.5).

Its asymmetric generating fields are known (head roll, yaw, nose bend, plagiocephaly).

Low template resolutions (990 and 1 423 vertices) keep the whole module to a few seconds.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.building.build import build_model
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.geometry.procrustes import procrustes
from torchcranio.symmetry.symmetrise import symmetrise
from torchcranio.symmetry.topology import reflect, symmetric_topology, symmetrise_average
from torchcranio.synthetic import population

RES = 10  # 990 vertices


def _adults(**kw):
    # Adult men only: growth is then (almost) the same scaling for everybody, so each subject's
    # asymmetry is a combination of the same four fields.
    return population(60, seed=0, resolution=RES, age_range=(30.0, 60.0), sex=1, **kw)


@pytest.fixture(scope="module")
def heads():
    return _adults()


@pytest.fixture(scope="module")
def head_model(heads):
    return build_symmetry_factored_model(heads.vertices, heads.sym, heads.triangles)


def _plane_motions(p: torch.Tensor) -> torch.Tensor:
    """(3, 3N) orthonormal basis of the motions that move a symmetry plane at the mesh ``p``.

    The infinitesimal translation along x and rotations about y and z. Plane alignment removes them,
    so neither the model nor the comparison should contain them.
    """
    zero, one = torch.zeros_like(p[:, 0]), torch.ones_like(p[:, 0])
    rigid = torch.stack(
        [
            torch.stack([one, zero, zero], 1),
            torch.stack([p[:, 2], zero, -p[:, 0]], 1),
            torch.stack([-p[:, 1], p[:, 0], zero], 1),
        ]
    ).reshape(3, -1)
    return torch.linalg.qr(rigid.T)[0]


def _principal_angles_deg(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    qa = torch.linalg.qr(a.T)[0]
    qb = torch.linalg.qr(b.T)[0]
    cos = torch.linalg.svdvals(qa.T @ qb).clamp(max=1.0)
    return np.sort(torch.rad2deg(torch.acos(cos)).numpy())


def _asymmetric_angles(pop, model) -> np.ndarray:
    q = _plane_motions(model.mean)
    g = pop.asymmetric_directions.reshape(4, -1)
    g = g - (g @ q) @ q.T
    c = model.components_asym[:4].reshape(4, -1)
    c = c - (c @ q) @ q.T
    return _principal_angles_deg(c, g)


def test_symmetric_part_decodes_exactly_symmetric_heads(head_model):
    g = torch.Generator().manual_seed(0)
    b = 3.0 * torch.randn(5, head_model.n_symmetric, generator=g, dtype=head_model.dtype)
    out = head_model.symmetric(b)
    torch.testing.assert_close(reflect(out, head_model.sym), out, atol=0, rtol=0)
    torch.testing.assert_close(reflect(head_model.mean, head_model.sym), head_model.mean)


def test_leading_asymmetric_modes_span_the_generating_fields(heads, head_model):
    """Principal angles between the leading asymmetric modes and the generating fields.

    The leading four asymmetric modes against the four generating asymmetric fields, both without
    the plane motions (plane alignment removes the rigid part of the head roll and yaw; what is left
    of the roll is the neck bend, a weak field).

    Measured (seed 0, 60 heads): 0.9°, 4.0°, 5.2°, 18.5°. The largest angle is not sampling
    noise: rotating a head to align its plane also rotates its symmetric deviations from the
    mean, which adds asymmetric variation proportional to (plane angle) × (symmetric variation)
    that mixes with the weak neck field. Halving the symmetric variation (next test) shrinks it
    to 7.5°, a quarter of it to 5.6°.
    """
    angles = _asymmetric_angles(heads, head_model)
    assert angles[0] < 2.0 and angles[1] < 6.0 and angles[2] < 8.0, angles
    assert angles[3] < 24.0, angles
    # The leading asymmetric SDs are the generating ones (the four fields, mm of the whole head)
    # and then a clear drop.
    sd = head_model.stddev_asym
    assert float(sd[3]) > 1.2 * float(sd[4]), sd[:6]


def test_asymmetric_span_improves_when_symmetric_variation_shrinks(heads, head_model):
    pop = _adults(shape_scale=0.5, asymmetry=2.0)  # same asymmetry, half the symmetric variation
    model = build_symmetry_factored_model(pop.vertices, pop.sym, pop.triangles)
    angles = _asymmetric_angles(pop, model)
    assert angles.max() < 10.0, angles  # measured 7.5°
    assert angles.max() < 0.6 * _asymmetric_angles(heads, head_model).max()


def test_symmetrising_a_symmetric_head_changes_nothing():
    pop = population(3, seed=1, resolution=RES, asymmetry=0.0)
    v = pop.vertices
    assert float((reflect(v, pop.sym) - v).abs().max()) < 1e-12
    for laplacian in ("subject", "mean"):
        out = symmetrise(v, pop.sym, pop.triangles, laplacian=laplacian)
        # Measured 2e-11 mm (the sparse solve's rounding).
        assert float((out - v).abs().max()) < 1e-9, laplacian


def _bend(v: torch.Tensor, pivot: torch.Tensor, tip: torch.Tensor, phi: float) -> torch.Tensor:
    """Turn the nose sideways by a rotation about the vertical axis through ``pivot``.

    The angle fades with distance from ``tip`` (σ = 18 mm).
    """
    d = v - pivot
    a = phi * torch.exp(-((v - tip) ** 2).sum(-1) / (2 * 18.0**2))
    c, s = torch.cos(a), torch.sin(a)
    return torch.stack([c * d[:, 0] + s * d[:, 2], d[:, 1], -s * d[:, 0] + c * d[:, 2]], -1) + pivot


def test_bent_nose_symmetrisation_on_a_synthetic_head():
    """§5.5.4 on a synthetic head (1 423 vertices), two kinds of bend.

    The population's nose-bend mode is a lateral shear, antisymmetric in correspondence, so
    averaging with the reflected partner removes it exactly; the Laplacian symmetrisation keeps
    a little of it (the differential coordinates of the bent surface differ): mean 0.20 mm.

    A turned nose (a rotation about the vertical axis through the nasion, 0.2 rad at the tip):
    change of the symmetric-pair distances in the nose, against the unbent head, measured 0.14 mm
    for averaging, 0.29 mm for the (rotation-invariant) Laplacian symmetrisation and 0.56 mm
    for the plain linear Laplacian one. Unlike the thesis' scans (0.19 vs 0.42 cm, geodesic), on
    this smooth synthetic nose averaging preserves the pairs best; the rotation-invariant
    differential coordinates halve the linear variant's error.
    """
    names = population(1, seed=4, resolution=12).mode_names
    pop = population(1, seed=4, resolution=12, asymmetry=0.0)
    bend_field = population(1, seed=4, resolution=12).directions[names.index("nose_bend")]
    head, sym, tri = pop.vertices[0], pop.sym, pop.triangles

    sheared = head + 3.0 * bend_field
    torch.testing.assert_close(symmetrise_average(sheared, sym), head, atol=1e-9, rtol=0)
    lap = symmetrise(sheared, sym, tri)
    assert float((lap - head).norm(dim=-1).mean()) < 0.3

    lm = pop.landmarks
    tip = head[lm["pronasale"]]
    turned = _bend(head, head[lm["nasion"]], tip, 0.2)
    topo = symmetric_topology(sym, head)
    near = torch.exp(-((head - tip) ** 2).sum(-1) / (2 * 18.0**2)) > 0.3
    left = topo.left[near[topo.left]]
    right = topo.sym[left]
    assert left.numel() >= 5
    ref = (head[left] - head[right]).norm(dim=-1)

    def pair_change(out: torch.Tensor) -> float:
        return float(((out[left] - out[right]).norm(dim=-1) - ref).abs().mean())

    e_avg = pair_change(symmetrise_average(turned, sym))
    e_rot = pair_change(symmetrise(turned, sym, tri))
    e_lin = pair_change(symmetrise(turned, sym, tri, rotation_invariant=False))
    assert e_rot < 0.7 * e_lin, (e_avg, e_rot, e_lin)
    assert e_avg < e_rot < 0.5, (e_avg, e_rot, e_lin)


def test_half_head_completion_on_held_out_heads():
    """§5.5.5 / Fig. 5.18 on synthetic heads.

    Train on 30, complete the other 30 from their x > 0 half and midline (pose unknown: alternate a
    rigid fit of the half with the completion), against LinearModel.reconstruct_partial of plain PCA
    from the same half, at equal totals (5 + 5 vs 10 components).

    Measured (seed 2): factored 2.50 mm, PCA 2.01 mm, the mean head 5.61 mm. Here plain PCA
    completes better: the population's symmetric variation dominates and 5 symmetric modes
    explain less of it than PCA's 10, while the asymmetry that the factored model isolates is
    small.
    """
    pop = population(60, seed=2, resolution=RES)
    train, test = pop.vertices[:30], pop.vertices[30:]
    topo = symmetric_topology(pop.sym, pop.template.vertices)
    half = torch.cat([topo.left, topo.self_])
    fm = build_symmetry_factored_model(train, topo, pop.triangles, 5, 5)
    pm = build_model(train, n_components=10)

    def error(complete, start) -> float:
        current = start.expand(test.shape[0], -1, -1)
        for _ in range(3):
            r, _, t = procrustes(test[:, half], current[:, half], scale=False)
            whole = test @ r.transpose(1, 2) + t[:, None]
            current = complete(whole[:, half])
        return float((current - whole).norm(dim=-1).mean())

    e_fm = error(lambda o: fm.complete(o, half), fm.mean)
    e_pm = error(lambda o: pm.reconstruct_partial(o, half), pm.mean)
    e_mean = error(lambda o: pm.mean.expand(o.shape[0], -1, -1), pm.mean)
    assert e_fm < 0.5 * e_mean and e_pm < 0.5 * e_mean, (e_fm, e_pm, e_mean)
    assert e_fm < 1.4 * e_pm, (e_fm, e_pm)
