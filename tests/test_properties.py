"""Property-based checks (hypothesis) of invariants that every input must satisfy."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchcranio import LinearModel
from torchcranio.geometry.procrustes import procrustes
from torchcranio.symmetry.topology import from_reduced, reflect, to_reduced

SETTINGS = settings(max_examples=25, deadline=None)


def _rotation(axis: torch.Tensor, angle: float) -> torch.Tensor:
    """Rodrigues' formula: (3, 3) rotation by ``angle`` about ``axis``."""
    k = axis / axis.norm()
    K = torch.tensor([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]], dtype=k.dtype)
    return torch.eye(3, dtype=k.dtype) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    angle=st.floats(-3.0, 3.0),
    scale=st.floats(0.2, 5.0),
    n=st.integers(4, 40),
)
def test_procrustes_recovers_any_similarity(seed: int, angle: float, scale: float, n: int) -> None:
    g = torch.Generator().manual_seed(seed)
    source = torch.randn(n, 3, generator=g, dtype=torch.float64)
    R = _rotation(torch.randn(3, generator=g, dtype=torch.float64) + 1e-3, angle)
    t = 10 * torch.randn(3, generator=g, dtype=torch.float64)
    target = scale * source @ R.T + t
    fit = procrustes(source, target, scale=True)
    R_hat, s_hat, t_hat = fit
    assert torch.allclose(R_hat, R, atol=1e-8)
    assert abs(float(s_hat) - scale) < 1e-8 * scale
    assert torch.allclose(t_hat, t, atol=1e-7)
    assert abs(float(torch.linalg.det(R_hat)) - 1.0) < 1e-10  # never a reflection


@st.composite
def symmetric_layouts(draw: st.DrawFn) -> torch.Tensor:
    """A random symmetry permutation: pairs and self-symmetric vertices in random order."""
    n_pairs = draw(st.integers(1, 12))
    n_self = draw(st.integers(0, 6))
    order = torch.randperm(
        2 * n_pairs + n_self, generator=torch.Generator().manual_seed(draw(st.integers(0, 9999)))
    )
    sym = torch.empty_like(order)
    for p in range(n_pairs):
        a, b = order[2 * p], order[2 * p + 1]
        sym[a], sym[b] = b, a
    for i in order[2 * n_pairs :]:
        sym[i] = i
    return sym


@SETTINGS
@given(sym=symmetric_layouts(), seed=st.integers(0, 9999))
def test_reduced_representation_is_a_symmetric_projection(sym: torch.Tensor, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(2, sym.numel(), 3, generator=g, dtype=torch.float64)
    y = from_reduced(to_reduced(x, sym), sym)
    # The result is exactly symmetric, and projecting twice changes nothing.
    assert torch.allclose(reflect(y, sym), y, atol=1e-12)
    assert torch.allclose(from_reduced(to_reduced(y, sym), sym), y, atol=1e-12)
    self_ids = (sym == torch.arange(sym.numel())).nonzero()[:, 0]
    assert torch.all(y[:, self_ids, 0].abs() < 1e-12)


@SETTINGS
@given(seed=st.integers(0, 9999), k=st.integers(1, 6), n=st.integers(8, 30))
def test_linear_model_project_inverts_decode(seed: int, k: int, n: int) -> None:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(n * 3, k, generator=g, dtype=torch.float64))
    model = LinearModel(
        torch.randn(n, 3, generator=g, dtype=torch.float64),
        q.T.reshape(k, n, 3),
        torch.rand(k, generator=g, dtype=torch.float64) + 0.5,
        dtype=torch.float64,
    )
    coeffs = torch.randn(3, k, generator=g, dtype=torch.float64)
    assert torch.allclose(model.project(model(coeffs)), coeffs, atol=1e-9)
