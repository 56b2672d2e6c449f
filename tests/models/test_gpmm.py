"""GPMMs as LinearModels of deformations (thesis §4.3.1).

The KL basis as a model, and the posterior model against the LinearModel's own Gaussian-conditioning
reconstruction.
"""

from __future__ import annotations

import pytest
import torch

from torchcranio.errors import ModelError
from torchcranio.models.gpmm import (
    basis_of,
    gaussian_process_model,
    linear_model_from_basis,
    posterior_model,
)
from torchcranio.models.linear import LinearModel, orthonormality_error
from torchcranio.registration.gpmm import DeformationKernel, gp_posterior


@pytest.fixture(scope="module")
def gpmm():
    from torchcranio.synthetic import head_template

    tpl = head_template(6)
    return tpl, gaussian_process_model(tpl, DeformationKernel(), rank=20, n_inducing=300)


def test_gpmm_is_a_linear_model_of_deformations(gpmm):
    tpl, model = gpmm
    assert isinstance(model, LinearModel)
    assert model.n_components == 60 and model.n_vertices == tpl.n_vertices
    torch.testing.assert_close(model.mean, tpl.vertices)
    assert orthonormality_error(model.components) < 1e-10
    sd = model.stddev
    torch.testing.assert_close(sd[0::3], sd[1::3])
    torch.testing.assert_close(sd[0::3], sd[2::3])
    assert bool((sd[:-3] >= sd[3:] - 1e-12).all())
    assert model.landmarks == dict(tpl.landmarks) and model.metadata["kind"] == "gpmm"
    basis = basis_of(model)
    again = linear_model_from_basis(model.mean, basis)
    torch.testing.assert_close(again.components, model.components)


def test_posterior_model_is_the_conditional_of_the_model(gpmm):
    tpl, model = gpmm
    names = ["pronasale", "vertex", "tragion_r", "gnathion", "eurion_l"]
    ids = torch.tensor([tpl.landmarks[n] for n in names])
    g = torch.Generator().manual_seed(5)
    targets = tpl.vertices[ids] + 3.0 * torch.randn(5, 3, generator=g, dtype=torch.float64)
    post = posterior_model(model, ids, targets, noise=0.7)
    ref = model.reconstruct_partial(targets, ids, noise=0.7)
    torch.testing.assert_close(post.mean, ref, atol=1e-8, rtol=0)
    basis = basis_of(model)
    direct = gp_posterior(
        basis.eigenvectors, basis.eigenvalues, ids, targets - tpl.vertices[ids], 0.7
    )
    torch.testing.assert_close(post.mean - tpl.vertices, direct.mean, atol=1e-10, rtol=0)
    # Conditioning removes variance: every posterior eigenvalue is at most the prior's.
    assert bool((post.stddev <= model.stddev + 1e-9).all())
    assert float(post.stddev.square().sum()) < float(model.stddev.square().sum())


def test_basis_of_rejects_other_models():
    m = LinearModel(torch.zeros(4, 3), torch.eye(12)[[0, 4, 8]].reshape(3, 4, 3), torch.ones(3))
    with pytest.raises(ModelError, match="scalar basis"):
        basis_of(m)
