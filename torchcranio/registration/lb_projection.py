"""Laplace-Beltrami mesh editing and LB-regularised projection (thesis §4.3.1, §4.3.3, §5.2.4).

Both are one sparse least-squares problem over the template's vertices X (Sorkine et al.,
"Laplacian surface editing", 2004):

    [ λ L ]       [ λ L X₀ ]
    [  S  ] X  =  [   C    ]

with L the cotangent Laplacian of the current mesh X₀, S a selection of constrained vertices and C
their target positions. The Laplacian rows keep each vertex's differential coordinates (local
shape) while the selected vertices are pulled to C; λ is the stiffness: λ → 0 snaps the selected
vertices onto C, λ → ∞ leaves the mesh where it is (eq. 4.1, 4.4).

- :func:`laplacian_editing` is the general solver: eq. 4.1 uses it with the template's facial
  parts as constraints (see :mod:`torchcranio.registration.adaptive_template`).
- :func:`lb_projection` constrains the vertices that have a *mutual* nearest neighbour on the scan
  (eq. 4.4, 5.23): a template vertex over a hole in the scan has no mutual partner and so follows
  its neighbours instead of collapsing onto the hole's rim.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from torchcranio._checks import (
    as_tensor,
    check_indices,
    check_point_pair,
    check_point_set,
    check_triangles,
)
from torchcranio.errors import ParameterError, ShapeError

__all__ = ["LBProjection", "laplacian_editing", "lb_projection"]


class LBProjection(NamedTuple):
    """Result of :func:`lb_projection`.

    Attributes:
        vertices: (V, 3) (or (B, V, 3)) projected vertices, millimetres.
        constrained: (V,) (or (B, V)) bool, the vertices that had a mutual nearest neighbour on
            the target and were pulled onto it.
    """

    vertices: torch.Tensor
    constrained: torch.Tensor


def _check_stiffness(stiffness: float) -> float:
    s = float(stiffness)
    if not s > 0 or s == float("inf"):
        raise ParameterError(f"stiffness: expected a positive finite number, got {stiffness}")
    return s


def _edit(
    x0: torch.Tensor,
    laplacian: torch.Tensor,
    ids: torch.Tensor,
    positions: torch.Tensor,
    stiffness: float,
    weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Solve [λL; S] X = [λ L X₀; C] in the least-squares sense (one factorisation, 3 columns)."""
    from torchcranio.geometry import SparseLeastSquares

    solver = SparseLeastSquares(laplacian, ids, lam=stiffness, weights=weights)
    return solver.solve(x0, positions.to(x0.dtype))


def laplacian_editing(
    vertices: Any,
    triangles: Any,
    constraint_ids: Any,
    constraint_positions: Any,
    stiffness: float = 1.0,
) -> torch.Tensor:
    """Laplacian (LB) mesh editing: move selected vertices, keep the local shape (eq. 4.1).

    Args:
        vertices: (V, 3) float tensor, millimetres, the mesh before editing (X₀).
        triangles: (F, 3) int64 triangles.
        constraint_ids: (Q,) int64 vertices to move (distinct).
        constraint_positions: (Q, 3) float tensor, millimetres, where they should go.
        stiffness: λ > 0; small values follow the constraints closely, large values keep X₀.

    Returns:
        (V, 3) edited vertices.

    Example:
        >>> moved = laplacian_editing(v, f, torch.tensor([0]), v[:1] + 5.0, stiffness=0.1)
    """
    from torchcranio.geometry import cotangent_laplacian

    v = check_point_set(vertices, "vertices", dims=(3,))
    f = check_triangles(triangles, v.shape[0])
    ids = check_indices(constraint_ids, v.shape[0], "constraint_ids")
    pos = as_tensor(constraint_positions, "constraint_positions", dtype=v.dtype)
    if pos.shape != (ids.numel(), 3):
        raise ShapeError(
            f"constraint_positions: expected ({ids.numel()}, 3), got {tuple(pos.shape)}"
        )
    if ids.numel() == 0:
        raise ParameterError("constraint_ids: expected at least one constrained vertex")
    lap = cotangent_laplacian(v.double(), f)
    out = _edit(v.double(), lap, ids, pos.double(), _check_stiffness(stiffness))
    return out.to(v.dtype)


