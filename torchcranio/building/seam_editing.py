"""The per-sample merge of an ear into a head (thesis §6.2.2-6.2.3), on the joint template.

A head sample and a (canonical right) ear sample. The sample's seam ring corresponds vertex to
vertex with the template's, so the default alignment (``alignment="ring"``) is the closed-form
similarity (Umeyama) of the template ring onto it, applied to the template placement, with the
ear's scale normalised to the template ear; ``alignment="icp"`` refines that by the thesis'
trimmed point-to-plane ICP of the ear onto the head's ear region
(:func:`~torchcranio.building.ear_alignment.point_to_plane_icp`). The ring's rest position moves
with the ear. Then one of :data:`MERGE_METHODS`; the default (``"seam"``) is seam editing,
eq. 6.7: ``[L ; λ S_pf] X = [L X_ear ; λ S_pf X_head]`` (λ on the constraint rows) pulls the ear
part's ring onto the head's, editing the ear within ``edit_rings`` of the seam (a region of
interest; the ear beyond is held by constraint rows of the same λ); then implicit fairing
(Desbrun et al. 1999), ``(I − λ dt L) X' = X`` on a band of rings around the seam with the rest
fixed (``L`` the umbrella Laplacian, negative semi-definite).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import torch

from torchcranio.building.ear_alignment import point_to_plane_icp
from torchcranio.building.joint_template import JointTemplate, _mirror, _rms
from torchcranio.errors import ParameterError
from torchcranio.geometry import SparseLeastSquares, cotangent_laplacian, uniform_laplacian
from torchcranio.geometry.normals import vertex_normals
from torchcranio.geometry.procrustes import procrustes

__all__ = ["MERGE_METHODS", "ALIGNMENTS", "Merger"]


def _to_scipy(m: torch.Tensor) -> sp.csr_matrix:
    m = m.coalesce()
    i = m.indices().numpy()
    return sp.csr_matrix((m.values().double().numpy(), (i[0], i[1])), shape=tuple(m.shape))


def _rings(triangles: np.ndarray, n: int, seeds: np.ndarray, depth: int) -> np.ndarray:
    """(n,) edge-ring distance from the ``seeds`` vertices (inf beyond ``depth``)."""
    rows = np.concatenate([triangles[:, 0], triangles[:, 1], triangles[:, 2]])
    cols = np.concatenate([triangles[:, 1], triangles[:, 2], triangles[:, 0]])
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    adj = ((adj + adj.T) > 0).astype(np.float64)
    dist = np.full(n, np.inf)
    reached = np.zeros(n, bool)
    reached[seeds] = True
    dist[seeds] = 0
    for r in range(1, depth + 1):
        grown = (np.asarray(adj @ reached.astype(np.float64)).ravel() > 0) & ~reached
        dist[grown] = r
        reached |= grown
    return dist


MERGE_METHODS: tuple[str, ...] = ("seam", "smoothing", "free_form")
"""The merges of :func:`merge_ear_model` (thesis §6.2.3 and Fig. 6.13):

- ``"seam"``: eq. 6.7 seam editing (the ear within ``edit_rings`` of the seam is edited, the
  rest is held), then implicit fairing of the seam band (the method of §6.2.3);
- ``"smoothing"``: the rigidly aligned ear, then the same fairing (Fig. 6.13 (3));
- ``"free_form"``: free-form Laplacian editing of the whole ear, only the seam ring
  constrained (Fig. 6.13 (4)), then the same fairing.
