"""Partial scans: which template vertices a scan supports, and where the others go.

A face scan holds no cranium, ears or neck. Registration that pulls every template vertex onto
the scan folds the whole head onto the face (a 190 mm head comes out 50-100 mm long) while the
nearest-point error stays at a millimetre. Here the template is split in two:

- **supported** vertices (:func:`support_mask`) lie near the scan, face the same way as the
  scan's surface there, and have a closest scan point inside the scan (not on its rim): the scan
  holds data for them, and only they are fitted to it;
- the **unsupported** ones follow the supported part: either the smoothest continuation of its
  deformation (:func:`continue_deformation`, ``fill="template"``: minimise ‖L d‖² over the
  displacement d with the supported displacements fixed, L the cotangent Laplacian, thesis
  §2.6.4, §4.3.1), or the conditional mean of a shape model given the supported part
  (:func:`model_fill`, ``fill="model"``, thesis §4.4.2).

A vertex over a hole is unsupported in the same way, so holes are filled by the same rules.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from torchcranio._checks import as_tensor, check_indices
from torchcranio.errors import DegenerateInputError, ParameterError, ShapeError

__all__ = [
    "FILLS",
    "support_mask",
    "unsupported_area",
    "region_mask",
    "symmetric_closure",
    "continue_deformation",
    "model_fill",
]

FILLS = ("template", "model", None)

# Default support tests, measured on the synthetic face-only and full-head scans: a vertex
# within this fraction of the template's RMS radius of the scan (about 10 mm on an adult head
# after the landmark similarity, 5 mm after the coarse stage) and whose normal is within 60° of
# the scan's there.
_COARSE_DISTANCE = 0.10
# A scan with triangles tells where it ends (its rim), which decides what a face scan lacks;
# distance then only rules out gross mismatches. After a similarity from face landmarks the
# cranium of a full-head scan lies up to ~25 mm from the template's (a head 10-20 % larger or
# smaller than the template's face predicts): a 10 mm bound left up to 60 % of the template,
# most of the cranium, unsupported and to the fill, which slides there.
_COARSE_DISTANCE_MESH = 0.35
_FINE_DISTANCE = 0.06
_MIN_COS = 0.5
# After the coarse stage the folds of lips and nostrils may face away by more than 60° while the
# scan holds them: there only a normal turned by more than 90° (the other side of a thin part)
# and a match that is not mutual within a few template edges rule a vertex out.
_FINE_MIN_COS = 0.0
_MUTUAL_EDGES = 3.0
# unsupported_area: template surface farther than this fraction of the template's RMS radius
# (about 18 mm on an adult head) from every supported vertex. A whole head's gaps (the neck's
# cut rim, ear folds, scanner holes) lie within it of the supported surface; a face or half-head
# scan leaves the cranium or a side of the head beyond it. At a tenth of the radius (10 mm) the
# largest hole gave 0.26 of the surface and the smallest half-head 0.35 (1.3 times as much); at
# a fifth 0.17 and 0.29 (1.7 times; benchmarks/whole_scan_rule.py, seeds 5000-5009).
_FAR_DISTANCE = 0.20
# Gauss-Newton steps of the joint rigid pose and model coefficients in fill="model".
_MODEL_FILL_ROUNDS = 10
# Observation-noise variance (mm²) of fill="model": the registered supported vertices are off
# by 1-3 mm, mostly by sliding along the surface. At 1 mm² the conditional mean fitted those
# errors with the cranium's modes (face-only scans, fresh subjects: head height off by a median
# 5.6 %, against 4.6 % at 10 mm²; benchmarks/partial_scans.py).
_MODEL_FILL_NOISE = 10.0


def _rms_radius(v: torch.Tensor) -> float:
    return float((v - v.mean(0)).square().sum(-1).mean().sqrt())


def support_mask(
    vertices: torch.Tensor,
    triangles: torch.Tensor,
    scan_points: torch.Tensor,
    scan_triangles: torch.Tensor | None = None,
    max_distance: float | None = None,
    min_cos: float | None = None,
    stage: str = "coarse",
) -> torch.Tensor:
    """Template vertices that the scan supports.

    A vertex is supported when (i) its closest point on the scan's surface (or its nearest scan
    point, for a point cloud) is closer than ``max_distance``; (ii) for a scan with triangles,
    that closest point is not on the scan's boundary (a vertex beyond the scan's rim sees the rim
    as its closest point); (iii) its normal and the scan's normal there are within
    ``acos(min_cos)``. After the coarse stage (``stage="fine"``) the match must also be mutual:
    the template vertex nearest to that closest point lies within three template edge lengths.

    Args:
        vertices: (V, 3) float tensor, millimetres, the template in the scan's frame.
        triangles: (F, 3) int64 template triangles.
        scan_points: (N, 3) float tensor, millimetres.
        scan_triangles: optional (F', 3) int64 scan triangles.
        max_distance: millimetres; default a fraction of the template's RMS radius (for
            ``stage="coarse"`` 35 % with ``scan_triangles``, whose rim test decides what a
            partial scan lacks, 10 % for a point cloud; 6 % for ``stage="fine"``).
        min_cos: cosine of the largest angle between the two normals (default 0.5 for
            ``stage="coarse"``, 0 for ``stage="fine"``).
        stage: "coarse" (after the similarity alignment) or "fine" (after the coarse stage).

    Returns:
        (V,) bool.
    """
    from torchcranio.geometry import nearest_neighbours, point_to_surface, vertex_normals
    from torchcranio.metrics.two_sided import boundary_edges, boundary_vertices

    if stage not in ("coarse", "fine"):
        raise ParameterError(f"stage: expected 'coarse' or 'fine', got {stage!r}")
    v = vertices.double()
    x = scan_points.double()
    has_triangles = scan_triangles is not None and bool(scan_triangles.numel())
    if max_distance is None:
        frac = _FINE_DISTANCE
        if stage == "coarse":
            frac = _COARSE_DISTANCE_MESH if has_triangles else _COARSE_DISTANCE
        max_distance = frac * _rms_radius(v)
    if min_cos is None:
        min_cos = _MIN_COS if stage == "coarse" else _FINE_MIN_COS
    n_t = vertex_normals(v, triangles)
    if has_triangles:
        ft = scan_triangles.long()
        proj = point_to_surface(v, x, ft)
        dist, point = proj.distance, proj.point
        bary, tri = proj.barycentric, proj.triangle
        on_edge = bary < 1e-9
        inside = ~(on_edge & boundary_edges(ft)[tri]).any(1)
        corner = on_edge.sum(1) >= 2
        if bool(corner.any()):
            bv = boundary_vertices(ft, x.shape[0])
            inside[corner] &= ~bv[ft[tri[corner], bary[corner].argmax(1)]]
        n_s = vertex_normals(x, ft)
        n_s = (n_s[ft[tri]] * bary.unsqueeze(-1)).sum(1)
        n_s = n_s / n_s.norm(dim=1, keepdim=True).clamp_min(1e-12)
        cos = (n_t * n_s).sum(1)
        # A scan whose triangles wind the other way has inward normals throughout.
        near = dist < max_distance
        if bool(near.any()) and float(cos[near].median()) < 0:
            cos = -cos
        ok = near & inside & (cos > min_cos)
    else:
        nn = nearest_neighbours(v, x)
        dist, point = nn.distance.reshape(-1), x[nn.index.reshape(-1)]
        ok = dist < max_distance
        # Normals of a point cloud are unknown: the direction to the point stands in, a vertex
        # whose nearest point lies sideways (beyond the cloud's rim) is left out.
        gap = point - v
        along = (gap * n_t).sum(1).abs()
        ok &= (along >= min_cos * dist) | (dist < 0.25 * max_distance)
    if stage == "fine" and bool(ok.any()):
        from torchcranio.geometry import edges

        e = edges(triangles)
        spacing = float((v[e[:, 0]] - v[e[:, 1]]).norm(dim=1).median())
        back = nearest_neighbours(point[ok], v).index.reshape(-1)
        mutual = (v[back] - v[ok]).norm(dim=1) <= _MUTUAL_EDGES * spacing + 1e-12
        ids = ok.nonzero()[:, 0]
        ok[ids[~mutual]] = False
    return ok


def unsupported_area(
    vertices: torch.Tensor,
    triangles: torch.Tensor,
    supported: torch.Tensor,
    distance: float | None = None,
) -> float:
    """Fraction of the template's surface that is unsupported and far from the supported part.

    Each vertex carries a third of the area of its triangles (the barycentric vertex area, so the
    number does not depend on the template's resolution); summed are the vertices outside
    ``supported`` whose nearest supported vertex lies farther than ``distance``. A whole scan's
    neck rim, holes and ear folds lie close to supported vertices and add little; the cranium a
    face scan lacks adds most of the head.

    Args:
        vertices: (V, 3) float tensor, millimetres, the template in the scan's frame.
        triangles: (F, 3) int64 template triangles.
        supported: (V,) bool, e.g. :func:`support_mask`.
        distance: millimetres; default 20 % of the template's RMS radius (about 18 mm on an
            adult head).

    Returns:
        A float in [0, 1]; 1 when no vertex is supported.
    """
    from torchcranio.geometry import mass_matrix, nearest_neighbours

    v = as_tensor(vertices, "vertices").double()
    f = as_tensor(triangles, "triangles").long()
    m = as_tensor(supported, "supported").bool()
    if m.shape != (v.shape[0],):
        raise ShapeError(f"supported: expected ({v.shape[0]},), got {tuple(m.shape)}")
    if distance is None:
        distance = _FAR_DISTANCE * _rms_radius(v)
    if not bool(m.any()):
        return 1.0
    area = mass_matrix(v, f, "barycentric").values()  # (V,): the coalesced diagonal
    far = torch.zeros_like(m)
    if not bool(m.all()):
        far[~m] = nearest_neighbours(v[~m], v[m]).distance.reshape(-1) > distance
    return float(area[far].sum() / area.sum().clamp_min(1e-300))


def region_mask(template: Any, template_region: Any) -> torch.Tensor:
    """(V,) bool mask of ``template_region``.

    Region names of ``template.regions`` (a str or a sequence of them) or vertex ids (a sequence /
    tensor of ints, or a (V,) bool mask).
    """
    n = template.n_vertices
    if isinstance(template_region, str):
        template_region = [template_region]
    if isinstance(template_region, (torch.Tensor, np.ndarray)) and (
        template_region.dtype in (torch.bool, np.bool_)
    ):
        m = as_tensor(template_region, "template_region").bool()
        if m.shape != (n,):
            raise ShapeError(f"template_region: a mask must be ({n},), got {tuple(m.shape)}")
        return m.clone()
    if isinstance(template_region, Sequence) and all(isinstance(r, str) for r in template_region):
        regions: Mapping[str, Any] = getattr(template, "regions", None) or {}
        missing = [r for r in template_region if r not in regions]
        if missing or not template_region:
            raise ParameterError(
                f"template_region: unknown region(s) {missing or template_region}; the template "
                f"has {sorted(regions)}"
            )
        m = torch.zeros(n, dtype=torch.bool)
        for r in template_region:
            m[as_tensor(regions[r], f"regions[{r!r}]").long()] = True
        return m
    ids = check_indices(template_region, n, "template_region")
    if ids.numel() == 0:
        raise ParameterError("template_region: expected at least one vertex id")
    m = torch.zeros(n, dtype=torch.bool)
    m[ids] = True
    return m


def symmetric_closure(mask: torch.Tensor, sym: torch.Tensor) -> torch.Tensor:
    """(V,) bool: ``mask`` or its mirror image (a subset closed under the mirror pairs)."""
    return mask | mask[sym.long()]


def _laplacian(rest: torch.Tensor, triangles: torch.Tensor) -> sp.csr_matrix:
    from torchcranio.geometry import cotangent_laplacian, to_scipy_sparse

    return to_scipy_sparse(cotangent_laplacian(rest.double(), triangles)).tocsr()


def continue_deformation(
    rest: torch.Tensor,
    moved: torch.Tensor,
    triangles: torch.Tensor,
    fixed: torch.Tensor,
) -> torch.Tensor:
    """The smoothest continuation of a deformation known on part of a mesh.

    The displacement ``d = moved − rest`` is kept on the ``fixed`` vertices; on the others it
    minimises ``‖L d‖²`` (L the cotangent Laplacian of ``rest``), a biharmonic continuation
    that reproduces an affine map away from the mesh's boundary. (Leaving the boundary rows
    out would reproduce it everywhere, but leaves a boundary strip far from the fixed part
    undetermined: on a template whose neck is not supported, the neck then folds.)

    Args:
        rest: (V, 3) float tensor, the mesh before the deformation.
        moved: (V, 3) float tensor; only its ``fixed`` rows are read.
        triangles: (F, 3) int64.
        fixed: (V,) bool, the vertices whose displacement is known.

    Returns:
        (V, 3): ``moved`` on ``fixed``, the continuation elsewhere.

    Raises:
        DegenerateInputError: no vertex is fixed.
    """
    fixed = fixed.bool()
    if not bool(fixed.any()):
        raise DegenerateInputError("continue_deformation: no vertex with a known displacement")
    out = moved.clone()
    if bool(fixed.all()):
        return out
    lap = _laplacian(rest, triangles)
    q = (lap.T @ lap).tocsr()
    f_ids = np.flatnonzero(fixed.numpy())
    u_ids = np.flatnonzero(~fixed.numpy())
    d_fixed = (moved[fixed] - rest[fixed]).double().numpy()
    q_uu = q[u_ids][:, u_ids].tocsc()
    rhs = -(q[u_ids][:, f_ids] @ d_fixed)
    # A tiny ridge keeps parts without any fixed vertex (a separate component) where they are.
    q_uu = q_uu + sp.identity(len(u_ids), format="csc") * (1e-12 * abs(q_uu).max())
    d_u = spla.splu(q_uu).solve(rhs)
    out[~fixed] = rest[~fixed] + torch.from_numpy(d_u).to(rest.dtype)
    return out


def _inner(mask: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """(V,) bool: ``mask`` without its outer ring (vertices with an edge leaving the mask)."""
    from torchcranio.geometry import edges

    e = edges(triangles)
    cut = e[mask[e[:, 0]] != mask[e[:, 1]]].reshape(-1)
    out = mask.clone()
    out[cut] = False
    return out


def _pose_and_shape(
    model: Any, part: torch.Tensor, ids: torch.Tensor, noise: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The rigid pose of a part in the model's frame and the posterior mean, fitted jointly.

    With the pose held, the posterior mean on the part is ``m + H (y - m)`` (``H`` the
    hat matrix of :meth:`reconstruct_partial`) and the MAP objective minimised over the
    coefficients is ``(y - m)ᵀ W (I - H) (y - m)`` (W the model's mass). The pose's six
    infinitesimal motions enter it linearly, so each Gauss-Newton step solves a 6 × 6 system
    whose columns are passed through ``I - H`` by one batched ``reconstruct_partial``.
    Alternating pose (Procrustes onto the reconstruction) and shape instead converges slowly:
    a pose error is half explained by the shape each round, and four rounds left a shape that
    the model spans exactly 25 mm off.

    Args:
        model: the :class:`~torchcranio.models.linear.LinearModel`.
        part: (n, 3) the supported vertices, scan frame.
        ids: (n,) their vertex ids.
        noise: observation-noise variance, mm².

    Returns:
        ``(R, t, recon)``: ``part @ R.T + t`` in the model's frame, and the (V, 3) posterior mean.
    """
    from scipy.spatial.transform import Rotation

    from torchcranio.geometry.procrustes import procrustes

    dtype = model.mean.dtype
    mean_a = model.mean.reshape(-1, 3)[ids].double()
    mass = torch.ones(len(ids), dtype=torch.float64)
    if getattr(model, "weights", None) is not None:
        mass = model.weights.reshape(-1)[ids].double()
    R, _, t = procrustes(part, mean_a, scale=False)
    R, t = R.double(), t.double()
    eye = torch.eye(3, dtype=torch.float64)
    for _ in range(_MODEL_FILL_ROUNDS):
        y = part @ R.T + t
        c = y.mean(0)
        cols = [y - mean_a]
        cols += [torch.cross(eye[k].expand_as(y), y - c, dim=1) for k in range(3)]
        cols += [eye[k].expand_as(y) for k in range(3)]
        z = torch.stack(cols)  # (7, n, 3): the residual and the six rigid motions
        hz = model.reconstruct_partial((mean_a + z).to(dtype), ids, noise=noise)
        qz = (z - (hz.double()[:, ids] - mean_a)) * mass[:, None]  # W (I - H) z
        gram = torch.einsum("inj,knj->ik", z[1:], qz[1:])
        grad = torch.einsum("inj,nj->i", z[1:], qz[0])
        step = -torch.linalg.solve(gram + 1e-12 * torch.trace(gram) * torch.eye(6), grad)
        turn = torch.from_numpy(Rotation.from_rotvec(step[:3].numpy()).as_matrix())
        R, t = turn @ R, (t - c) @ turn.T + c + step[3:]
        if float(step.abs().max()) < 1e-9:
            break
    recon = model.reconstruct_partial((part @ R.T + t).to(dtype), ids, noise=noise).double()
    return R, t, recon


