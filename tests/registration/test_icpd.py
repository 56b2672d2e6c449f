"""ICPD (thesis Algorithm 1, steps 4-16) on a synthetic scan with known correspondence."""

from __future__ import annotations

import pytest
import torch

from torchcranio.errors import ParameterError, ShapeError
from torchcranio.metrics.correspondence import nearest_point_error, true_correspondence_error
from torchcranio.registration.icpd import icpd


@pytest.fixture(scope="module")
def setting():
    from torchcranio.synthetic import head_template
    from torchcranio.synthetic.scan import scan

    tpl = head_template(8)
    sc = scan(tpl.vertices, seed=2, template=tpl, max_rotation_deg=0.0, max_translation_mm=0.0)
    return tpl, sc


def test_icpd_undoes_an_affine_misalignment(setting):
    tpl, sc = setting
    B = torch.tensor([[1.04, 0.02, 0.0], [0.0, 0.97, 0.03], [0.01, 0.0, 1.02]]).double()
    start = tpl.vertices @ B.T + torch.tensor([2.0, -1.5, 1.0]).double()
    res = icpd(start, sc.vertices, max_iter=6, tol=0.01, low_rank=30)
    before = nearest_point_error(start, sc.vertices, sc.triangles)
    after = nearest_point_error(res.points, sc.vertices, sc.triangles)
    assert float(after) < 0.5 * float(before)
    err = true_correspondence_error(
        res.points, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    err0 = true_correspondence_error(
        start, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
    )
    assert float(err.median()) < float(err0.median())
    assert res.loops == len(res.changed) and 1 <= res.loops <= 6
    assert res.changed[-1] < res.changed[0]


def test_icpd_validates_input(setting):
    tpl, sc = setting
    with pytest.raises(ParameterError, match="max_iter"):
        icpd(tpl.vertices, sc.vertices, max_iter=0)
    with pytest.raises(ParameterError, match="trim"):
        icpd(tpl.vertices, sc.vertices, trim=0.5)
    with pytest.raises(ShapeError, match="unbatched"):
        icpd(tpl.vertices[None], sc.vertices)


def _landmark_aligned_subject():
    """Subject 1 at resolution 12, its clean scan, and the template aligned by its landmarks."""
    from torchcranio.geometry.procrustes import procrustes
    from torchcranio.synthetic import population
    from torchcranio.synthetic.scan import scan

    pop = population(1, seed=1, resolution=12)
    tpl = pop.template
    sc = scan(pop.vertices[0], seed=0, template=tpl)
    names = list(tpl.landmarks)
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    R, s, t = procrustes(tpl.vertices[ids], torch.stack([sc.landmarks[n] for n in names]))
    return tpl, sc, s * tpl.vertices @ R.T + t


def _tce(points, tpl, sc) -> float:
    return float(
        true_correspondence_error(
            points, tpl.triangles, sc.vertices, sc.source_triangle, sc.source_barycentric
        ).median()
    )


def test_hysteresis_lets_the_selection_settle():
    # Vertices halfway between two scan points swap them at every small move: without
    # hysteresis the changed count stays above 0.1 % on this subject; with it the loop stops.
    tpl, sc, start = _landmark_aligned_subject()
    kw = {"max_iter": 12, "tol": 1e-3, "beta": 2.0, "lam": 3.0, "trim": 3.0}
    kw |= {"max_points": 1000, "low_rank": 30}
    plain = icpd(start, sc.vertices, **kw)
    settled = icpd(start, sc.vertices, hysteresis=0.2, **kw)
    assert settled.converged and settled.changed[-1] < 1e-3 * tpl.n_vertices
    assert not plain.converged and plain.changed[-1] > settled.changed[-1]
    assert _tce(settled.points, tpl, sc) <= 1.1 * _tce(plain.points, tpl, sc)
    with pytest.raises(ParameterError, match="hysteresis"):
        icpd(start, sc.vertices, hysteresis=-0.1)


def test_warm_start_refines_in_few_em_iterations_at_the_same_accuracy():
    # After the first loop the template is on the scan: a loop that starts CPD from the last
    # σ² on a fixed kernel basis needs one or two EM iterations where a fresh CPD anneals again.
    tpl, sc, start = _landmark_aligned_subject()
    kw = {"max_iter": 12, "tol": 1e-3, "beta": 2.0, "lam": 3.0, "trim": 3.0, "hysteresis": 0.2}
    kw |= {"max_points": 1000, "low_rank": 30}
    cold = icpd(start, sc.vertices, **kw)
    warm = icpd(start, sc.vertices, warm_start=True, **kw)
    assert len(warm.iterations) == warm.loops and len(cold.iterations) == cold.loops
    assert warm.iterations[0] == cold.iterations[0] > 5  # the first loop is the same CPD
    assert max(warm.iterations[1:]) <= 3 < min(cold.iterations[1:])
    assert sum(warm.iterations) < 0.5 * sum(cold.iterations)
    assert warm.converged
    assert _tce(warm.points, tpl, sc) <= _tce(cold.points, tpl, sc) + 0.1
    # Without the low-rank kernel only σ² is carried over (cpd.nonrigid every loop).
    kw["max_iter"] = 3
    full = icpd(start, sc.vertices, warm_start=True, **{**kw, "low_rank": None})
    assert max(full.iterations[1:]) <= 3 < full.iterations[0]
