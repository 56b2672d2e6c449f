"""Component budgets of the symmetry-factored model: allocation by explained variance."""

from __future__ import annotations

import pytest
import torch

from torchcranio import ParameterError
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.models.symmetry_factored import allocate_by_variance
from torchcranio.synthetic import population


def test_allocation_keeps_the_largest_pooled_variances():
    sym = torch.tensor([9.0, 5.0, 3.0, 1.0])
    asym = torch.tensor([4.0, 2.5, 0.5])
    pooled = sorted([(float(v), "s") for v in sym] + [(float(v), "a") for v in asym], reverse=True)
    for k in range(1, 8):
        want_s = sum(1 for _, part in pooled[:k] if part == "s")
        assert allocate_by_variance(sym, asym, k) == (want_s, k - want_s)
    with pytest.raises(ParameterError, match="n_components"):
        allocate_by_variance(sym, asym, 8)


@pytest.fixture(scope="module")
def heads():
    return population(30, seed=11, resolution=8, asymmetry_fraction=0.05)


def test_budget_at_build_equals_truncating_the_full_model(heads):
    full = build_symmetry_factored_model(heads.vertices, heads.sym, heads.triangles)
    fm = build_symmetry_factored_model(heads.vertices, heads.sym, heads.triangles, n_components=10)
    assert fm.n_components == 10
    ks, ka = allocate_by_variance(full.stddev_sym, full.stddev_asym, 10)
    assert (fm.n_symmetric, fm.n_asymmetric) == (ks, ka)
    cut = full.truncate(10)
    torch.testing.assert_close(fm.stddev_sym, cut.stddev_sym)
    torch.testing.assert_close(fm.components_asym, cut.components_asym)
    # The kept modes are the ten largest variances of the two parts together.
    kept = torch.cat([fm.stddev_sym, fm.stddev_asym]) ** 2
    left = torch.cat([full.stddev_sym[ks:], full.stddev_asym[ka:]]) ** 2
    assert float(kept.min()) >= float(left.max()) - 1e-9
    # With 5 % asymmetry most of a small budget is symmetric.
    assert ks > ka >= 1
    # Fixed splits are still available, and the two ways exclude each other.
    fixed = full.truncate(n_symmetric=5, n_asymmetric=5)
    assert (fixed.n_symmetric, fixed.n_asymmetric) == (5, 5)
    with pytest.raises(ParameterError, match="not both"):
        full.truncate(10, n_symmetric=5)
    with pytest.raises(ParameterError, match="not both"):
        build_symmetry_factored_model(
            heads.vertices, heads.sym, heads.triangles, 5, 5, n_components=10
        )


def test_a_part_without_modes_still_decodes_projects_and_completes(heads):
    full = build_symmetry_factored_model(heads.vertices, heads.sym, heads.triangles)
    sym_only = full.truncate(n_symmetric=6, n_asymmetric=0)
    b_sym, b_asym = sym_only.project(heads.vertices[:3])
    assert b_sym.shape == (3, 6) and b_asym.shape == (3, 0)
    out = sym_only(b_sym, b_asym)
    # Decoding without asymmetric modes gives exactly symmetric heads.
    mirrored = out[:, sym_only.sym] * torch.tensor([-1.0, 1.0, 1.0], dtype=out.dtype)
    torch.testing.assert_close(out, mirrored, atol=1e-9, rtol=0)
    half = torch.cat([sym_only.topology.left, sym_only.topology.self_])
    assert sym_only.complete(heads.vertices[:2, half], half).shape == (
        2,
        heads.vertices.shape[1],
        3,
    )