def model_fill(
    vertices: torch.Tensor,
    triangles: torch.Tensor,
    observed: torch.Tensor,
    model: Any,
    noise: float = _MODEL_FILL_NOISE,
) -> torch.Tensor:
    """The unsupported vertices from a shape model's conditional mean given the supported ones.

    The supported vertices are brought into the model's frame by a rigid transformation fitted
    in turn with the model's coefficients (Procrustes onto the current reconstruction, starting
    from the mean), the model's posterior mean given them is computed
    (:meth:`~torchcranio.models.linear.LinearModel.reconstruct_partial`, thesis §4.4.2) and
    taken back; the supported vertices keep their positions and the mismatch of the posterior
    mean on them is spread over the rest by :func:`continue_deformation`, so that no seam opens
    at the border of the supported part.

    Args:
        vertices: (V, 3) float tensor, millimetres, the registered template.
        triangles: (F, 3) int64.
        observed: (V,) bool, the supported vertices.
        model: a :class:`~torchcranio.models.linear.LinearModel` on the template's topology.
        noise: observation-noise variance of the conditioning, mm² (default 10: about the
            registration's error on the supported part, squared).

    Returns:
        (V, 3).
    """
    mean = model.mean.reshape(-1, 3)
    if mean.shape[0] != vertices.shape[0]:
        raise ShapeError(
            f"model: its mean has {mean.shape[0]} vertices, the template {vertices.shape[0]}"
        )
    obs = observed.bool()
    if int(obs.sum()) < 3:
        raise DegenerateInputError("fill='model': fewer than 3 supported vertices")
    # The outer ring of the supported part is left to the model too: the scan's rim pulls those
    # vertices, and their mismatch, kept and spread by the continuation, tilted the cranium.
    inner = _inner(obs, triangles)
    if 2 * int(inner.sum()) >= int(obs.sum()):
        obs = inner
    ids = obs.nonzero()[:, 0]
    v = vertices.double()
    R, t, recon = _pose_and_shape(model, v[ids], ids, noise)
    back = (recon - t) @ R
    # Keep the supported vertices; carry the posterior's mismatch there to the rest smoothly.
    return continue_deformation(back, v, triangles, obs).to(vertices.dtype)
