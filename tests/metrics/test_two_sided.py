"""Two-sided surface error against trimesh's closest points and a brute-force boundary test."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchcranio.errors import ShapeError
from torchcranio.metrics import scan_to_surface_error, two_sided_error

trimesh = pytest.importorskip("trimesh")


def _patch(n: int = 9):
    """A bumpy open square patch (boundary all round), (V, 3) and (F, 3)."""
    u, v = np.meshgrid(np.linspace(-20, 20, n), np.linspace(-20, 20, n), indexing="ij")
    z = 3.0 * np.sin(u / 7.0) * np.cos(v / 9.0)
    pts = np.stack([u, v, z], -1).reshape(-1, 3)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    tri = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return pts, tri


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=-1)


def test_scan_to_surface_matches_trimesh_and_brute_force_boundary():
    v, f = _patch()
    rng = np.random.default_rng(3)
    # Points over the patch and well beyond its rim, on both sides of it.
    q = np.concatenate([rng.uniform([-30, -30, -6], [30, 30, 6], (400, 3)), v[:5] + [0, 0, 2.0]])
    err = scan_to_surface_error(torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f))
    mesh = trimesh.Trimesh(v, f, process=False)
    closest, dist, tri_id = trimesh.proximity.closest_point(mesh, q)
    np.testing.assert_allclose(err.distance.numpy(), dist, atol=1e-9)
    # Brute force: the closest point is on the boundary when it lies on a boundary edge.
    edges = mesh.edges_sorted
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    bnd = uniq[count == 1]
    d_b = np.stack([_segment_distance(closest, v[a], v[b]) for a, b in bnd], 1).min(1)
    expect = d_b > 1e-7
    assert 50 < (~expect).sum() < 400  # both kinds are present
    np.testing.assert_array_equal(err.counted.numpy(), expect)
    # Counted points are the ones over the patch: no farther than the bumps from it.
    assert float(err.distance[err.counted].max()) <= 6.0 + 3.0


def test_observed_mask_and_regions():
    v, f = _patch()
    rng = np.random.default_rng(4)
    q = np.concatenate([v + rng.normal(0, 0.3, v.shape), rng.uniform(-18, 18, (300, 3))])
    observed = torch.from_numpy(v[:, 0] < 0)  # half of the patch
    err = scan_to_surface_error(
        torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f), observed
    )
    mesh = trimesh.Trimesh(v, f, process=False)
    closest, _, tri_id = trimesh.proximity.closest_point(mesh, q)
    on_observed = observed.numpy()[f[tri_id]].all(1)
    bary = trimesh.triangles.points_to_barycentric(v[f[tri_id]], closest)
    inside = (bary > 1e-6).all(1)  # no tie between triangles
    assert inside.sum() > 200
    np.testing.assert_array_equal(err.counted.numpy()[inside], on_observed[inside])
    assert err.counted.sum() > 100
    regions = {"left": np.flatnonzero(v[:, 0] < 0), "right": np.flatnonzero(v[:, 0] >= 0)}
    full = two_sided_error(
        torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f), torch.from_numpy(f),
        regions=regions,
    )  # fmt: skip
    # Template → scan: each vertex to the (noisy) scan surface.
    d_t2s = trimesh.proximity.closest_point(trimesh.Trimesh(q[: len(v)], f, process=False), v)[1]
    s2t = err.distance.numpy()
    mask = scan_to_surface_error(
        torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f)
    ).counted.numpy()
    assert full["scan_to_template"]["p95"] == pytest.approx(np.quantile(s2t[mask], 0.95))
    assert full["scan_to_template"]["mean"] == pytest.approx(s2t[mask].mean())
    # The scan triangles are the first len(v) points with the template's triangles; the
    # random points beyond them are unreferenced vertices, not on its surface.
    assert full["template_to_scan"]["mean"] == pytest.approx(d_t2s.mean(), abs=1e-9)
    assert set(full["regions"]) == {"left", "right"}
    total = sum(r["scan_to_template"]["count"] for r in full["regions"].values())
    assert total == full["scan_to_template"]["count"]
    # Distances the caller already has are used as given, not measured again.
    given = two_sided_error(
        torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f), torch.from_numpy(f),
        regions=regions, template_to_scan=torch.from_numpy(d_t2s),
    )  # fmt: skip
    assert given["scan_to_template"] == full["scan_to_template"]
    assert given["template_to_scan"]["mean"] == pytest.approx(d_t2s.mean(), rel=1e-12)
    assert given["template_to_scan"]["count"] == full["template_to_scan"]["count"]
    with pytest.raises(ShapeError, match="template_to_scan"):
        two_sided_error(torch.from_numpy(q), torch.from_numpy(v), torch.from_numpy(f),
                        template_to_scan=torch.zeros(3))  # fmt: skip


def test_bad_inputs():
    v, f = _patch(4)
    with pytest.raises(ShapeError, match="observed"):
        scan_to_surface_error(torch.zeros(3, 3), torch.from_numpy(v), torch.from_numpy(f),
                              torch.ones(3, dtype=torch.bool))  # fmt: skip
    with pytest.raises(ShapeError, match="triangles"):
        scan_to_surface_error(torch.zeros(3, 3), torch.from_numpy(v), torch.zeros(0, 3).long())
