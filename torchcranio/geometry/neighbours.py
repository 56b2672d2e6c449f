"""Nearest and mutual nearest neighbours between point sets.

Two back ends give the same answer: a chunked brute-force pass in torch (any device, never
materialising more than a ``chunk × N`` block of distances) and scipy's ``cKDTree``. On the CPU
the KD-tree is faster except for tiny problems (see ``benchmarks/geometry.py``), so
``method="auto"`` uses torch on accelerators or when ``M · N`` is small, and the KD-tree otherwise.
Either way the returned distances are recomputed in torch from the chosen indices, so they are
differentiable with respect to both point sets.

Mutual nearest neighbours give the position constraints of the thesis' LB-regularised
projection (§4.3.3): a template vertex and a scan point are paired only if each is the other's
nearest neighbour, which keeps missing scan regions from pulling the template.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from torchcranio._checks import check_point_pair, check_points
from torchcranio.errors import ParameterError

__all__ = [
    "Neighbours",
    "MutualNeighbours",
    "NearestNeighbourIndex",
    "nearest_neighbours",
    "mutual_nearest_neighbours",
]

# Below this many query-point pairs the brute-force pass beats building a KD-tree on the CPU
# (measured with benchmarks/geometry.py on 2 cores; the crossover is broad and load-dependent).
_TORCH_MAX_PAIRS = 250_000
# Distance block held at once by the brute-force pass, in elements.
_BLOCK = 1 << 22


class Neighbours(NamedTuple):
    """Nearest neighbours of each query point.

    distance: (B, M) or (B, M, k) Euclidean distances, units of the inputs (unbatched: no B).
    index: (B, M) or (B, M, k) int64 indices into ``points``, nearest first.
    """

    distance: torch.Tensor
    index: torch.Tensor


class MutualNeighbours(NamedTuple):
    """Mutual nearest neighbours from ``a`` to ``b``.

    Unbatched inputs give unbatched fields. Pairs: ``i = mask.nonzero()[:, 0]; j = index[i]``.

    Attributes:
        mask: (B, M) bool, True where ``a[i]`` and ``b[index[i]]`` are each other's nearest
            neighbour (and closer than ``max_distance`` when one was given).
        index: (B, M) int64, nearest point of ``b`` for every point of ``a``.
        distance: (B, M) distance from ``a[i]`` to ``b[index[i]]``.
    """

    mask: torch.Tensor
    index: torch.Tensor
    distance: torch.Tensor


def _check_pair(query: Any, points: Any) -> tuple[torch.Tensor, torch.Tensor, bool]:
    return check_point_pair(query, points, ("query", "points"), dims=(1, 2, 3, 4))


def _brute_force(q: torch.Tensor, p: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, M, k) of the k nearest points by chunked ``|q|² − 2 q·p + |p|²``."""
    b, m, _ = q.shape
    n = p.shape[1]
    chunk = max(1, _BLOCK // max(n, 1))
    out = []
    with torch.no_grad():
        # Centring first keeps |q|² and |p|² small, so the expansion loses little precision.
        centre = p.mean(1, keepdim=True)
        q, p = q - centre, p - centre
        p_sq = (p * p).sum(-1).unsqueeze(1)  # (B, 1, N)
        for s in range(0, m, chunk):
            qc = q[:, s : s + chunk]
            d2 = torch.baddbmm(p_sq, qc, p.transpose(1, 2), alpha=-2.0)
            d2 += (qc * qc).sum(-1, keepdim=True)
            out.append(torch.topk(d2, k, dim=-1, largest=False, sorted=True).indices)
    return torch.cat(out, dim=1)


def _kdtree_query(trees: list[cKDTree], q: torch.Tensor, k: int) -> torch.Tensor:
    rows = []
    for b, tree in enumerate(trees):
        qb = q[min(b, q.shape[0] - 1)].detach().cpu().double().numpy()
        _, idx = tree.query(qb, k=k, workers=-1)
        rows.append(np.asarray(idx, dtype=np.int64).reshape(qb.shape[0], k))
    return torch.from_numpy(np.stack(rows)).to(q.device)


def _gather_distance(q: torch.Tensor, p: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Exact, differentiable distances ``|q_i − p_idx[i, j]|`` of shape (B, M, k)."""
    b, m, k = idx.shape
    nb = p.gather(1, idx.reshape(b, m * k, 1).expand(-1, -1, p.shape[-1])).reshape(b, m, k, -1)
    return (q.unsqueeze(2) - nb).norm(dim=-1)


def _choose(method: str, q: torch.Tensor, p: torch.Tensor) -> str:
    if method not in ("auto", "torch", "kdtree"):
        raise ParameterError(f"method: expected 'auto', 'torch' or 'kdtree', got {method!r}")
    if method != "auto":
        return method
    if q.device.type != "cpu" or q.shape[1] * p.shape[1] <= _TORCH_MAX_PAIRS:
        return "torch"
    return "kdtree"


def _finish(q: torch.Tensor, p: torch.Tensor, idx: torch.Tensor, k: int, batched: bool):
    dist = _gather_distance(q, p, idx)
    if k == 1:
        dist, idx = dist[..., 0], idx[..., 0]
    if not batched:
        dist, idx = dist[0], idx[0]
    return Neighbours(dist, idx)


def nearest_neighbours(query: Any, points: Any, k: int = 1, method: str = "auto") -> Neighbours:
    """The ``k`` nearest points of ``points`` to each point of ``query``.

    Args:
        query: (M, D) or (B, M, D) float tensor.
        points: (N, D) or (B, N, D) float tensor; an unbatched side is shared across the batch.
        k: number of neighbours (1 ≤ k ≤ N).
        method: "auto", "torch" (chunked brute force) or "kdtree" (scipy cKDTree, CPU).

    Returns:
        :class:`Neighbours` ``(distance, index)``, each (…, M) for k = 1 or (…, M, k) otherwise,
        batched only if an input was. Distances are differentiable.

    Example:
        >>> d, i = nearest_neighbours(v, scan_points)   # (V,) distances and indices
    """
    q, p, batched = _check_pair(query, points)
    n = p.shape[1]
    if not 1 <= k <= n:
        raise ParameterError(f"k: expected 1 <= k <= {n} (number of points), got {k}")
    if _choose(method, q, p) == "torch":
        idx = _brute_force(q, p, k)
    else:
        trees = [cKDTree(p[b].detach().cpu().double().numpy()) for b in range(p.shape[0])]
        idx = _kdtree_query(trees, q, k)
    return _finish(q, p, idx, k, batched)


class NearestNeighbourIndex:
    """Nearest-neighbour search against a fixed point set, built once and queried many times.

    Holds one scipy ``cKDTree`` per batch element (building one costs about as much as a query
    of the same size), so loops that move the query and keep the target fixed, such as ICPD
    against a scan, pay for the tree only once.

    Args:
        points: (N, D) or (B, N, D) float tensor.

    Example:
        >>> index = NearestNeighbourIndex(scan_points)
        >>> for step in range(3):                  # the index is built once, queried often
        ...     d, i = index.query(v + step)
    """

    def __init__(self, points: Any) -> None:
        p, batched = check_points(points, "points", dims=(1, 2, 3, 4))
        self.points = p
        self.batched = batched
        self._trees = [cKDTree(x.detach().cpu().double().numpy()) for x in p]

    @property
    def n_points(self) -> int:
        """Number of indexed points N per set."""
        return int(self.points.shape[1])

    def query(self, query: Any, k: int = 1) -> Neighbours:
        """As :func:`nearest_neighbours` against the stored points (KD-tree back end)."""
        q, p, batched = _check_pair(query, self.points if self.batched else self.points[0])
        if not 1 <= k <= self.n_points:
            raise ParameterError(f"k: expected 1 <= k <= {self.n_points}, got {k}")
        trees = self._trees if len(self._trees) == q.shape[0] else self._trees * q.shape[0]
        idx = _kdtree_query(trees, q, k)
        return _finish(q, p, idx, k, batched)


def mutual_nearest_neighbours(
    a: Any, b: Any, max_distance: float | None = None, method: str = "auto"
) -> MutualNeighbours:
    """Mutual nearest-neighbour pairs ``(i, j)`` of ``a`` and ``b``.

    ``b[j]`` is the nearest point to ``a[i]`` and ``a[i]`` the nearest point to ``b[j]`` (thesis
    §4.3.3, the position constraints of eq. 4.4).

    Args:
        a: (M, D) or (B, M, D) float tensor (e.g. the deformed template's vertices).
        b: (N, D) or (B, N, D) float tensor (e.g. the scan's points).
        max_distance: optional; pairs further apart than this are dropped from ``mask``.
        method: back end, as in :func:`nearest_neighbours`.

    Returns:
        :class:`MutualNeighbours` ``(mask, index, distance)``, each (…, M).

    Example:
        >>> mask, j, d = mutual_nearest_neighbours(v, scan_points)
        >>> i = mask.nonzero()[:, 0]  # template vertices constrained to scan_points[j[i]]
    """
    qa, pb, batched = _check_pair(a, b)
    ab = nearest_neighbours(qa, pb, method=method)
    ba = nearest_neighbours(pb, qa, method=method)
    back = ba.index.gather(1, ab.index)
    mask = back == torch.arange(qa.shape[1], device=back.device).unsqueeze(0)
    if max_distance is not None:
        if not max_distance > 0:
            raise ParameterError(f"max_distance: expected a positive number, got {max_distance}")
        mask = mask & (ab.distance <= max_distance)
    if not batched:
        return MutualNeighbours(mask[0], ab.index[0], ab.distance[0])
    return MutualNeighbours(mask, ab.index, ab.distance)
