"""Device and dtype agnosticism of the core operations (kornia BaseTester pattern).

Each test runs once per ``device`` (CPU, and CUDA when present) and ``dtype`` (float32,
float64), the fixtures of ``tests/conftest.py``. It builds its inputs from one float64 CPU
reference, moves them to the device and dtype, and checks that the outputs (a) live on the
inputs' device in the inputs' floating dtype and (b) agree with the float64 CPU reference
computed independently, within a tolerance set by the dtype.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch
import trimesh

from torchcranio import LinearModel
from torchcranio.camera import (
    PinholeCamera,
    ScaledOrthographicCamera,
    axis_angle_to_matrix,
    scaled_orthographic_projection,
)
from torchcranio.fitting import fit_landmarks_2d
from torchcranio.models.profile import ProfileModel
from torchcranio.models.symmetry_factored import SymmetryFactoredModel
from torchcranio.registration.lb_projection import lb_projection
from torchcranio.symmetry.topology import SymmetricTopology

_spec = importlib.util.spec_from_file_location(
    "symmetry_faces", Path(__file__).resolve().parent / "symmetry" / "faces.py"
)
faces = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("symmetry_faces", faces)
_spec.loader.exec_module(faces)

F64 = torch.float64


def _tol(dtype: torch.dtype) -> float:
    """Relative tolerance against the float64 reference."""
    return 1e-4 if dtype == torch.float32 else 1e-10


def _same_place(t: torch.Tensor, device: torch.device, dtype: torch.dtype | None) -> None:
    assert t.device.type == device.type, f"{t.device} != {device}"
    if dtype is not None:
        assert t.dtype == dtype, f"{t.dtype} != {dtype}"


def _close(got: torch.Tensor, ref: torch.Tensor, rtol: float) -> None:
    """``|got - ref| ≤ rtol · max|ref|``, compared on the CPU in float64."""
    g, r = got.detach().cpu().double(), ref.detach().cpu().double()
    scale = float(r.abs().max()) or 1.0
    err = float((g - r).abs().max()) / scale
    assert err <= rtol, f"relative error {err:.3g} > {rtol:g}"


def _model_tensors(n: int = 60, k: int = 6, d: int = 3, seed: int = 0):
    """(mean (N, D), components (K, N, D) orthonormal, stddev (K,)) in float64 on the CPU."""
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(n, d, generator=g, dtype=F64) * 50.0
    q, _ = torch.linalg.qr(torch.randn(n * d, k, generator=g, dtype=F64))
    sd = 3.0 * math.sqrt(n) / torch.arange(1, k + 1, dtype=F64)
    return mean, q.T.reshape(k, n, d), sd


def _model(device: torch.device, dtype: torch.dtype) -> LinearModel:
    mean, comps, sd = _model_tensors()
    return LinearModel(mean.to(device), comps.to(device), sd.to(device), dtype=dtype)


def test_fixtures_cover_both_dtypes(device, dtype):
    assert dtype in (torch.float32, torch.float64)
    assert device.type in ("cpu", "cuda")


def test_decode(device, dtype):
    model = _model(device, dtype)
    assert model.device.type == device.type and model.dtype == dtype
    c = torch.randn(4, model.n_components, dtype=F64)
    out = model(c.to(device, dtype))
    _same_place(out, device, dtype)
    mean, comps, sd = _model_tensors()
    ref = mean + torch.einsum("bk,knd->bnd", c * sd, comps)
    _close(out, ref, _tol(dtype))


def test_model_project_recovers_coefficients(device, dtype):
    model = _model(device, dtype)
    c = torch.randn(3, model.n_components, dtype=F64)
    mean, comps, sd = _model_tensors()
    pts = mean + torch.einsum("bk,knd->bnd", c * sd, comps)
    got = model.project(pts.to(device, dtype))
    _same_place(got, device, dtype)
    _close(got, c, 10 * _tol(dtype))
    ids = torch.arange(0, model.n_vertices, 2)
    part = model.project(pts[:, ids].to(device, dtype), vertex_ids=ids.to(device))
    _same_place(part, device, dtype)
    _close(part, c, 10 * _tol(dtype))


def test_camera_projection(device, dtype):
    g = torch.Generator().manual_seed(3)
    pts = torch.randn(2, 10, 3, generator=g, dtype=F64) * 40
    aa = torch.randn(2, 3, generator=g, dtype=F64) * 0.5
    s = torch.tensor([1.5, 2.5], dtype=F64)
    t = torch.randn(2, 2, generator=g, dtype=F64) * 100
    out = scaled_orthographic_projection(
        pts.to(device, dtype), aa.to(device, dtype), s.to(device, dtype), t.to(device, dtype)
    )
    _same_place(out, device, dtype)
    R = axis_angle_to_matrix(aa)
    ref = s[:, None, None] * (pts @ R.transpose(1, 2))[..., :2] + t[:, None]
    _close(out, ref, _tol(dtype))
    # Python-number camera parameters follow the points' device and dtype too.
    one = scaled_orthographic_projection(pts[0].to(device, dtype), aa[0].to(device), 2.0, [1, 2])
    _same_place(one, device, dtype)
    # The camera layers put their parameters where their initial values are.
    cam = ScaledOrthographicCamera(aa.to(device), s.to(device), t.to(device), dtype=dtype)
    for prm in cam.parameters():
        _same_place(prm, device, dtype)
    _close(cam(pts.to(device, dtype)), ref, _tol(dtype))
    pin = PinholeCamera(translation=torch.tensor([0.0, 0.0, 500.0], device=device), dtype=dtype)
    for prm in pin.parameters():
        _same_place(prm, device, dtype)
    _same_place(pin(pts[0].to(device, dtype)), device, dtype)


def test_lb_projection_onto_shifted_copy(device, dtype):
    m = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    v = torch.tensor(m.vertices, dtype=F64)
    f = torch.tensor(m.faces, dtype=torch.int64)
    shift = torch.tensor([0.3, -0.2, 0.1], dtype=F64)
    res = lb_projection(v.to(device, dtype), f.to(device), (v + shift).to(device, dtype))
    _same_place(res.vertices, device, dtype)
    _same_place(res.constrained, device, torch.bool)
    assert bool(res.constrained.all())
    # A rigid shift has zero Laplacian change: the projection is the shifted copy exactly.
    _close(res.vertices, v + shift, _tol(dtype))


def test_fit_landmarks_2d(device, dtype):
    model = _model(device, dtype)
    mean, comps, sd = _model_tensors()
    g = torch.Generator().manual_seed(5)
    ids = torch.arange(0, model.n_vertices, 3)
    c = torch.randn(2, model.n_components, generator=g, dtype=F64)
    aa = (torch.rand(2, 3, generator=g, dtype=F64) * 2 - 1) * 0.5
    s = torch.tensor([1.2, 2.0], dtype=F64)
    t = torch.tensor([[300.0, 250.0], [320.0, 240.0]], dtype=F64)
    X = (mean + torch.einsum("bk,knd->bnd", c * sd, comps))[:, ids]
    x = s[:, None, None] * (X @ axis_angle_to_matrix(aa).transpose(1, 2))[..., :2] + t[:, None]
    fit = fit_landmarks_2d(model, x.to(device, dtype), ids.to(device), prior=0.0, max_iter=10)
    for field in (fit.coeffs, fit.R, fit.s, fit.t, fit.reprojection_error, fit.points):
        _same_place(field, device, dtype)
    _same_place(fit.converged, device, torch.bool)
    # Noise-free landmarks with more equations than unknowns: the generating parameters.
    _close(fit.points, x, 1e-3 if dtype == torch.float32 else 1e-8)
    _close(fit.coeffs, c, 1e-2 if dtype == torch.float32 else 1e-6)
    _close(fit.s, s, 1e-3 if dtype == torch.float32 else 1e-8)


def test_profile_model(device, dtype):
    mean, comps, sd = _model_tensors(n=40, k=4, d=2, seed=1)
    m = ProfileModel(mean.to(device), comps.to(device), sd.to(device), view="top", dtype=dtype)
    assert m.device.type == device.type and m.dtype == dtype
    c = torch.randn(3, 4, dtype=F64)
    out = m(c.to(device, dtype))
    _same_place(out, device, dtype)
    ref = mean + torch.einsum("bk,knd->bnd", c * sd, comps)
    _close(out, ref, _tol(dtype))
    # GPA alignment undoes a similarity applied to a model profile.
    th = torch.tensor(0.3, dtype=F64)
    rot = torch.stack([torch.stack([th.cos(), -th.sin()]), torch.stack([th.sin(), th.cos()])])
    moved = 1.7 * ref[0] @ rot.T + torch.tensor([5.0, -3.0], dtype=F64)
    aligned = m.align_profile(moved.to(device, dtype))
    _same_place(aligned, device, dtype)
    ref_aligned = m.to("cpu", F64).align_profile(moved)
    _close(aligned, ref_aligned, 10 * _tol(dtype))


@pytest.fixture(scope="module")
def sym_reference() -> SymmetryFactoredModel:
    from torchcranio.building.symmetry_factored import build_symmetry_factored_model

    pop = faces.make_faces(24, n=9, seed=0)
    return build_symmetry_factored_model(pop.vertices, pop.sym, pop.triangles)


def test_symmetry_factored_model(sym_reference, device, dtype):
    ref = sym_reference
    names = ("mean_sym", "components_sym", "stddev_sym", "components_asym", "stddev_asym")
    model = SymmetryFactoredModel(
        *(getattr(ref, n).detach().to(device) for n in names),
        # The topology fixes which member of each pair is the "left" of the reduced vector.
        SymmetricTopology(*(t.to(device) for t in (ref.sym, ref.left, ref.self_, ref.right))),
        triangles=ref.triangles.to(device),
        dtype=dtype,
    )
    assert model.dtype == dtype and model._t_index.device.type == device.type
    g = torch.Generator().manual_seed(2)
    bs = torch.randn(3, ref.n_symmetric, generator=g, dtype=F64)
    ba = torch.randn(3, ref.n_asymmetric, generator=g, dtype=F64)
    out = model(bs.to(device, dtype), ba.to(device, dtype))
    _same_place(out, device, dtype)
    with torch.no_grad():
        expected = ref(bs.to(ref.dtype), ba.to(ref.dtype))
    _close(out, expected, _tol(dtype))
    got_s, got_a = model.project(out)
    _same_place(got_s, device, dtype)
    _same_place(got_a, device, dtype)
    _close(got_s, bs, 1e-2 if dtype == torch.float32 else 1e-6)
    _close(got_a, ba, 1e-2 if dtype == torch.float32 else 1e-6)


def test_onnx_parity(device, dtype, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from torchcranio.export import OnnxModel, to_onnx

    model = _model(device, dtype)
    path = to_onnx(model, tmp_path / "model.onnx")
    runner = OnnxModel(path)
    c = torch.randn(5, model.n_components, dtype=F64).to(device, dtype)
    got = runner(c)
    _same_place(got, device, dtype)
    with torch.no_grad():
        _close(got, model(c), 1e-5 if dtype == torch.float32 else 1e-12)
