"""register(): input forms, batches, errors, and the acceptance checks.

The acceptance checks of the correspondence issue run on the synthetic population (fixed seeds, a
small template).
"""

from __future__ import annotations

import pytest
import torch

from torchcranio.errors import MeshError, ParameterError
from torchcranio.metrics.correspondence import (
    nearest_point_error,
    symmetry_contour,
    symmetry_contour_error,
    tangential_error,
    true_correspondence_error,
)
from torchcranio.registration import RegistrationBatch, register

# The acceptance runs use register()'s defaults.
FAST: dict = {}


@pytest.fixture(scope="module")
def small():
    from torchcranio.synthetic import head_template
    from torchcranio.synthetic.scan import scan

    tpl = head_template(8)
    sc = scan(tpl.vertices * 1.03, seed=4, template=tpl)
    return tpl, sc


def test_input_forms_give_the_same_result(small):
    tpl, sc = small
    kw = {"method": "cpd_lb", "cpd_nonrigid": False}
    ref = register(tpl, sc, **kw)
    assert ref.vertices.shape == tpl.vertices.shape
    assert list(ref.timings)[:3] == ["input", "align", "cpd_affine"]
    assert ref.qc["nearest_point_error"] < 1.0
    # A (vertices, triangles) template, trimesh scan, landmarks given explicitly.
    names = list(tpl.landmarks)
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    lm = torch.stack([sc.landmarks[n] for n in names])
    other = register((tpl.vertices, tpl.triangles), sc.to_trimesh(), ids, lm, **kw)
    torch.testing.assert_close(other.vertices, ref.vertices, atol=1e-6, rtol=0)
    # A bare point cloud: projection onto its points, the fit stays close.
    cloud = register(tpl, sc.vertices, ids, lm, **kw)
    assert float((cloud.vertices - ref.vertices).norm(dim=1).median()) < 1.0


def test_a_list_of_scans_is_a_batch(small):
    tpl, sc = small
    kw = {"method": "cpd_lb", "cpd_nonrigid": False}
    batch = register(tpl, [sc, sc], **kw)
    assert isinstance(batch, RegistrationBatch) and len(batch) == 2
    assert batch.vertices.shape == (2, *tpl.vertices.shape)
    torch.testing.assert_close(batch.vertices[0], batch.vertices[1])
    assert set(batch.timings) >= {"align", "cpd_affine", "lb_projection"}


def test_register_rejects_bad_arguments(small):
    tpl, sc = small
    with pytest.raises(ParameterError, match="method"):
        register(tpl, sc, method="nicp")
    with pytest.raises(ParameterError, match="give both"):
        register(tpl, sc, template_landmarks=torch.tensor([0, 1, 2]))
    with pytest.raises(MeshError, match="sym"):
        register((tpl.vertices, tpl.triangles), sc, torch.tensor([0, 1, 2]),
                 sc.vertices[:3], method="sacpd_lb")  # fmt: skip


# --------------------------------------------------------------------------------------------
# Acceptance on the synthetic population


@pytest.fixture(scope="module")
def subject():
    from torchcranio.synthetic import population

    pop = population(1, seed=1, resolution=12)
    tpl = pop.template
    # 30 % of the cranium missing: a ball around the vertex holding 30 % of its template vertices.
    cranium = tpl.vertices[tpl.regions["cranium"]]
    centre = tpl.vertices[tpl.landmarks["vertex"]]
    radius = float((cranium - centre).norm(dim=1).quantile(0.3))
    return pop, tpl, centre, radius


def _scan(subject, **kw):
    from torchcranio.synthetic.scan import scan

    pop, tpl, _, _ = subject
    return scan(pop.vertices[0], seed=0, template=tpl, **kw)


