"""Symmetric mesh topology: left / self / right index sets, reflection and the T operator.

A mesh with symmetric topology has a permutation ``sym`` of its N vertices with
``sym[sym[i]] == i``: vertex ``sym[i]`` is the mirror partner of vertex ``i``, and vertices on the
symmetry plane are their own partner. The N = 2M + S vertices split into M "left" vertices, the S
self-symmetric ones and their M "right" partners (thesis §5.1). An exactly symmetric mesh about
x = 0 is fully described by its reduced representation ``x_sym`` of length 3M + 2S: the left
vertices (x, y, z) followed by the y, z of the self-symmetric vertices (their x is 0). The operator
T of eq. 5.1 rebuilds the full mesh from ``x_sym``; here it is an index gather, never a dense
3N × 3N matrix.

Vertices need not be ordered left, self, right: every function works from ``sym`` directly. The
flattening of ``x_sym`` follows the thesis' ``vec`` ordering: ``[x_l1, y_l1, z_l1, ..., x_lM,
y_lM, z_lM, y_s1, z_s1, ..., y_sS, z_sS]`` with the left vertices in the order of
:attr:`SymmetricTopology.left`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_points, check_shape
from torchcranio.errors import ParameterError, ShapeError

__all__ = [
    "SymmetricTopology",
    "symmetric_topology",
    "check_symmetry",
    "symmetry_index_sets",
    "reflect",
    "to_reduced",
    "from_reduced",
    "symmetrise_average",
    "reduced_size",
]

# Reflection about x = 0 (the matrix F of §5.1), as a per-coordinate sign.
_FLIP = (-1.0, 1.0, 1.0)


@dataclass(frozen=True)
class SymmetricTopology:
    """The left / self / right split of a symmetric vertex permutation (thesis §5.1).

    Attributes:
        sym: (N,) int64 permutation, ``sym[sym[i]] == i``.
        left: (M,) int64 indices of the vertices on the "left" side.
        self_: (S,) int64 indices of the self-symmetric vertices, ascending.
        right: (M,) int64 indices of the partners, ``right == sym[left]``.
    """

    sym: torch.Tensor
    left: torch.Tensor
    self_: torch.Tensor
    right: torch.Tensor

    @property
    def n_vertices(self) -> int:
        """N = 2M + S."""
        return int(self.sym.numel())

    @property
    def n_pairs(self) -> int:
        """M, the number of proper symmetric pairs."""
        return int(self.left.numel())

    @property
    def n_self(self) -> int:
        """S, the number of self-symmetric vertices."""
        return int(self.self_.numel())

    @property
    def reduced_size(self) -> int:
        """Length 3M + 2S of the reduced representation ``x_sym``."""
        return 3 * self.n_pairs + 2 * self.n_self

    def to(self, device: torch.device | str) -> SymmetricTopology:
        """The same topology with its index tensors on ``device``."""
        return SymmetricTopology(
            self.sym.to(device), self.left.to(device), self.self_.to(device), self.right.to(device)
        )


def check_symmetry(sym: Any, n: int | None = None, name: str = "sym") -> torch.Tensor:
    """Validate a symmetric-partner permutation and return it as a (N,) int64 tensor.

    Args:
        sym: (N,) integer array; ``sym[i]`` is the mirror partner of vertex ``i``.
        n: the expected N (e.g. the number of mesh vertices), or None.
        name: argument name used in error messages.

    Raises:
        ShapeError: not a 1-D integer array, or of length other than ``n``.
        ParameterError: an index out of range, not a permutation, or not an involution
            (``sym[sym[i]] != i``).
    """
    t = as_tensor(sym, name)
    if t.is_floating_point() or t.dtype == torch.bool or t.is_complex():
        raise ShapeError(f"{name}: expected integer vertex indices, got dtype {t.dtype}")
    check_shape(t, name, ["N"], dims=None if n is None else {"N": n})
    t = t.long()
    size = t.numel()
    if size == 0:
        raise ShapeError(f"{name}: expected at least one vertex, got an empty permutation")
    lo, hi = int(t.min()), int(t.max())
    if lo < 0 or hi >= size:
        raise ParameterError(f"{name}: indices must lie in [0, {size}), got range [{lo}, {hi}]")
    if torch.bincount(t, minlength=size).max() != 1:
        raise ParameterError(f"{name}: not a permutation (some vertices are nobody's partner)")
    bad = torch.nonzero(t[t] != torch.arange(size, device=t.device)).flatten()
    if bad.numel():
        i = int(bad[0])
        raise ParameterError(
            f"{name}: not an involution: sym[sym[{i}]] = {int(t[t[i]])}, expected {i} "
            f"({bad.numel()} vertices fail)"
        )
    return t


def symmetric_topology(sym: Any, vertices: Any = None) -> SymmetricTopology:
    """Split a symmetric permutation into left / self / right index sets (thesis §5.1).

    Which member of a pair is "left": when ``vertices`` (a reference mesh, (N, 3), millimetres, in
    the library frame where x points to the subject's left) is given, the member with the larger
    x; otherwise the member with the smaller index. Pairs are listed in ascending order of their
    left index. The choice fixes the layout of the reduced representation, so a model stores its
    topology rather than recomputing it.

    Args:
        sym: (N,) int64 permutation with ``sym[sym[i]] == i``.
        vertices: optional (N, 3) reference mesh used to choose the left side.

    Returns:
        A :class:`SymmetricTopology`.

    Example:
        >>> topo = symmetric_topology(torch.tensor([2, 1, 0]))
        >>> topo.left, topo.self_, topo.right
        (tensor([0]), tensor([1]), tensor([2]))
    """
    if isinstance(sym, SymmetricTopology):
        return sym
    s = check_symmetry(sym)
    idx = torch.arange(s.numel(), device=s.device)
    self_ = idx[s == idx]
    first = idx[s > idx]  # one member of every pair, by index order
    partner = s[first]
    if vertices is not None:
        v, batched = check_points(vertices, "vertices", dims=(3,))
        if batched and v.shape[0] != 1:
            raise ShapeError(
                f"vertices: expected one reference mesh (N, 3), got shape {tuple(v.shape)}"
            )
        v = v[0]
        if v.shape[0] != s.numel():
            raise ShapeError(
                f"vertices: expected {s.numel()} vertices to match sym, got {v.shape[0]}"
            )
        swap = (v[first, 0] < v[partner, 0]).to(s.device)
        first, partner = torch.where(swap, partner, first), torch.where(swap, first, partner)
        order = torch.argsort(first)
        first, partner = first[order], partner[order]
    return SymmetricTopology(s, first, self_, partner)


def symmetry_index_sets(
    sym: Any, vertices: Any = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The (left, self, right) index tensors of a symmetric permutation, ``sym[left] == right``.

    See :func:`symmetric_topology` for how the left side is chosen. Returns int64 tensors of
    shapes (M,), (S,), (M,) with N = 2M + S.
    """
    topo = symmetric_topology(sym, vertices)
    return topo.left, topo.self_, topo.right


def reduced_size(sym: Any) -> int:
    """Length 3M + 2S of the reduced representation for the (N,) permutation ``sym``."""
    return symmetric_topology(sym).reduced_size


def _flip(like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(_FLIP, dtype=like.dtype, device=like.device)


def _topology_for(sym: Any, n: int) -> SymmetricTopology:
    topo = symmetric_topology(sym)
    if topo.n_vertices != n:
        raise ShapeError(f"sym: has {topo.n_vertices} entries but the mesh has {n} vertices")
    return topo


def reflect(vertices: Any, sym: Any) -> torch.Tensor:
    """Mirror a mesh about x = 0 and relabel with ``sym``: ``out[i] = F · vertices[sym[i]]``.

    The result is the mirror image in the same topology (vertex i of the output lies where the
    mirror of vertex i's partner lies); an exactly symmetric mesh is its own reflection.

    Args:
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres.
        sym: (N,) permutation or a :class:`SymmetricTopology`.

    Returns:
        Tensor of the input's shape.
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    topo = _topology_for(sym, v.shape[1])
    out = v[:, topo.sym.to(v.device)] * _flip(v)
    return out if batched else out[0]


def symmetrise_average(vertices: Any, sym: Any) -> torch.Tensor:
    """Linear-averaging symmetrisation: each vertex averaged with its reflected partner.

    This is the orthogonal projection onto exactly symmetric meshes (self-symmetric vertices get
    x = 0) and equals ``from_reduced(to_reduced(vertices, sym), sym)``; it is the baseline that
    point-set symmetrisation (thesis §5.4.3, §5.5.4) improves on.

    Args:
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres, symmetry plane at x = 0.
        sym: (N,) permutation or a :class:`SymmetricTopology`.

    Returns:
        Tensor of the input's shape, exactly symmetric.
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    topo = _topology_for(sym, v.shape[1])
    out = 0.5 * (v + v[:, topo.sym.to(v.device)] * _flip(v))
    return out if batched else out[0]


def to_reduced(vertices: Any, sym: Any) -> torch.Tensor:
    """The reduced representation ``x_sym`` (B, 3M + 2S) of a mesh (thesis §5.1).

    For an exactly symmetric mesh this is the selection ``[S_left; S_self,yz] x``. For any other
    mesh it is the least-squares solution of ``T x_sym ≈ x``, i.e. the reduced form of
    :func:`symmetrise_average` (left vertices averaged with their mirrored partners, the y, z of
    self-symmetric vertices), so ``from_reduced(to_reduced(x))`` is the closest symmetric mesh in
    the Euclidean sense.

    Args:
        vertices: (B, N, 3) or (N, 3) float tensor, millimetres, symmetry plane at x = 0.
        sym: (N,) permutation or a :class:`SymmetricTopology` (fixes which side is left).

    Returns:
        (B, 3M + 2S) tensor, or (3M + 2S,) for unbatched input.
    """
    v, batched = check_points(vertices, "vertices", dims=(3,))
    topo = _topology_for(sym, v.shape[1])
    topo = topo.to(v.device)
    pairs = 0.5 * (v[:, topo.left] + v[:, topo.right] * _flip(v))
    self_yz = v[:, topo.self_, 1:]
    out = torch.cat([pairs.reshape(v.shape[0], -1), self_yz.reshape(v.shape[0], -1)], dim=1)
    return out if batched else out[0]


def from_reduced(x_sym: Any, sym: Any) -> torch.Tensor:
    """Rebuild the full, exactly symmetric mesh ``T x_sym`` (thesis eq. 5.1).

    Left vertices are copied, right vertices are their mirror images (x negated) and
    self-symmetric vertices get x = 0. Differentiable in ``x_sym``.

    Args:
        x_sym: (B, 3M + 2S) or (3M + 2S,) float tensor, millimetres.
        sym: (N,) permutation or a :class:`SymmetricTopology`.

    Returns:
        (B, N, 3) tensor, or (N, 3) for unbatched input.
    """
    x = as_tensor(x_sym, "x_sym")
    if not x.is_floating_point():
        x = x.to(torch.get_default_dtype())
    check_shape(x, "x_sym", ["B?", "R"])
    batched = x.dim() == 2
    x = x if batched else x.unsqueeze(0)
    topo = symmetric_topology(sym).to(x.device)
    m, s = topo.n_pairs, topo.n_self
    if x.shape[1] != 3 * m + 2 * s:
        raise ShapeError(
            f"x_sym: expected length 3M+2S = {3 * m + 2 * s} (M={m}, S={s}), got {x.shape[1]}"
        )
    b = x.shape[0]
    left = x[:, : 3 * m].reshape(b, m, 3)
    self_v = torch.cat([x.new_zeros(b, s, 1), x[:, 3 * m :].reshape(b, s, 2)], dim=2)
    # Scatter with index_copy so autograd flows back into x_sym.
    out = x.new_zeros(b, topo.n_vertices, 3)
    out = out.index_copy(1, topo.left, left)
    out = out.index_copy(1, topo.right, left * _flip(x))
    out = out.index_copy(1, topo.self_, self_v)
    return out if batched else out[0]
