"""Merging an ear model into a head model (thesis §6.2), as one linear model.

1. **Joint template** (§6.2.1, :mod:`torchcranio.building.joint_template`): the head's ear
   regions cut out, the ear mean placed on each hole and stitched to it by the strip of
   triangles that bends least; the hole's loop is the ring of seam vertices shared by the ear
   part and the head part (eq. 6.6).
2. **Per sample** (§6.2.2-6.2.3, :mod:`torchcranio.building.seam_editing`): rigid alignment of
   the ear (closed-form fit of the seam ring, or trimmed point-to-plane ICP,
   :mod:`torchcranio.building.ear_alignment`), then seam editing, eq. 6.7, and implicit fairing
   of a band around the seam (or one of the other :data:`MERGE_METHODS`).
3. **Linear model** (here): alignment and fairing are not linear in the coefficients, so the
   merged :class:`LinearModel` is the PCA of merged samples of random (head, ear) coefficient
   pairs; the number of samples doubles until fresh merged samples are reconstructed within
   ``generalisation_tol`` (0.1 mm) of the training samples. Both ears take the same ear
   coefficients (the merged model stays symmetric in its ears).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from torchcranio.building.ear_alignment import point_to_plane_icp
from torchcranio.building.joint_template import JointTemplate, joint_template
from torchcranio.building.pca import pca
from torchcranio.building.seam_editing import MERGE_METHODS, Merger
from torchcranio.errors import ModelError
from torchcranio.models.linear import LinearModel

__all__ = [
    "JointTemplate",
    "Merger",
    "MergeReport",
    "joint_template",
    "dihedral_angles",
    "point_to_plane_icp",
    "MERGE_METHODS",
    "merge_ear_model",
]


@dataclass
class MergeReport:
    """Measurements of a merge (millimetres, degrees).

    Attributes:
        seam_gap_mm: max distance between the ear part's ring and the head's seam after eq. 6.7.
        rigid_gap_mm: the same after the rigid alignment alone (smoothing-only merge).
        ear_change_mm: max displacement of ear vertices beyond 2 rings from the seam, merged
            against rigidly aligned.
        seam_dihedral_deg: 95th percentile of the dihedral angles on edges within 2 rings of
            the seam, merged; head_dihedral_deg: the same over the plain head's edges.
        rigid_dihedral_deg: seam band's 95th percentile after rigid alignment and fairing only.
        n_samples: merged samples behind the model. generalisation_mm, training_mm: mean vertex
            error of fresh and of training merged samples reconstructed by the model.
        seam_dihedral_percentiles: 50th, 95th and 99th percentiles of the seam band's dihedral
            angles over the measured merged samples; head_dihedral_percentiles: the same over
            all edges of the plain head mean.
        method, alignment: the merge (:data:`MERGE_METHODS`) and the rigid alignment used.
        rigid_gap_median_mm: median over samples of the per-sample max ring gap after the
            rigid alignment alone.
    """

    seam_gap_mm: float
    rigid_gap_mm: float
    ear_change_mm: float
    seam_dihedral_deg: float
    head_dihedral_deg: float
    rigid_dihedral_deg: float
    n_samples: int
    generalisation_mm: float
    training_mm: float
    seam_dihedral_percentiles: tuple[float, float, float] = (0.0, 0.0, 0.0)
    head_dihedral_percentiles: tuple[float, float, float] = (0.0, 0.0, 0.0)
    method: str = "seam"
    alignment: str = "ring"
    rigid_gap_median_mm: float = 0.0


def dihedral_angles(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (degrees) between the face normals at every interior edge, and the (E, 2) edges."""
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(v1 - v0, v2 - v0)
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-300)
    e = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    face = np.tile(np.arange(len(triangles)), 3)
    key = np.sort(e, 1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    k, fo = key[order], face[order]
    same = (k[1:] == k[:-1]).all(1)
    a, b = fo[:-1][same], fo[1:][same]
    cos = (n[a] * n[b]).sum(1).clip(-1.0, 1.0)
    return np.rad2deg(np.arccos(cos)), k[:-1][same]


def _band_angles(x: np.ndarray, f: np.ndarray, ring_distance: np.ndarray) -> np.ndarray:
    """Dihedral angles (degrees) of the edges within 2 rings of the seam."""
    ang, edges = dihedral_angles(x, f)
    return ang[(ring_distance[edges] <= 2).all(1)]


def merge_ear_model(
    head_model: LinearModel,
    ear_model: LinearModel,
    *,
    ear_region: Any,
    n_samples: int | None = None,
    max_samples: int = 4096,
    stiffness: float = 100.0,
    fairing: float = 0.5,
    band_rings: int = 2,
    edit_rings: int = 2,
    generalisation_tol: float = 0.1,
    seed: int = 0,
    return_report: bool = False,
    method: str = "seam",
    alignment: str = "ring",
) -> LinearModel | tuple[LinearModel, MergeReport]:
    """Merge an ear model into a head model (thesis §6.2): one linear model of the joint mesh.

    Args:
        head_model: a head :class:`LinearModel` with ``triangles`` and ``sym``.
        ear_model: a canonical right ear :class:`LinearModel` (a disc, with ``triangles``),
            e.g. ``build_ear_model(...).model``.
        ear_region: (Q,) head vertices of the **right** ear region, replaced by the ear
            (``head_template(...).regions["ear_r"]`` for the synthetic head).
        n_samples: merged samples for the PCA; default: start at 4 (K_head + K_ear) and double
            until fresh samples are reconstructed within ``generalisation_tol`` mm of the
            training samples (at most ``max_samples``).
        stiffness: λ of eq. 6.7.
        fairing: λ dt of the implicit fairing.
        band_rings: width, in rings of the seam, of the band that the fairing smooths.
        edit_rings: eq. 6.7 edits the ear within this many rings of the seam; the ear beyond is
            held at its rigid position (constraint rows of weight λ).
        max_samples: the cap on that doubling.
        generalisation_tol: the reconstruction error (mm) that stops the doubling.
        seed: random coefficient pairs.
        return_report: also return a :class:`MergeReport`.
        method: ``"seam"`` (eq. 6.7 then fairing, default), ``"smoothing"`` (rigid alignment
            then fairing) or ``"free_form"`` (Laplacian editing of the whole ear, ring
            constrained, then fairing); see :data:`MERGE_METHODS`.
        alignment: ``"ring"`` (default: the closed-form similarity of the seam ring, scale
            normalised to the template ear) or ``"icp"`` (then trimmed point-to-plane ICP of the
            ear onto the head's ear region, §6.2.2). On the synthetic heads the per-sample ICP
            is less consistent than the ring fit (larger rigid gaps, a less linear merged
            model; ``benchmarks/ear.py``), hence the default.

    Returns:
        The merged :class:`LinearModel` (joint triangles, ``sym``, head landmarks off the ears
        and the ear landmarks as ``<name>_r`` / ``<name>_l``), and the report if asked.
    """
    for m, name in ((head_model, "head_model"), (ear_model, "ear_model")):
        if not isinstance(m, LinearModel) or m.triangles is None or m.dim != 3:
            raise ModelError(f"{name}: expected a 3D LinearModel with triangles")
    if head_model.sym is None:
        raise ModelError("head_model: expected a symmetric topology (sym) to place both ears")
    hm = head_model.mean.detach().double().numpy()
    em = ear_model.mean.detach().double().numpy()
    hf = head_model.triangles.numpy()
    hs = head_model.sym.numpy()
    joint = joint_template(hm, hf, hs, ear_region, em, ear_model.triangles)
    merger = Merger(
        joint, hm, em, hf, hs, stiffness, fairing, band_rings, edit_rings, method, alignment
    )
    g = torch.Generator().manual_seed(int(seed))
    kh, ke = head_model.n_components, ear_model.n_components

    def draw(n: int) -> dict[str, np.ndarray]:
        ch = torch.randn(n, kh, generator=g, dtype=torch.float64)
        ce = torch.randn(n, ke, generator=g, dtype=torch.float64)
        with torch.no_grad():
            heads = head_model(ch.to(head_model.dtype)).double().numpy()
            ears = ear_model(ce.to(ear_model.dtype)).double().numpy()
        return merger.merge(heads, ears)

    def error(model: LinearModel, x: np.ndarray) -> float:
        # Orthogonal projection onto the model's span (orthonormal components).
        xt = torch.from_numpy(x).double()
        basis = model.components.detach().double().reshape(model.n_components, -1)
        d = (xt - model.mean.detach().double()).reshape(len(x), -1)
        rec = (d @ basis.T) @ basis
        return float((rec - d).reshape(xt.shape).norm(dim=-1).mean())

    n = int(n_samples) if n_samples is not None else 4 * (kh + ke)
    fresh = draw(64)
    while True:
        train = draw(n)
        res = pca(torch.from_numpy(train["merged"]))
        model = _merged_model(res, joint, head_model, ear_model, n)
        gen, tr = error(model, fresh["merged"]), error(model, train["merged"])
        if n_samples is not None or gen - tr <= generalisation_tol or 2 * n > max_samples:
            break
        n *= 2
    model.metadata.update({"generalisation_mm": gen, "training_mm": tr})
    if not return_report:
        return model
    ring = merger.ring_distance
    ear_far = np.concatenate([joint.ear_ids["right"].numpy(), joint.ear_ids["left"].numpy()])
    ear_far = ear_far[ring[ear_far] > 2]
    f = joint.triangles.numpy()
    k = min(16, n)
    head_mean = head_model(torch.zeros(1, kh, dtype=head_model.dtype)).double().numpy()[0]
    head_all = dihedral_angles(head_mean, hf)[0]
    band = np.concatenate([_band_angles(x, f, ring) for x in train["merged"][:k]])
    rigid_band = [_band_angles(x, f, ring) for x in merger.fair(train["rigid"][:k])]
    q = (50, 95, 99)
    report = MergeReport(
        seam_gap_mm=float(train["gap"].max()),
        rigid_gap_mm=float(train["rigid_gap"].max()),
        ear_change_mm=float(
            np.linalg.norm(train["merged"][:, ear_far] - train["rigid"][:, ear_far], axis=-1).max()
        ),
        seam_dihedral_deg=float(np.percentile(band, 95)),
        head_dihedral_deg=float(np.percentile(head_all, 95)),
        rigid_dihedral_deg=float(np.percentile(np.concatenate(rigid_band), 95)),
        n_samples=n,
        generalisation_mm=gen,
        training_mm=tr,
        seam_dihedral_percentiles=tuple(float(v) for v in np.percentile(band, q)),
        head_dihedral_percentiles=tuple(float(v) for v in np.percentile(head_all, q)),
        method=method,
        alignment=alignment,
        rigid_gap_median_mm=float(np.median(train["rigid_gap"].max(-1))),
    )
    return model, report


def _merged_model(
    res: Any, joint: JointTemplate, head: LinearModel, ear: LinearModel, n: int
) -> LinearModel:
    kept = {int(h): i for i, h in enumerate(joint.head_ids.tolist())}
    landmarks = {name: kept[v] for name, v in head.landmarks.items() if v in kept}
    for side, tag in (("right", "_r"), ("left", "_l")):
        ids = joint.ear_ids[side]
        for name, v in ear.landmarks.items():
            landmarks[f"ear_{name}{tag}"] = int(ids[v])
    meta = {
        "kind": "merged head and ears",
        "n_samples": n,
        "ear_landmark_ids": {
            side: [int(joint.ear_ids[side][i]) for i in ear.metadata.get("landmark_ids", [])]
            for side in ("right", "left")
        },
    }
    return LinearModel(
        res.mean,
        res.components,
        res.stddev,
        triangles=joint.triangles,
        landmarks=landmarks,
        metadata=meta,
        sym=joint.sym,
        dtype=head.dtype,
    )