def _errors(subject, res, sc, covered=None):
    pop, tpl, _, _ = subject
    tce = true_correspondence_error(
        res.vertices, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    v = res.vertices if covered is None else res.vertices[covered]
    return float(tce.median()), float(nearest_point_error(v, sc.vertices, sc.triangles))


@pytest.fixture(scope="module")
def clean_icpd(subject):
    sc = _scan(subject)
    return sc, register(subject[1], sc, method="icpd", **FAST)


@pytest.mark.slow
def test_icpd_lb_on_a_clean_scan(subject, clean_icpd):
    sc, res = clean_icpd
    tce, npe = _errors(subject, res, sc)
    assert tce <= 2.0  # median true correspondence error, millimetres
    assert npe <= 0.5  # mean nearest-point error, millimetres
    assert res.qc["nearest_point_error"] == pytest.approx(npe)
    assert set(res.timings) >= {"align", "adapt", "icpd", "lb_projection"}


@pytest.mark.slow
def test_adaptive_template_lowers_the_face_error(subject, clean_icpd):
    # The parts of eq. 4.1 are on the face: adapting the template to the landmarks must bring
    # the face closer to its true correspondence than the similarity alignment alone
    # (thesis Fig. 4.12, before ICPD).
    _, tpl, _, _ = subject
    sc, adapted = clean_icpd
    face = torch.zeros(tpl.n_vertices, dtype=torch.bool)
    for name in ("face", "eyes", "nose", "mouth"):
        face[tpl.regions[name]] = True
    on_face = face[tpl.triangles[sc.source_triangle]].all(1)

    def face_error(vertices):
        return float(
            true_correspondence_error(
                vertices, tpl.triangles, sc.vertices[on_face], sc.source_triangle[on_face],
                sc.source_barycentric[on_face], reduction="median",
            )
        )  # fmt: skip

    assert face_error(adapted.stages["adapted"]) < 0.95 * face_error(adapted.stages["aligned"])
    plain = register(tpl, sc, method="icpd", adapt=False, **FAST)
    assert "adapted" not in plain.stages


@pytest.mark.slow
@pytest.mark.parametrize("case", ["outliers", "hole", "noise"])
def test_icpd_lb_is_robust(subject, clean_icpd, case):
    pop, tpl, centre, radius = subject
    sc0, res0 = clean_icpd
    tce0, npe0 = _errors(subject, res0, sc0)
    covered = None
    if case == "outliers":  # 0.6 × the template's point count
        sc = _scan(subject, outliers=0.6 * tpl.n_vertices / sc0.vertices.shape[0])
    elif case == "hole":
        sc = _scan(subject, holes=[(centre, radius)])
        covered = (pop.vertices[0] - centre).norm(dim=1) >= radius  # NPE where there is data
    else:
        sc = _scan(subject, noise=0.5)
    res = register(tpl, sc, method="icpd", **FAST)
    tce, npe = _errors(subject, res, sc, covered)
    assert tce <= 2.0 * tce0
    assert npe <= 2.0 * npe0


@pytest.mark.slow
def test_sacpd_lb_keeps_the_contour_and_symmetry(subject):
    from torchcranio.registration.sacpd import asymmetry

    pop, tpl, _, _ = subject
    sc = _scan(subject)
    sym = register(tpl, sc, method="sacpd_lb")
    cpd_lb = register(tpl, sc, method="cpd_lb")
    self_ids = (tpl.sym == torch.arange(tpl.n_vertices)).nonzero()[:, 0]
    truth = pop.vertices[0] @ sc.rotation.T + sc.translation
    contour = symmetry_contour(truth, tpl.triangles, reference=tpl.vertices)

    def sliding(res):
        sce = symmetry_contour_error(res.vertices, self_ids, contour)
        return float(sce)

    assert sliding(sym) < sliding(cpd_lb)
    # The symmetric stage is exactly symmetric; the projection then adds the data's asymmetry.
    size = float((tpl.vertices.amax(0) - tpl.vertices.amin(0)).norm())
    assert float(asymmetry(sym.stages["symmetric"], tpl.sym)) <= 1e-5 * size
    tan_sym = tangential_error(
        sym.vertices, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    assert torch.isfinite(tan_sym).all()


@pytest.mark.slow
def test_adaptive_template_lowers_loops_and_error_over_subjects():
    # Thesis Fig. 4.12 is a population claim: over several subjects, starting ICPD from the
    # adaptive template needs fewer loops and ends closer to the true correspondence than
    # starting from the similarity-aligned template. Per subject either can win.
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    loops = {True: 0.0, False: 0.0}
    error = {True: 0.0, False: 0.0}
    for seed in range(1, 6):
        pop = population(1, seed=seed, resolution=12)
        tpl = pop.template
        sc = scan(pop.vertices[0], seed=0, template=tpl)
        for adapt in (True, False):
            res = register(tpl, sc, method="icpd", adapt=adapt)
            # The hysteresis lets every run meet the 0.1 % stopping rule of Algorithm 1.
            assert res.qc["changed_fraction"] < 1e-3
            loops[adapt] += res.qc["loops"]
            error[adapt] += float(
                true_correspondence_error(
                    res.vertices,
                    tpl.triangles,
                    sc.vertices,
                    sc.source_triangle,
                    sc.source_barycentric,
                ).median()
            )
    assert loops[True] < loops[False]
    assert error[True] < error[False]