"""

ALIGNMENTS: tuple[str, ...] = ("icp", "ring")


class Merger:
    """The per-sample merge of §6.2.2-6.2.3 with its factorisations shared by every sample.

    Args:
        joint: the :class:`JointTemplate`.
        head_mean: (Vh, 3) head template the joint was made from.
        ear_mean: (Ne, 3) ear mean.
        head_triangles: (Fh, 3).
        head_sym: (Vh,).
        stiffness: λ of eq. 6.7 (on the constraint rows; large pulls the ring onto the head).
        fairing: λ dt of the implicit fairing.
        band_rings: rings around the seam that are faired.
        edit_rings: eq. 6.7 edits the ear within this many rings of the seam (``"seam"``).
        method: one of :data:`MERGE_METHODS`.
        alignment: ``"ring"`` (the closed-form similarity of the seam ring) or ``"icp"`` (then
            trimmed point-to-plane ICP of the ear onto the head's ear region, §6.2.2).
    """

    def __init__(
        self,
        joint: JointTemplate,
        head_mean: np.ndarray,
        ear_mean: np.ndarray,
        head_triangles: np.ndarray,
        head_sym: np.ndarray,
        stiffness: float = 100.0,
        fairing: float = 0.5,
        band_rings: int = 2,
        edit_rings: int = 2,
        method: str = "seam",
        alignment: str = "ring",
    ) -> None:
        if method not in MERGE_METHODS:
            raise ParameterError(f"method: expected one of {MERGE_METHODS}, got {method!r}")
        if alignment not in ALIGNMENTS:
            raise ParameterError(f"alignment: expected one of {ALIGNMENTS}, got {alignment!r}")
        self.method, self.alignment = method, alignment
        self.joint = joint
        self.head_triangles = torch.as_tensor(head_triangles)
        self.head_sym = np.asarray(head_sym)
        self.kept = joint.head_ids.numpy()
        self.seam = joint.seam_ids["right"].numpy()
        self.ring_template = head_mean[self.kept[self.seam]]
        self.loop_rms = _rms(ear_mean[joint.ear_loop])
        self.loop_centre = ear_mean[joint.ear_loop].mean(0)
        self.n_ear = joint.ear_ids["right"].numel()
        part = joint.part_ids["right"]
        L = cotangent_laplacian(joint.vertices[part].double(), joint.part_triangles)
        ring_local = np.arange(self.n_ear, part.numel())
        n = joint.vertices.shape[0]
        f = joint.triangles.numpy()
        seams = np.concatenate([joint.seam_ids["right"].numpy(), joint.seam_ids["left"].numpy()])
        self.ring_distance = _rings(f, n, seams, max(band_rings, edit_rings) + 8)
        # The edit's region of interest: the ear within edit_rings of the seam; the rest of
        # the ear is held at its rigid position (constraint rows of the same weight λ). The
        # free-form edit constrains the ring only.
        far = np.flatnonzero(self.ring_distance[part.numpy()[: self.n_ear]] > edit_rings)
        self.held = far if method == "seam" else far[:0]
        ids = torch.from_numpy(np.concatenate([ring_local, self.held]))
        # eq. 6.7 puts λ on the constraint rows: [L; λS] has the solution of [L/λ; S].
        self.edit = SparseLeastSquares(L, ids, lam=1.0 / float(stiffness))
        free = np.flatnonzero(self.ring_distance <= band_rings)
        fixed = np.flatnonzero(~(self.ring_distance <= band_rings))
        Lu = _to_scipy(uniform_laplacian(joint.triangles, n, normalized=True))
        A = (sp.eye(n) - float(fairing) * Lu).tocsr()
        self.free, self.fixed = free, fixed
        self.A_ff = spla.splu(A[free][:, free].tocsc())
        self.A_fc = A[free][:, fixed]
        # ICP: a subset of ear vertices against the head's (cut) ear region.
        step = max(1, self.n_ear // 500)
        self.icp_points = np.arange(0, self.n_ear, step)
        self.icp_region = joint.head_region
        self.icp_trim = 0.8
        self.head_mean, self.ear_mean = head_mean, ear_mean
        self._offset: tuple[np.ndarray, np.ndarray] | None = None

    def _ring_placement(self, ears: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, ...]:
        """Closed-form placement of ears (B, Ne, 3) on heads (B, Vh, 3).

        Each ear is moved by the similarity of the template's seam ring onto the head's,
        scale normalised to the template ear. Returns the similarities ``s`` (B,), ``R``
        (B, 3, 3), ``t`` (B, 3) of the ears, the rings' rest positions (B, R, 3) (the
        template ring moved by the same ring similarity) and the rings' targets (B, R, 3).
        """
        j = self.joint
        s0, R0, t0 = j.placement["right"]
        loop = ears[:, j.ear_loop]
        rings = heads[:, self.kept[self.seam]]
        fit = procrustes(torch.from_numpy(self.ring_template)[None], torch.from_numpy(rings))
        Rr, sr, tr = fit.R.numpy(), fit.s.numpy(), fit.t.numpy()
        centred = loop - loop.mean(1, keepdims=True)
        s = sr * s0 * self.loop_rms / np.sqrt((centred**2).sum(-1).mean(-1))
        Rf = Rr @ R0
        # Centroid of the ear's boundary where the template's went, moved with the ring.
        c = sr[:, None] * (Rr @ (s0 * R0 @ self.loop_centre + t0)) + tr
        tf = c - s[:, None] * (Rf @ loop.mean(1)[..., None])[..., 0]
        # The ring's rest position follows the head's ring by the same similarity (the strip
        # takes up any difference of ear size).
        rest = sr[:, None, None] * self.ring_template @ Rr.transpose(0, 2, 1) + tr[:, None]
        return s, Rf, tf, rest, rings

    def place(self, ears: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rigid alignment (§6.2.2) of canonical right ears to the right ear holes of heads.

        The ear is scale-normalised to the head's ear (its boundary's size relative to the
        seam ring as in the template) and placed by the closed-form similarity of the seam
        ring. With ``alignment="icp"`` the placement is then refined by trimmed point-to-plane
        ICP of the ear onto the head's ear region (the head vertices the ear replaces); the
        template's own ICP offset is taken out first (in the ear's frame), so that the
        template ear on the template head stays where the joint template put it. The ring's
        rest position moves rigidly with the ear.

        Args:
            ears: (B, Ne, 3) canonical right ears.
            heads: (B, Vh, 3) heads.

        Returns:
            The ear parts (B, Ne + R, 3), ring included, and their ring targets (B, R, 3).
        """
        s, R, t, rests, targets = self._ring_placement(ears, heads)
        placed = s[:, None, None] * ears @ R.transpose(0, 2, 1) + t[:, None]
        if self.alignment == "icp":
            Rd, td = self._template_offset()
            Ri, ti = self._icp_raw(placed, heads)
            # x ↦ Ri (s R (Rd x + td) + t) + ti for the ear; for the ring, the same motion
            # written in the head frame: y ↦ Ri (s R (Rd (Rᵀ (y − t) / s) + td) + t) + ti.
            corrected = (ears @ Rd.T + td) * s[:, None, None] @ R.transpose(0, 2, 1) + t[:, None]
            placed = corrected @ Ri.transpose(0, 2, 1) + ti[:, None]
            local = ((rests - t[:, None]) @ R) / s[:, None, None]
            moved = (local @ Rd.T + td) * s[:, None, None] @ R.transpose(0, 2, 1) + t[:, None]
            rests = moved @ Ri.transpose(0, 2, 1) + ti[:, None]
        return np.concatenate([placed, rests], 1), targets

    def _template_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """The rigid motion undoing the template's own ICP fit, in the canonical ear frame.

        ``x ↦ Rd x + td`` is ``D = P0⁻¹ T0⁻¹ P0``: P0 the template placement, T0 the ICP fit
        of the placed template ear on the template head.
        """
        if self._offset is None:
            s0, R0, t0 = self.joint.placement["right"]
            tpl = s0 * self.ear_mean @ R0.T + t0
            RT, tT = (v[0] for v in self._icp_raw(tpl[None], self.head_mean[None]))
            Rd = R0.T @ RT.T @ R0
            td = R0.T @ (RT.T @ (t0 - tT) - t0) / s0
            self._offset = (Rd, td)
        return self._offset

    def _icp_raw(self, placed: np.ndarray, heads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trimmed point-to-plane ICP of placed ears (B, Ne, 3) onto the heads' ear regions.

        Returns ``R`` (B, 3, 3) and ``t`` (B, 3).
        """
        hv = torch.from_numpy(np.ascontiguousarray(heads))
        normals = vertex_normals(hv, self.head_triangles)
        reg = torch.from_numpy(self.icp_region)
        src = torch.from_numpy(np.ascontiguousarray(placed[:, self.icp_points]))
        return point_to_plane_icp(src, hv[:, reg], normals[:, reg], trim=self.icp_trim)

    def merge(self, heads: np.ndarray, ears: np.ndarray) -> dict[str, np.ndarray]:
        """Merge heads (B, Vh, 3) and canonical right ears (B, Ne, 3) into joint vertex sets.

        Returns ``{"merged", "edited", "rigid"}`` (B, V, 3) joint vertex sets (final, before
        fairing, rigid alignment only) and ``{"gap", "rigid_gap"}`` (2B, R) ring distances.
        """
        b = heads.shape[0]
        mirrored = _mirror(heads[:, self.head_sym])  # left side seen as a right side
        parts, targets = self.place(np.concatenate([ears, ears]), np.concatenate([heads, mirrored]))
        if self.method == "smoothing":
            edited = parts
        else:
            goal = np.concatenate([targets, parts[:, self.held]], 1)
            edited = self.edit.solve(torch.from_numpy(parts), torch.from_numpy(goal)).numpy()
        gap = np.linalg.norm(edited[:, self.n_ear :] - targets, axis=-1)  # (2B, R)
        j = self.joint
        out = np.empty((b, j.vertices.shape[0], 3))
        out[:, : len(self.kept)] = heads[:, self.kept]
        rigid = out.copy()
        for arr, src in ((out, edited), (rigid, parts)):
            arr[:, j.ear_ids["right"].numpy()] = src[:b, : self.n_ear]
            arr[:, j.ear_ids["left"].numpy()] = _mirror(src[b:, : self.n_ear])
        rigid_gap = np.linalg.norm(parts[:, self.n_ear :] - targets, axis=-1)
        return {
            "merged": self.fair(out),
            "edited": out,
            "rigid": rigid,
            "gap": gap,
            "rigid_gap": rigid_gap,
        }

    def fair(self, x: np.ndarray) -> np.ndarray:
        """Implicit fairing (Desbrun et al. 1999) of (B, V, 3) joint vertex sets on the band.

        ``(I − λ dt L) X' = X`` for the seam band's vertices, the others fixed.
        """
        b, n = x.shape[:2]
        cols = x.transpose(1, 0, 2).reshape(n, -1)
        out = cols.copy()
        out[self.free] = self.A_ff.solve(cols[self.free] - self.A_fc @ cols[self.fixed])
        return out.reshape(n, b, 3).transpose(1, 0, 2)
