"""The symmetry-factored model (thesis §5.4.5, §5.5): decoding, equivalence, IO, completion."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import torchcranio
from torchcranio.building.build import build_model
from torchcranio.building.symmetry_factored import build_symmetry_factored_model
from torchcranio.errors import ShapeError
from torchcranio.geometry.procrustes import procrustes_align
from torchcranio.models.symmetry_factored import SymmetryFactoredModel
from torchcranio.symmetry.topology import reflect, symmetric_topology

_spec = importlib.util.spec_from_file_location(
    "symmetry_faces", Path(__file__).resolve().parents[1] / "symmetry" / "faces.py"
)
faces = importlib.util.module_from_spec(_spec)
sys.modules["symmetry_faces"] = faces
_spec.loader.exec_module(faces)


@pytest.fixture(scope="module")
def population():
    return faces.make_faces(60, seed=0)


@pytest.fixture(scope="module")
def model(population):
    return build_symmetry_factored_model(population.vertices, population.sym, population.triangles)


def _principal_angles(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    qa = torch.linalg.qr(a.reshape(a.shape[0], -1).T)[0]
    qb = torch.linalg.qr(b.reshape(b.shape[0], -1).T)[0]
    return torch.rad2deg(torch.acos(torch.linalg.svdvals(qa.T @ qb).clamp(max=1.0)))


def test_symmetric_part_decodes_to_exactly_symmetric_meshes(model):
    b = torch.randn(4, model.n_symmetric, dtype=model.dtype) * 3
    heads = model.symmetric(b)
    assert heads.shape == (4, model.n_vertices, 3)
    torch.testing.assert_close(reflect(heads, model.sym), heads, atol=0, rtol=0)
    # T P_sym is orthonormal in R^{3N}: the symmetric PCA used the full-mesh metric.
    full = model.expand(model.components_sym).reshape(model.n_symmetric, -1)
    eye = torch.eye(model.n_symmetric, dtype=model.dtype)
    torch.testing.assert_close(full @ full.T, eye, atol=1e-10, rtol=0)


def test_leading_asymmetric_modes_span_the_generating_directions(population, model):
    # The rigid motions that move a symmetry plane (x shift, rotations about y and z) are
    # removed by plane alignment, so compare with what is left of the generating directions.
    p = population.mean
    zero, one = torch.zeros_like(p[:, 0]), torch.ones_like(p[:, 0])
    rigid = torch.stack(
        [
            torch.stack([one, zero, zero], 1),
            torch.stack([p[:, 2], zero, -p[:, 0]], 1),
            torch.stack([-p[:, 1], p[:, 0], zero], 1),
        ]
    ).reshape(3, -1)
    q = torch.linalg.qr(rigid.T)[0]
    g = population.asym_dirs.reshape(3, -1)
    g = g - (g @ q) @ q.T
    angles = _principal_angles(model.components_asym[:3], g)
    assert float(angles.max()) < 5.0, angles
    # Generating SDs 8, 5, 3 mm; the leading asymmetric SDs recover them (sampling error).
    np.testing.assert_allclose(model.stddev_asym[:3].numpy(), [8.0, 5.0, 3.0], rtol=0.25)
    # And the symmetric modes span the symmetric generating directions, less what SA-GPA
    # removes (translations in y, z and the rotation about x).
    rigid_sym = torch.stack(
        [
            torch.stack([zero, one, zero], 1),
            torch.stack([zero, zero, one], 1),
            torch.stack([zero, -p[:, 2], p[:, 1]], 1),
        ]
    ).reshape(3, -1)
    q = torch.linalg.qr(rigid_sym.T)[0]
    gs = population.sym_dirs.reshape(5, -1)
    gs = gs - (gs @ q) @ q.T
    angles_sym = _principal_angles(model.expand(model.components_sym[:5]), gs)
    assert float(angles_sym.max()) < 5.0, angles_sym


def test_as_linear_is_the_same_model(model):
    b_sym = torch.randn(3, model.n_symmetric, dtype=model.dtype)
    b_asym = torch.randn(3, model.n_asymmetric, dtype=model.dtype)
    lin = model.as_linear()
    torch.testing.assert_close(lin(torch.cat([b_sym, b_asym], 1)), model(b_sym, b_asym))
    torch.testing.assert_close(lin.mean, model.mean)


def test_project_recovers_coefficients_and_unbatched_works(model):
    b_sym = torch.randn(2, model.n_symmetric, dtype=model.dtype)
    b_asym = torch.randn(2, model.n_asymmetric, dtype=model.dtype)
    ps, pa = model.project(model(b_sym, b_asym))
    torch.testing.assert_close(ps, b_sym, atol=1e-8, rtol=0)
    torch.testing.assert_close(pa, b_asym, atol=1e-8, rtol=0)
    one = model(b_sym[0], b_asym[0])
    assert one.shape == (model.n_vertices, 3)
    with pytest.raises(ShapeError, match="b_sym"):
        model.symmetric(torch.zeros(2, model.n_symmetric + 1))


def test_trainable_like_a_linear_model(model):
    m = SymmetryFactoredModel.from_native(*model.to_native())
    m.requires_grad_(True)
    out = m(
        torch.ones(1, m.n_symmetric, dtype=m.dtype), torch.ones(1, m.n_asymmetric, dtype=m.dtype)
    )
    out.square().sum().backward()
    assert m.mean_sym.grad is not None and m.components_asym.grad is not None
    assert float(m.stddev_sym.grad.abs().sum()) > 0


def test_native_save_and_load_round_trip(model, tmp_path):
    path = tmp_path / "factored.safetensors"
    torchcranio.save(model, path)
    loaded = torchcranio.load(path)
    assert isinstance(loaded, SymmetryFactoredModel)
    b_sym = torch.randn(2, model.n_symmetric, dtype=model.dtype)
    b_asym = torch.randn(2, model.n_asymmetric, dtype=model.dtype)
    torch.testing.assert_close(loaded(b_sym, b_asym), model(b_sym, b_asym), atol=0, rtol=0)
    assert loaded.metadata["asymmetric_variance"] == model.metadata["asymmetric_variance"]
    torch.testing.assert_close(loaded.left, model.left)


def test_onnx_export_with_two_inputs(model, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    m = SymmetryFactoredModel.from_native(*model.to_native()).to(torch.float32)
    path = tmp_path / "factored.onnx"
    try:
        from torchcranio.export import to_onnx
    except ImportError:
        to_onnx = None
    b_sym = torch.randn(3, m.n_symmetric)
    b_asym = torch.randn(3, m.n_asymmetric)
    if to_onnx is not None:
        to_onnx(m, path)
    else:  # the exporter module is not there yet: export directly
        torch.onnx.export(
            m,
            (b_sym, b_asym),
            str(path),
            input_names=["b_sym", "b_asym"],
            output_names=["vertices"],
            dynamic_axes={"b_sym": {0: "batch"}, "b_asym": {0: "batch"}, "vertices": {0: "batch"}},
            dynamo=False,
        )
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    names = [i.name for i in sess.get_inputs()]
    assert len(names) == 2
    out = sess.run(None, dict(zip(names, (b_sym.numpy(), b_asym.numpy()))))[0]
    ref = m(b_sym, b_asym).detach().numpy()
    assert np.abs(out - ref).max() <= 1e-5 * max(1.0, np.abs(ref).max())


def _complete_aligned(subject, half, reconstruct, start, iterations=4):
    """Alternate a rigid fit of the observed half with the completion (the pose is unknown).

    Returns (completion, the whole subject in the completion's frame).
    """
    from torchcranio.geometry.procrustes import procrustes

    current = start
    for _ in range(iterations):
        r, _, t = procrustes(subject[half], current[half], scale=False)
        whole = subject @ r.T + t
        current = reconstruct(whole[half])
    return current, whole


def test_half_head_completion_from_one_side():
    """Thesis §5.5.5 / Fig. 5.18.

    Train on half the population, complete the other half from its x > 0 side and midline; compared
    with mirroring the half (the usual completion) and with a plain PCA model's reconstruct_partial
    at the same total number of components.
    """
    pop = faces.make_faces(80, seed=3, noise=0.1)
    train, test = pop.vertices[:40], pop.vertices[40:]
    k = 10
    fm = build_symmetry_factored_model(train, pop.sym, pop.triangles, k // 2, k // 2)
    pm = build_model(train, n_components=k)
    topo = symmetric_topology(pop.sym, pop.mean)
    half = torch.cat([topo.left, topo.self_])
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=pop.vertices.dtype)

    def mirror(observed):
        out = fm.mean.clone()
        out[half] = observed
        out[topo.right] = observed[: topo.n_pairs] * flip
        out[topo.self_, 0] = 0.0
        return out

    errors = {"factored": [], "pca": [], "mirror": []}
    for subject in test:
        for name, fn, start in (
            ("factored", lambda o: fm.complete(o, half), fm.mean),
            ("pca", lambda o: pm.reconstruct_partial(o, half), pm.mean),
            ("mirror", mirror, fm.mean),
        ):
            rec, whole = _complete_aligned(subject, half, fn, start)
            errors[name].append(float((rec - whole).norm(dim=-1).mean()))
    e = {name: float(np.mean(v)) for name, v in errors.items()}
    # Measured (seed 3): factored 1.02 mm, PCA 0.93 mm, mirroring 2.01 mm.
    assert e["factored"] < 0.6 * e["mirror"], e
    assert e["factored"] < 1.35 * e["pca"], e


def test_asymmetry_magnitudes(population, model):
    subj = population.vertices[0]
    from torchcranio.symmetry.plane import align_symmetry_plane

    aligned = procrustes_align(align_symmetry_plane(subj, model.sym)[0], model.mean, scale=False)
    mag = model.asymmetry(aligned)
    assert mag.shape == (model.n_vertices,)
    regions = model.region_asymmetry(
        aligned, {"nose": population.nose, "all": torch.arange(model.n_vertices)}
    )
    # The generating asymmetry concentrates on the nose (the sideways shift mode).
    assert float(regions["nose"]) > float(regions["all"])
    # A symmetric head has (numerically) no asymmetry.
    sym_head = model.symmetric(torch.zeros(model.n_symmetric, dtype=model.dtype))
    assert float(model.asymmetry(sym_head).max()) < 1e-8


def test_render_asymmetry_colour_map(population, model, tmp_path):
    pytest.importorskip("torchcranio.rendering")
    head = model(
        torch.zeros(model.n_symmetric, dtype=model.dtype),
        torch.eye(model.n_asymmetric, dtype=model.dtype)[0] * 3,
    )
    img = model.render_asymmetry(head, path=tmp_path / "asym.png", size=96)
    assert img.shape == (96, 96, 3) and img.dtype == np.uint8
    assert (tmp_path / "asym.png").exists()
    # The colour map varies over the face: more than the background and one shade.
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 10


def test_surrey_face_model_variance_split(shared_dir):
    path = shared_dir / "data" / "sfm" / "sfm_shape_3448.npz"
    if not path.exists():
        pytest.skip("the Surrey Face Model is not present")
    sfm = np.load(path)
    n = 845
    mean = torch.tensor(sfm["mean"][:n], dtype=torch.float64)
    comps = torch.tensor(sfm["components"][:, :n], dtype=torch.float64)
    sd = torch.tensor(np.sqrt(sfm["eigenvalues"]), dtype=torch.float64)
    sym = torch.tensor(sfm["reference_symmetry"])
    g = torch.Generator().manual_seed(0)
    coeffs = torch.randn(100, comps.shape[0], generator=g, dtype=torch.float64)
    samples = mean + torch.einsum("sk,k,knd->snd", coeffs, sd, comps)
    tri = torch.tensor(sfm["reference_triangles"])
    fm = build_symmetry_factored_model(
        samples, sym, tri, reference=torch.tensor(sfm["reference_vertices"])
    )
    meta = fm.metadata
    frac_sym = meta["symmetric_variance"] / meta["total_variance"]
    frac_asym = meta["asymmetric_variance"] / meta["total_variance"]
    # A real face: symmetric variation dominates, asymmetry is a small but non-zero part.
    assert 0.7 < frac_sym < 1.0 and 0.0 < frac_asym < 0.3, (frac_sym, frac_asym)
    assert abs(frac_sym + frac_asym - 1.0) < 0.1
    heads = fm.symmetric(torch.randn(2, fm.n_symmetric, dtype=fm.dtype))
    torch.testing.assert_close(reflect(heads, fm.sym), heads, atol=0, rtol=0)
