"""Symmetry-aware Coherent Point Drift (SA-CPD), thesis §5.2, Fig. 5.5.

A template whose topology is symmetric (a mirror-partner permutation ``sym``) and whose symmetry
plane is x = 0 is deformed towards a scan by deformations that keep it exactly symmetric, so that
its sagittal contour cannot shear or slide sideways:

- **global symmetric step** (§5.2.2, eq. 5.7-5.13): CPD-affine gives ``B``; ``B = R U`` with
  ``U`` upper triangular from the Cholesky factor of ``BᵀB``; zeroing the first row's shears of
  ``U`` gives ``U_sx`` (anisotropic scale and a y-z shear only, which commute with the reflection
  x ↦ -x). ``U_sx`` deforms the template; the rotation and translation move the *data* the other
  way, ``x ← Rᵀ(x − t)``, so the template's symmetry plane stays at x = 0.
- **local symmetric step** (§5.2.3, eq. 5.14-5.22): CPD-nonrigid gives a displacement field;
  its global part (the affine fit between the template before and after the displacement, split
  as above) is taken out, its rotation moved to the data, and the remaining motion replaced by
  the nearest symmetric one: the least-squares symmetric-left motion of eq. 5.19 reflected to
  the right (eq. 5.18) and self-symmetric motion projected onto x = 0 (eq. 5.22).

The two steps alternate until the template stops moving. The final asymmetric detail of a scan
is left to the LB-regularised projection (§5.2.4, :mod:`torchcranio.registration.lb_projection`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_finite, check_point_pair, check_points
from torchcranio.errors import NumericalError, ParameterError, ShapeError
from torchcranio.registration._fit import area_subset, facing_subset, fit_affine
from torchcranio.symmetry.topology import (
    SymmetricTopology,
    reflect,
    symmetric_topology,
    symmetrise_average,
)

__all__ = ["SACPDResult", "sacpd", "symmetric_affine", "symmetrise_motion", "asymmetry"]

# A template further than this fraction of its size from symmetric is rejected rather than
# silently symmetrised: its symmetry plane is probably not x = 0.
_MAX_TEMPLATE_ASYMMETRY = 0.02


@dataclass
class SACPDResult:
    """Result of :func:`sacpd`.

    Attributes:
        points: (M, 3) (or (B, M, 3)) the exactly symmetric deformed template, in the template's
            frame (symmetry plane x = 0), millimetres.
        R: (3, 3) (or (B, 3, 3)) rotation and t: (3,) (or (B, 3)) translation from the template
            frame to the target's: ``points @ R.T + t`` lies on the target.
        iterations: outer (global + local) iterations run, per batch element.
        converged: whether the template stopped moving before ``max_iter``, per batch element.
        sigma2: final CPD variance, squared millimetres, per batch element.
    """

    points: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    iterations: list[int]
    converged: list[bool]
    sigma2: list[float]

    def on_target(self) -> torch.Tensor:
        """The deformed template in the target's frame, ``points @ R.T + t``."""
        return self.points @ self.R.transpose(-1, -2) + self.t.unsqueeze(-2)


