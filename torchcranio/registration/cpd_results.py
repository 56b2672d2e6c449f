"""The results of Coherent Point Drift: the recovered motions and how they move other points.

Each result holds one pair's motion, or B pairs' with a leading B axis on every field, in the
caller's units; ``transform`` applies it to any points (pycpd issue 86), batched like the result.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from torchcranio._checks import check_points
from torchcranio.registration.cpd_kernel import kernel_matmul_batched

__all__ = ["RigidResult", "AffineResult", "NonrigidResult"]


def _unbatch(x: torch.Tensor, batched: bool) -> torch.Tensor:
    return x if batched else x[0]


def _points_for(result_batched: bool, points: Any, ref: torch.Tensor):
    pts, pb = check_points(points, "points", dims=(ref.shape[-1],), dtype=ref.dtype, min_points=0)
    return pts.to(ref.device), (result_batched or pb)


@dataclass
class RigidResult:
    """A rigid or similarity CPD result, ``points = s · source @ Rᵀ + t``.

    Attributes (batched inputs give a leading B axis on each):
        points: (M, D) transformed source, caller's units.
        R: (D, D) rotation (det +1). s: scalar scale (1 when ``scale=False``). t: (D,) translation.
        sigma2: final GMM variance, caller's units squared.
        iterations: EM iterations run. converged: whether the tolerance was met.
    """

    points: torch.Tensor
    R: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    sigma2: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor

    def transform(self, points: Any) -> torch.Tensor:
        """Apply the motion to other points: (P, D) or (B, P, D) → same layout (B when batched)."""
        batched = self.R.dim() == 3
        pts, out_b = _points_for(batched, points, self.R)
        r = self.R if batched else self.R[None]
        s = self.s.reshape(-1, 1, 1)
        t = self.t.reshape(-1, 1, self.R.shape[-1])
        return _unbatch(s * pts @ r.transpose(-1, -2) + t, out_b)


@dataclass
class AffineResult:
    """An affine CPD result, ``points = source @ Bᵀ + t``.

    Attributes (batched inputs give a leading B axis on each):
        points: (M, D) transformed source. B: (D, D) linear part. t: (D,) translation.
        sigma2, iterations, converged: as for :class:`RigidResult`.
    """

    points: torch.Tensor
    B: torch.Tensor
    t: torch.Tensor
    sigma2: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor

    def transform(self, points: Any) -> torch.Tensor:
        """Apply the affine map to other points: (P, D) or (B, P, D)."""
        batched = self.B.dim() == 3
        pts, out_b = _points_for(batched, points, self.B)
        b = self.B if batched else self.B[None]
        t = self.t.reshape(-1, 1, self.B.shape[-1])
        return _unbatch(pts @ b.transpose(-1, -2) + t, out_b)


@dataclass
class NonrigidResult:
    """A non-rigid CPD result: the displacement field of a Gaussian kernel, in caller's units.

    ``transform(z) = s · z + t + Σ_j exp(−‖z − support_j‖² / 2 width²) · W_j``: the similarity
    ``(s, t)`` is the one between the two normalisations, ``support`` the kernel centres (the
    source points, or the Nyström landmarks of a low-rank run), ``W`` their coefficients.

    Attributes (batched inputs give a leading B axis on each):
        points: (M, D) transformed source. W: (S, D) coefficients, target units.
        support: (S, D) kernel centres, source units. width: kernel width β in source units.
        s: scalar, t: (D,): the similarity part. sigma2, iterations, converged: as for rigid.
    """

    points: torch.Tensor
    W: torch.Tensor
    support: torch.Tensor
    width: torch.Tensor
    s: torch.Tensor
    t: torch.Tensor
    sigma2: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor

    def transform(self, points: Any) -> torch.Tensor:
        """Apply the similarity and the kernel field to other points: (P, D) or (B, P, D)."""
        batched = self.W.dim() == 3
        d = self.W.shape[-1]
        pts, out_b = _points_for(batched, points, self.W)
        w = self.W if batched else self.W[None]
        sup = self.support if batched else self.support[None]
        n_batch = max(pts.shape[0], w.shape[0])
        pts = pts.expand(n_batch, -1, -1)
        w, sup = w.expand(n_batch, -1, -1), sup.expand(n_batch, -1, -1)
        width = self.width.reshape(-1).expand(n_batch)
        s = self.s.reshape(-1, 1, 1).expand(n_batch, 1, 1)
        t = self.t.reshape(-1, 1, d).expand(n_batch, 1, d)
        # Centre before the kernel so the exponent's expansion keeps its precision.
        c = sup.mean(1, keepdim=True)
        field = kernel_matmul_batched(pts - c, sup - c, w, width)
        return _unbatch(s * pts + t + field, out_b)
