"""The landmark-free placement's search (:mod:`torchcranio.registration.placement`).

A tabulated distance field, each rotation's best translations on a grid, the scores (the scan
side, and the template side of a covered template) and the pick of distinct poses.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from scipy.spatial import cKDTree


class _DistanceField:
    """Distance from any point to the nearest template vertex, tabulated on a voxel grid.

    A coarse search evaluates it at millions of points. Distances are capped at ``cap``; the
    grid reaches two caps beyond the template, so a point outside it reads the cap.
    """

    def __init__(self, tpl: torch.Tensor, voxel: float, cap: float) -> None:
        from scipy.ndimage import distance_transform_edt

        p = tpl.numpy()
        self.lo = p.min(0) - 2 * cap
        self.shape = np.ceil((p.max(0) + 2 * cap - self.lo) / voxel).astype(np.int64) + 1
        free = np.ones(tuple(self.shape), dtype=bool)
        ijk = np.rint((p - self.lo) / voxel).astype(np.int64)
        free[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = False
        self.table = np.minimum(distance_transform_edt(free) * voxel, cap).ravel()
        self.strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1])
        self.voxel = voxel

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """(..., 3) points → (...) capped distances."""
        ijk = np.rint((q - self.lo) / self.voxel).astype(np.int64)
        np.clip(ijk, 0, self.shape - 1, out=ijk)
        return self.table[ijk @ self.strides]


def _search(
    field: _DistanceField,
    scan: torch.Tensor,
    c_scan: torch.Tensor,
    f_tpl: torch.Tensor,
    c_tpl: torch.Tensor,
    rotations: list[torch.Tensor],
    step: float,
    reach: float,
    scale: float = 1.0,
) -> list[tuple[float, torch.Tensor, float, torch.Tensor]]:
    """Find each rotation's best translation at a scale, the scan's mirror plane on the template's.

    The scan's plane centre slides over a grid in the template's plane (a part of a
    head need not sit at the head's centre), coarse first (spacing ``2 * step``), then finer
    (``step / 2``) round each rotation's best coarse offset. The scan is divided by ``scale`` (the
    template's scale on the scan), so the score is in the template's unit at every scale.
    Returns (score, R, scale, t) per rotation, and per rotation the same for the best coarse
    offset at least ``reach / 3`` from the best one (the next valley).
    """
    a1, a2 = f_tpl[:, 1].numpy(), f_tpl[:, 2].numpy()

    def plane(r: torch.Tensor) -> np.ndarray:
        g = torch.cartesian_prod(r, r).numpy()
        return g[:, :1] * a1 + g[:, 1:] * a2  # (G, 3) offsets in the template's plane

    coarse = plane(torch.arange(-reach, reach + step, 2 * step, dtype=torch.float64))
    fine = plane(torch.linspace(-step, step, 5, dtype=torch.float64))
    out, second = [], []
    for R in rotations:
        q = ((scan - c_scan) @ R / scale + c_tpl).numpy()  # (P, 3): the scan, template's frame
        cost = field(q[None] + coarse[:, None]).mean(1)  # (G,)
        best = int(cost.argmin())
        # The best offset at least a third of the reach from the best one: a face patch on a
        # face scan that runs on over the forehead and neck can score best slid up that
        # forehead at this rotation, and its right place is the next valley along.
        apart = np.linalg.norm(coarse - coarse[best], axis=1) >= reach / 3
        picks = [(best, out)]
        if bool(apart.any()):
            picks.append((int(np.flatnonzero(apart)[cost[apart].argmin()]), second))
        for g, into in picks:
            around = coarse[g] + fine
            c = field(q[None] + around[:, None]).mean(1)
            k = int(c.argmin())
            t = c_scan - scale * (c_tpl + torch.from_numpy(around[k])) @ R.T
            into.append((float(c[k]), R, scale, t))
    return out, second


def _score(
    tpl_tree: cKDTree, scan: torch.Tensor, R: torch.Tensor, s: float, t: torch.Tensor, cap: float
) -> float:
    """Mean distance from the scan's points to the placed template, each capped at ``cap``.

    The cap is in the scan's unit, the same for every candidate: a cap that shrank with the
    template would reward a small template (every scan point beyond reach costs less).
    """
    q = (scan - t) @ R / s
    d, _ = tpl_tree.query(q.numpy())
    return float(np.minimum(d * s, cap).mean())


class _Cover:
    """The other side of a covered template's score: its vertices' distance to the scan.

    With ``cover`` (the scan shows all of the template, as a face scan shows a face patch), a
    pose is also scored by the mean distance from the placed template's vertices to the scan's
    points, capped like the scan side. The scan side alone, on a face scan that runs on over the
    forehead and under the chin, scored a face patch slid 21 mm up the forehead and grown 12 %
    within 1-2 % of the right pose (the extra scan it covered paid for its worse fit); the
    template side scored it 20 % worse.
    """

    def __init__(self, tpl: torch.Tensor, scan: torch.Tensor, cap: float, g: torch.Generator):
        from scipy.spatial import cKDTree

        from torchcranio.registration._fit import random_subset

        idx = random_subset(tpl.shape[0], 500, g)
        self.tpl = tpl if idx is None else tpl[idx]
        self.tree = cKDTree(scan.numpy())
        self.cap = cap

    def __call__(self, R: torch.Tensor, s: float, t: torch.Tensor) -> float:
        d, _ = self.tree.query((s * self.tpl @ R.T + t).numpy())
        return float(np.minimum(d, self.cap).mean())


def _angle(a: torch.Tensor, b: torch.Tensor) -> float:
    """Angle of the rotation between two rotations, in degrees."""
    cos = (float(torch.trace(a.T @ b)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def _diverse(cands: list, k: int, min_angle: float, min_shift: float | None = None) -> list:
    """Pick the first ``k`` ranked candidates ``(score, R, s, t)`` with distinct poses.

    Each pick lies at least ``min_angle`` degrees from every earlier one (or, with
    ``min_shift``, its translation at least that far from theirs): the runners-up of one pose
    are near copies of it, and a flipped or slid pose must keep its chance to be refined.
    """

    def apart(c: Any, o: Any) -> bool:
        if _angle(c[1], o[1]) >= min_angle:
            return True
        return min_shift is not None and float((c[3] - o[3]).norm()) >= min_shift

    out: list = []
    for c in cands:
        if all(apart(c, o) for o in out):
            out.append(c)
            if len(out) == k:
                break
    return out