def symmetric_affine(B: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Split an affine matrix into a rotation and its nearest symmetric deformation (eq. 5.7-5.11).

    ``BᵀB = UᵀU`` with ``U`` upper triangular (the transposed Cholesky factor), ``R = B U⁻¹``;
    ``U_sx`` is ``U`` with the shears of its first row (x depending on y and z, which no
    deformation symmetric about x = 0 has) set to zero.

    Args:
        B: (3, 3) affine matrix acting as ``points @ B.T``.

    Returns:
        ``(R, U, U_sx)``, each (3, 3), with ``B = R @ U``; the symmetric affine is ``R @ U_sx``.

    Raises:
        NumericalError: ``B`` is singular or contains a reflection (det B ≤ 0), in which case no
            rotation exists (usually a sign of a poor initial alignment).
    """
    det = torch.linalg.det(B)
    if not det > 0:
        raise NumericalError(
            f"symmetric_affine: the affine matrix has det {float(det):.3g} <= 0 (singular or a "
            "reflection); align the data with the template first"
        )
    # torch's Cholesky factor is lower: BᵀB = L Lᵀ, so U = Lᵀ is upper with BᵀB = UᵀU.
    chol, info = torch.linalg.cholesky_ex(B.T @ B)
    if int(info) != 0:
        raise NumericalError("symmetric_affine: BᵀB is not positive definite")
    U = chol.T
    R = torch.linalg.solve_triangular(U, B, upper=True, left=False)  # B U⁻¹
    U_sx = U.clone()
    U_sx[0, 1:] = 0.0
    return R, U, U_sx


def symmetrise_motion(motion: torch.Tensor, topology: SymmetricTopology) -> torch.Tensor:
    """The nearest symmetric motion field in the least-squares sense (eq. 5.18-5.22).

    Solving ``[I; G] v_left = [v_left; v_right]`` (eq. 5.19) gives the average of each left motion
    with its partner's reflected motion; the right side gets its reflection (eq. 5.18) and the
    self-symmetric motions lose their x component (eq. 5.22). That is exactly the orthogonal
    projection onto symmetric fields, :func:`torchcranio.symmetry.symmetrise_average`, applied to
    the displacements.

    Args:
        motion: (M, 3) displacement per template vertex, millimetres.
        topology: the template's symmetric topology.

    Returns:
        (M, 3) symmetric displacement field.
    """
    return symmetrise_average(motion, topology)


def asymmetry(points: Any, sym: Any) -> torch.Tensor:
    """Largest deviation from exact symmetry about x = 0, ``max |reflect(points) − points|``.

    Args:
        points: (M, 3) or (B, M, 3) float tensor, millimetres.
        sym: (M,) mirror-partner permutation.

    Returns:
        Scalar tensor (or (B,)), millimetres; zero for an exactly symmetric shape.
    """
    p, batched = check_points(points, "points", dims=(3,))
    dev = (reflect(p, sym) - p).abs().flatten(1).amax(1)
    return dev if batched else dev[0]


def _head_size(y: torch.Tensor) -> torch.Tensor:
    return (y.amax(0) - y.amin(0)).norm()


def _symmetric_subset(
    topo: SymmetricTopology,
    k: int | None,
    areas: torch.Tensor | None,
    generator: torch.Generator,
) -> torch.Tensor | None:
    """About ``k`` template indices made of whole mirror pairs plus self-symmetric vertices.

    Drawn with probability proportional to their areas when given (a uniform surface density).
    """
    n = topo.n_vertices
    if k is None or k >= n:
        return None
    frac = k / n
    a_pairs = None if areas is None else areas[topo.left]
    a_self = None if areas is None else areas[topo.self_]
    pairs = area_subset(topo.n_pairs, max(1, round(frac * topo.n_pairs)), a_pairs, generator)
    selfs = area_subset(topo.n_self, max(0, round(frac * topo.n_self)), a_self, generator)
    left = topo.left if pairs is None else topo.left[pairs]
    right = topo.right if pairs is None else topo.right[pairs]
    self_ = topo.self_ if selfs is None else topo.self_[selfs]
    return torch.cat([left, right, self_]).sort().values


def _pick(points: torch.Tensor, ids: torch.Tensor | None) -> torch.Tensor:
    return points if ids is None else points[ids]


def _overlap(
    y: torch.Tensor,
    x: torch.Tensor,
    tpl_ids: torch.Tensor | None,
    dat_ids: torch.Tensor | None,
    trim: float | None,
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The (subsampled) template and data points that face each other.

    A point is kept when its nearest neighbour on the other set is closer than ``trim`` times
    the median such distance: far outliers and template regions over holes in the data then
    take no part in CPD (whose normalisation would otherwise see sets of different extent);
    their motion comes from the transformation fitted to the rest.
    """
    if trim is None:
        return tpl_ids, dat_ids
    from torchcranio.geometry import nearest_neighbours

    ys, xs = _pick(y, tpl_ids), _pick(x, dat_ids)
    dy = nearest_neighbours(ys, xs).distance
    dx = nearest_neighbours(xs, ys).distance
    ky, kx = dy <= trim * dy.median(), dx <= trim * dx.median()
    base_y = torch.arange(y.shape[0]) if tpl_ids is None else tpl_ids
    base_x = torch.arange(x.shape[0]) if dat_ids is None else dat_ids
    return base_y[ky], base_x[kx]


def _sacpd_single(
    y: torch.Tensor,
    x: torch.Tensor,
    topo: SymmetricTopology,
    *,
    max_iter: int,
    tol: float,
    affine_options: dict[str, Any],
    nonrigid_options: dict[str, Any],
    max_points: int | None,
    trim: float | None,
    template_areas: torch.Tensor | None,
    target_areas: torch.Tensor | None,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int, bool, float]:
    from torchcranio.registration import cpd

    size = _head_size(y)
    y = symmetrise_average(y, topo)
    R_acc = torch.eye(3, dtype=y.dtype)
    t_acc = torch.zeros(3, dtype=y.dtype)
    # The data in the template's frame: x_c = (x − t_acc) R_acc (eq. 5.13, accumulated).
    xc = x.clone()
    tpl_ids = _symmetric_subset(topo, max_points, template_areas, generator)
    dat_ids = area_subset(x.shape[0], max_points, target_areas, generator)
    if tpl_ids is not None and target_areas is None:
        # Without areas, the data points facing the template subset keep the densities equal.
        dat_ids = facing_subset(y[tpl_ids], x)
    sigma2: float | None = None
    converged = False
    it = 0

    def move_data(R: torch.Tensor, t: torch.Tensor) -> None:
        # x ← Rᵀ(x − t) in the column convention of eq. 5.13; compose into (R_acc, t_acc).
        nonlocal xc, R_acc, t_acc
        xc = (xc - t) @ R
        t_acc = t_acc + t @ R_acc.T
        R_acc = R_acc @ R

    while it < max_iter:
        it += 1
        before = y @ R_acc.T + t_acc

        # Global symmetric step (§5.2.2).
        ty, tx = _overlap(y, xc, tpl_ids, dat_ids, trim)
        res = cpd.affine(_pick(y, ty), _pick(xc, tx), sigma2=sigma2, **affine_options)
        R, _, U_sx = symmetric_affine(res.B.to(y.dtype))
        y = symmetrise_average(y @ U_sx.T, topo)
        move_data(R, res.t.to(y.dtype))
        sigma2 = float(res.sigma2)

        # Local symmetric step (§5.2.3).
        ty, tx = _overlap(y, xc, tpl_ids, dat_ids, trim)
        src = _pick(y, ty)
        opts = dict(nonrigid_options)
        if opts["low_rank"] is not None:
            opts["low_rank"] = min(opts["low_rank"], src.shape[0] - 1)
        res = cpd.nonrigid(src, _pick(xc, tx), sigma2=sigma2, **opts)
        moved = (res.points if ty is None else res.transform(y)).to(y.dtype)
        # The displacement's own global deformation, v_sg: its rotation goes to the data and its
        # symmetric part U_sx stays in the motion, which is then symmetrised as a whole. The
        # projection is linear and leaves the (already symmetric) U_sx motion unchanged, so this
        # equals removing v_sg, symmetrising the rest and adding v_sg back (eq. 5.15).
        B_g, t_g = fit_affine(y, moved)
        R_g, _, _ = symmetric_affine(B_g)
        move_data(R_g, t_g)
        motion = (moved - t_g) @ R_g - y
        y = symmetrise_average(y + symmetrise_motion(motion, topo), topo)
        sigma2 = float(res.sigma2)

        after = y @ R_acc.T + t_acc
        change = (after - before).pow(2).sum(-1).mean().sqrt() / size
        if change < tol:
            converged = True
            break
    return y, R_acc, t_acc, it, converged, float(sigma2 if sigma2 is not None else 0.0)


def _areas(areas: Any, n: int, name: str) -> torch.Tensor | None:
    if areas is None:
        return None
    a = as_tensor(areas, name, dtype=torch.float64)
    if a.shape != (n,):
        raise ShapeError(f"{name}: expected ({n},) areas, got {tuple(a.shape)}")
    check_finite(a, name)
    if bool((a < 0).any()) or not float(a.sum()) > 0:
        raise ParameterError(f"{name}: expected non-negative areas with a positive sum")
    return a


def sacpd(
    template: Any,
    target: Any,
    sym: Any,
    *,
    max_iter: int = 10,
    tol: float = 1e-3,
    w: float = 0.0,
    beta: float = 2.0,
    lam: float = 2.0,
    affine_max_iter: int = 100,
    nonrigid_max_iter: int = 30,
    cpd_tol: float = 1e-5,
    low_rank: int | None = None,
    max_points: int | None = None,
    trim: float | None = None,
    template_areas: Any = None,
    target_areas: Any = None,
    seed: int = 0,
) -> SACPDResult:
    """Symmetry-aware CPD of a symmetric template to a target point set (thesis §5.2, Fig. 5.5).

    Args:
        template: (M, 3) or (B, M, 3) float tensor, millimetres, symmetric about x = 0 under
            ``sym`` (it is projected onto exact symmetry first; more than 2 % of its size away
            from symmetric is an error).
        target: (N, 3) or (B, N, 3) float tensor, millimetres, roughly aligned with the template
            (within CPD-affine's basin of convergence, thesis §5.2.1).
        sym: (M,) int64 mirror-partner permutation of the template (``sym[sym[i]] == i``).
        max_iter: outer global + local iterations (the feedback loop of Fig. 5.5).
        tol: stop when the template, seen in the target's frame, moves less than this fraction
            of its size (RMS) in one outer iteration.
        w: CPD's uniform outlier weight in [0, 1).
        beta: CPD-nonrigid kernel width (in CPD's normalised units, see
            :func:`torchcranio.registration.cpd.nonrigid`).
        lam: CPD-nonrigid regularisation weight (same units).
        affine_max_iter: EM iterations per CPD-affine call.
        nonrigid_max_iter: EM iterations per CPD-nonrigid call; few non-rigid iterations
            between symmetrisations act as a regulariser (§5.2).
        cpd_tol: EM tolerance of each CPD call.
        low_rank: optional rank of CPD-nonrigid's kernel approximation.
        max_points: run CPD on at most this many template points (whole mirror pairs) and the
            target points nearest to them, then carry the transformation to every vertex; None
            uses all.
        trim: when given, template and target points whose nearest neighbour on the other set
            is further than ``trim`` times the median are left out of each CPD call (outliers,
            holes); None uses every point, as the thesis.
        template_areas: optional (M,) surface area per template point (e.g. barycentric
            vertex areas): the ``max_points`` subsets are then drawn with probability
            proportional to area, i.e. with uniform density on the surface; by default they
            are drawn uniformly over the points.
        target_areas: optional (N,) surface area per target point, used in the same way.
        seed: seed of that subsampling.

    Returns:
        :class:`SACPDResult` with ``points`` exactly symmetric (‖reflect(points) − points‖∞ at
        rounding level) and ``points @ R.T + t`` on the target.

    Example:
        >>> res = sacpd(tpl.vertices, scan_points, tpl.sym, max_iter=2, max_points=500)
        >>> fitted = res.on_target()
    """
    y, x, batched = check_point_pair(
        template, target, ("template", "target"), dims=(3,), promote=False, min_points=4,
        expand=False,
    )  # fmt: skip
    topo = symmetric_topology(sym)
    if topo.n_vertices != y.shape[1]:
        raise ShapeError(f"sym: has {topo.n_vertices} entries, template has {y.shape[1]} points")
    if max_iter < 1:
        raise ParameterError(f"max_iter: expected at least 1, got {max_iter}")
    if not tol > 0:
        raise ParameterError(f"tol: expected a positive number, got {tol}")
    if trim is not None and not trim > 1:
        raise ParameterError(f"trim: expected None or a number above 1, got {trim}")
    if max_points is not None and max_points < 4:
        raise ParameterError(f"max_points: expected None or at least 4, got {max_points}")
    n_batch = max(y.shape[0], x.shape[0])
    for b in range(y.shape[0]):
        size = float(_head_size(y[b]))
        dev = float(asymmetry(y[b], topo))
        if dev > _MAX_TEMPLATE_ASYMMETRY * size:
            raise ParameterError(
                f"template: not symmetric about x = 0 under sym (max deviation {dev:.3g} for a "
                f"size of {size:.3g}); move its symmetry plane to x = 0 first"
            )
    affine_options = {"w": w, "max_iter": affine_max_iter, "tol": cpd_tol}
    nonrigid_options = {
        "w": w,
        "beta": beta,
        "lam": lam,
        "max_iter": nonrigid_max_iter,
        "tol": cpd_tol,
        "low_rank": low_rank,
    }
    t_areas = _areas(template_areas, y.shape[1], "template_areas")
    x_areas = _areas(target_areas, x.shape[1], "target_areas")
    generator = torch.Generator().manual_seed(seed)
    outs = [
        _sacpd_single(
            y[min(b, y.shape[0] - 1)],
            x[min(b, x.shape[0] - 1)],
            topo,
            max_iter=max_iter,
            tol=tol,
            affine_options=affine_options,
            nonrigid_options=nonrigid_options,
            max_points=max_points,
            trim=trim,
            template_areas=t_areas,
            target_areas=x_areas,
            generator=generator,
        )
        for b in range(n_batch)
    ]
    points = torch.stack([o[0] for o in outs])
    R = torch.stack([o[1] for o in outs])
    t = torch.stack([o[2] for o in outs])
    result = SACPDResult(
        points, R, t, [o[3] for o in outs], [o[4] for o in outs], [o[5] for o in outs]
    )
    if not batched:
        result.points, result.R, result.t = points[0], R[0], t[0]
    return result