def lb_projection(
    vertices: Any,
    triangles: Any,
    target: Any,
    stiffness: float = 1.0,
    max_distance: float | None = None,
    target_triangles: Any = None,
    candidates: Any = None,
    fixed_ids: Any = None,
    fixed_positions: Any = None,
    fixed_weight: float = 1e6,
) -> LBProjection:
    """LB-regularised projection of a deformed template onto a scan (thesis §4.3.3, eq. 4.4).

    Position constraints pair every template vertex with its nearest scan point when the two are
    *mutual* nearest neighbours (and, optionally, closer than ``max_distance``); the cotangent
    Laplacian of the deformed template regularises the rest. With ``stiffness`` λ → 0 this tends
    to nearest-neighbour projection; large λ keeps the template's shape.

    Args:
        vertices: (V, 3) or (B, V, 3) float tensor, millimetres, the deformed template (e.g. the
            output of ICPD or SA-CPD) in the scan's frame.
        triangles: (F, 3) int64 template triangles.
        target: (N, 3) or (B, N, 3) float tensor, millimetres, the scan's points.
        stiffness: λ > 0.
        max_distance: optional cut-off, millimetres, on the constraint distance.
        target_triangles: optional (F', 3) int64 triangles of the scan. When given, a vertex
            with a mutual nearest neighbour is pulled to the closest point of the scan's
            *surface* rather than to the scan vertex itself, which removes the tangential jitter
            of snapping to a vertex grid (the thesis' eq. 4.4 uses the vertices).
        candidates: optional (V,) bool, the only vertices that may be constrained (those the
            scan supports, :mod:`torchcranio.registration.partial`); the others follow the
            Laplacian of ``vertices``.
        fixed_ids: optional (Q,) int64 vertices pulled to ``fixed_positions`` with weight
            ``fixed_weight``. They replace any scan constraint on the same vertex.
        fixed_positions: (Q, 3) targets of ``fixed_ids``, millimetres.
        fixed_weight: weight of those constraints (landmarks: the default weight makes them
            hard constraints, met to a small fraction of a millimetre; a weight near 1 makes
            them as soft as the scan's constraints).

    Returns:
        :class:`LBProjection` ``(vertices, constrained)``.

    Raises:
        DegenerateInputError: no vertex has a mutual nearest neighbour on the target.

    Example:
        >>> proj = lb_projection(v, tpl.triangles, scan.vertices, stiffness=1.0)
    """
    from torchcranio.errors import DegenerateInputError
    from torchcranio.geometry import cotangent_laplacian, mutual_nearest_neighbours

    v, x, batched = check_point_pair(
        vertices, target, ("vertices", "target"), dims=(3,), promote=False, expand=False
    )
    f = check_triangles(triangles, v.shape[1])
    lam = _check_stiffness(stiffness)
    ft = (
        None
        if target_triangles is None
        else check_triangles(target_triangles, x.shape[1], "target_triangles")
    )
    outs, masks = [], []
    for b in range(max(v.shape[0], x.shape[0])):
        vb = v[min(b, v.shape[0] - 1)].double()
        xb_ = x[min(b, x.shape[0] - 1)].double()
        mask, idx, _ = mutual_nearest_neighbours(vb, xb_, max_distance=max_distance)
        if candidates is not None:
            mask = mask & as_tensor(candidates, "candidates").bool().reshape(-1)
        ids = mask.nonzero()[:, 0]
        if ids.numel() == 0:
            raise DegenerateInputError(
                "lb_projection: no template vertex has a mutual nearest neighbour on the target"
                + (f" within max_distance={max_distance}" if max_distance is not None else "")
            )
        targets = xb_[idx[ids]]
        if ft is not None and ft.numel():
            from torchcranio.geometry import point_to_surface

            targets = point_to_surface(vb[ids], xb_, ft).point
        lap = cotangent_laplacian(vb, f)
        weights = None
        if fixed_ids is not None:
            fid = check_indices(fixed_ids, vb.shape[0], "fixed_ids")
            fpos = as_tensor(fixed_positions, "fixed_positions", dtype=vb.dtype).reshape(-1, 3)
            if fpos.shape[0] != fid.numel():
                raise ShapeError(
                    f"fixed_positions: expected ({fid.numel()}, 3), got {tuple(fpos.shape)}"
                )
            keep = ~torch.isin(ids, fid)
            ids, targets = ids[keep], targets[keep]
            weights = torch.cat(
                [torch.ones(ids.numel(), dtype=vb.dtype), torch.full_like(fpos[:, 0], fixed_weight)]
            )
            ids, targets = torch.cat([ids, fid]), torch.cat([targets, fpos])
        outs.append(_edit(vb, lap, ids, targets, lam, weights).to(v.dtype))
        masks.append(mask)
    out, mask = torch.stack(outs), torch.stack(masks)
    if not batched:
        return LBProjection(out[0], mask[0])
    return LBProjection(out, mask)
