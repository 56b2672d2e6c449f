"""Batched CPD (B padded pairs in one tensor program) against one call per pair."""

from __future__ import annotations

import math

import pytest
import torch

from torchcranio.registration import cpd

SIZES = [(40, 52), (57, 38), (33, 61)]  # (M, N) per pair: every pair is padded differently


def _pair(m: int, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A smooth 3D cloud and a bent, rotated, resampled copy of it, in millimetres."""
    g = torch.Generator().manual_seed(seed)
    base = torch.randn(max(m, n), 3, generator=g, dtype=torch.float64) * torch.tensor(
        [30.0, 20.0, 12.0], dtype=torch.float64
    )
    a = 0.3 + 0.1 * seed
    rot = torch.tensor(
        [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    bent = base + 3.0 * torch.sin(base / 15.0)
    target = 1.1 * bent[torch.randperm(bent.shape[0], generator=g)[:n]] @ rot.T + 5.0
    return base[:m] + 40.0, target


def _padded(pairs: list[tuple[torch.Tensor, torch.Tensor]], seed: int = 7):
    """Pad the pairs to common sizes, real rows scattered among junk rows (not a prefix)."""
    g = torch.Generator().manual_seed(seed)
    m_pad = max(y.shape[0] for y, _ in pairs) + 5
    n_pad = max(x.shape[0] for _, x in pairs) + 4
    b = len(pairs)
    src = 1e3 * torch.randn(b, m_pad, 3, generator=g, dtype=torch.float64)  # junk
    tgt = 1e3 * torch.randn(b, n_pad, 3, generator=g, dtype=torch.float64)
    smask = torch.zeros(b, m_pad, dtype=torch.bool)
    tmask = torch.zeros(b, n_pad, dtype=torch.bool)
    for i, (y, x) in enumerate(pairs):
        rows_y = torch.randperm(m_pad, generator=g)[: y.shape[0]].sort().values
        rows_x = torch.randperm(n_pad, generator=g)[: x.shape[0]].sort().values
        src[i, rows_y], smask[i, rows_y] = y, True
        tgt[i, rows_x], tmask[i, rows_x] = x, True
    return src, tgt, smask, tmask


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


PAIRS = [_pair(m, n, i) for i, (m, n) in enumerate(SIZES)]
PADDED = _padded(PAIRS)
# Points of the same extent on which to compare the recovered maps.
PROBE = torch.randn(25, 3, generator=torch.Generator().manual_seed(11), dtype=torch.float64) * 20


@pytest.mark.parametrize("method", ["rigid", "similarity", "affine"])
def test_linear_variants_batched_equal_per_pair(method: str) -> None:
    src, tgt, smask, tmask = PADDED
    fn = {"rigid": cpd.rigid, "similarity": cpd.rigid, "affine": cpd.affine}[method]
    kw = {"scale": False} if method == "rigid" else {}
    kw = {**kw, "tol": 1e-5, "max_iter": 60}
    batched = fn(src, tgt, source_mask=smask, target_mask=tmask, **kw)
    for i, (y, x) in enumerate(PAIRS):
        alone = fn(y, x, **kw)
        assert int(batched.iterations[i]) == int(alone.iterations)
        assert bool(batched.converged[i]) == bool(alone.converged)
        assert _max_diff(batched.points[i][smask[i]], alone.points) < 1e-10
        assert _max_diff(batched.transform(PROBE)[i], alone.transform(PROBE)) < 1e-10
        assert abs(float(batched.sigma2[i] - alone.sigma2)) < 1e-10
    # The pairs finish at different iterations: finished pairs were held while others ran.
    assert len(set(batched.iterations.tolist())) > 1


@pytest.mark.parametrize(
    "options",
    [
        {"solver": "direct"},
        {"solver": "cg", "cg_tol": 1e-8},
        {"low_rank": 12, "low_rank_method": "lanczos"},
        {"low_rank": 12, "low_rank_method": "eigh"},
        {"low_rank": 12, "low_rank_method": "nystrom"},
    ],
    ids=["direct", "cg", "lanczos", "eigh", "nystrom"],
)
def test_nonrigid_batched_equal_per_pair(options: dict) -> None:
    src, tgt, smask, tmask = PADDED
    kw = {"max_iter": 40, "tol": 1e-5, "beta": 1.5, **options}
    batched = cpd.nonrigid(src, tgt, source_mask=smask, target_mask=tmask, **kw)
    for i, (y, x) in enumerate(PAIRS):
        alone = cpd.nonrigid(y, x, **kw)
        assert int(batched.iterations[i]) == int(alone.iterations)
        assert _max_diff(batched.points[i][smask[i]], alone.points) < 1e-10
        # The probe lies away from the data, where the kernel sum is an extrapolation of
        # magnitude ~100 mm: compare it relative to that size (CG rounds differently per batch).
        probe = alone.transform(PROBE)
        scale = max(1.0, float(probe.abs().max()))
        assert _max_diff(batched.transform(PROBE)[i], probe) < 1e-10 * scale
        assert abs(float(batched.sigma2[i] - alone.sigma2)) < 1e-10
        if "low_rank" not in options:
            # Full kernel: one coefficient per source row, zero on the padding.
            assert _max_diff(batched.W[i][smask[i]], alone.W) < 1e-10 * float(alone.W.abs().max())
            assert float(batched.W[i][~smask[i]].abs().max()) == 0.0
    assert len(set(batched.iterations.tolist())) > 1


def test_eigh_and_lanczos_give_the_same_registration() -> None:
    src, tgt, smask, tmask = PADDED
    kw = {"source_mask": smask, "target_mask": tmask, "max_iter": 30, "low_rank": 12}
    a = cpd.nonrigid(src, tgt, low_rank_method="eigh", **kw)
    b = cpd.nonrigid(src, tgt, low_rank_method="lanczos", **kw)
    assert torch.equal(a.iterations, b.iterations)
    assert _max_diff(a.transform(PROBE), b.transform(PROBE)) < 1e-8


def test_padding_values_do_not_matter() -> None:
    src, tgt, smask, tmask = PADDED
    other_src = torch.where(smask[:, :, None], src, -src)
    other_tgt = torch.where(tmask[:, :, None], tgt, 7.0)
    a = cpd.nonrigid(src, tgt, source_mask=smask, target_mask=tmask, max_iter=15)
    b = cpd.nonrigid(other_src, other_tgt, source_mask=smask, target_mask=tmask, max_iter=15)
    assert _max_diff(a.transform(PROBE), b.transform(PROBE)) < 1e-10
    assert torch.equal(a.iterations, b.iterations)


DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("method", ["rigid", "affine", "nonrigid", "nonrigid_eigh"])
def test_device_and_dtype_follow_the_inputs(method: str, dtype: torch.dtype, device: str) -> None:
    src, tgt, smask, tmask = PADDED
    src, tgt = src.to(device, dtype), tgt.to(device, dtype)
    smask, tmask = smask.to(device), tmask.to(device)
    fn = {
        "rigid": cpd.rigid,
        "affine": cpd.affine,
        "nonrigid": cpd.nonrigid,
        "nonrigid_eigh": lambda *a, **k: cpd.nonrigid(*a, low_rank=12, low_rank_method="eigh", **k),
    }[method]
    # Few iterations: σ² stays above float32's floor, so both precisions solve the same problem.
    res = fn(src, tgt, source_mask=smask, target_mask=tmask, max_iter=8, tol=0.0)
    for name, value in vars(res).items():
        assert value.device.type == device, name
        if value.is_floating_point():
            assert value.dtype == dtype, name
    # Same answer as the float64 CPU run, to float32 precision (the data are ~50 mm).
    ref = fn(*PADDED[:2], source_mask=PADDED[2], target_mask=PADDED[3], max_iter=8, tol=0.0)
    tol = 1e-9 if dtype == torch.float64 else 1e-2
    real = PADDED[2]
    assert _max_diff(res.points.double().cpu()[real], ref.points[real]) < tol
