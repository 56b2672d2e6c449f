"""The adaptive template: LB mesh editing towards a scan's landmarks (thesis §4.3.1).

After the global similarity alignment, the template's facial parts (eyes, nose, mouth, ears) are
still at the template's own proportions, not the subject's. Each part is aligned *rigidly* to
its own landmarks on the scan, and the whole template is then edited by the Laplacian system of
eq. 4.1,

    [ λ L  ]          [ λ L X_T ]
    [ S_fp ] X_bT  =  [  X_fp   ],

which moves the parts' vertices to their rigidly transformed positions and carries the rest of
the mesh along as rigidly as the Laplacian allows. The result is a starting shape for ICPD whose
parts already sit where the scan's are: fewer ICPD loops and a lower correspondence error
(thesis Fig. 4.12).

The thesis' second adaptation, :func:`posterior_template`, is the posterior mean of a
Gaussian-process deformation model given the landmark displacements (eq. 4.2-4.3): the template
plus the smoothest (in the kernel's sense) deformation that takes its landmarks to the scan's.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from torchcranio._checks import as_tensor, check_indices, check_point_set, check_shape
from torchcranio.errors import ParameterError
from torchcranio.registration.lb_projection import laplacian_editing

__all__ = [
    "ADAPT_METHODS",
    "DEFAULT_PARTS",
    "AdaptedTemplate",
    "adaptive_template",
    "adapt_method",
    "part_landmarks",
    "posterior_template",
]

# register()'s ``adapt`` values: True is the thesis' default ("lb"), False or None no adaptation.
ADAPT_METHODS = ("lb", "posterior")

# Facial parts of the thesis (Fig. 4.7) and the landmarks that place each of them. Parts whose
# region or landmarks a template lacks are skipped.
DEFAULT_PARTS: dict[str, tuple[str, ...]] = {
    "eyes": ("exocanthion_l", "exocanthion_r", "endocanthion_l", "endocanthion_r"),
    "nose": ("nasion", "pronasale", "subnasale", "alare_l", "alare_r"),
    "mouth": ("cheilion_l", "cheilion_r", "labiale_superius", "labiale_inferius"),
    "ear_l": ("superaurale_l", "subaurale_l", "tragion_l"),
    "ear_r": ("superaurale_r", "subaurale_r", "tragion_r"),
}


@dataclass
class AdaptedTemplate:
    """Result of :func:`adaptive_template`.

    Attributes:
        vertices: (V, 3) the adapted template X_bT, millimetres.
        transforms: part name → (R (3, 3), t (3,)), the rigid motion that aligned the part's
            template landmarks with the scan's (``p @ R.T + t``).
        parts: part name → (R,) int64 vertex ids that were constrained.
    """

    vertices: torch.Tensor
    transforms: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict)
    parts: dict[str, torch.Tensor] = field(default_factory=dict)


def part_landmarks(
    landmark_names: Sequence[str], parts: Mapping[str, Sequence[str]] | None = None
) -> dict[str, list[int]]:
    """For each part, the positions in ``landmark_names`` of the landmarks that place it.

    Args:
        landmark_names: the names of the landmarks, in the order of the landmark arrays.
        parts: part name → landmark names; default :data:`DEFAULT_PARTS`.

    Returns:
        part name → list of indices into ``landmark_names`` (parts with none are left out).
    """
    parts = DEFAULT_PARTS if parts is None else parts
    where = {n: i for i, n in enumerate(landmark_names)}
    out = {}
    for part, names in parts.items():
        ids = [where[n] for n in names if n in where]
        if ids:
            out[part] = ids
    return out


def _rigid(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotation and translation with ``dst ≈ src @ R.T + t``; translation only below 3 points."""
    if src.shape[0] < 3:
        return torch.eye(3, dtype=src.dtype), (dst - src).mean(0)
    from torchcranio.geometry.procrustes import procrustes

    R, _, t = procrustes(src, dst, scale=False)
    return R.to(src.dtype), t.to(src.dtype)


def adaptive_template(
    vertices: Any,
    triangles: Any,
    regions: Mapping[str, Any],
    landmark_ids: Any,
    scan_landmarks: Any,
    part_landmark_ids: Mapping[str, Sequence[int]],
    stiffness: float = 1.0,
) -> AdaptedTemplate:
    """Adapt a globally aligned template to a scan by LB mesh editing (thesis §4.3.1, eq. 4.1).

    Args:
        vertices: (V, 3) float tensor, millimetres, the template after the global similarity
            alignment to the scan (Algorithm 1, step 2).
        triangles: (F, 3) int64 triangles.
        regions: part name → (R,) int64 vertex ids of that part on the template (e.g. the
            synthetic template's ``.regions``).
        landmark_ids: (L,) int64 template vertex ids of the landmarks.
        scan_landmarks: (L, 3) float tensor, millimetres, the same landmarks on the scan.
        part_landmark_ids: part name → indices into the L landmarks that place the part (see
            :func:`part_landmarks`); parts missing from ``regions`` are skipped.
        stiffness: λ of eq. 4.1; small values move the parts onto their targets closely.

    Returns:
        :class:`AdaptedTemplate`; when no part can be placed its vertices are the input's.

    Example:
        >>> names = list(tpl.landmarks)
        >>> ids = [tpl.landmarks[n] for n in names]
        >>> scan_lm = torch.stack([scan.landmarks[n] for n in names])   # (L, 3)
        >>> idx = part_landmarks(names)
        >>> adapted = adaptive_template(v, f, tpl.regions, ids, scan_lm, idx, stiffness=1.0)
    """
    v = check_point_set(vertices, "vertices", dims=(3,))
    ids = check_indices(landmark_ids, v.shape[0], "landmark_ids")
    lm = as_tensor(scan_landmarks, "scan_landmarks", dtype=v.dtype)
    check_shape(lm, "scan_landmarks", ["L", 3], dims={"L": ids.numel()})
    handles, targets = [], []
    transforms: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
    parts: dict[str, torch.Tensor] = {}
    taken = torch.zeros(v.shape[0], dtype=torch.bool)
    for part, which in part_landmark_ids.items():
        if part not in regions:
            continue
        which_t = torch.as_tensor(list(which), dtype=torch.long)
        if which_t.numel() == 0:
            continue
        if int(which_t.min()) < 0 or int(which_t.max()) >= ids.numel():
            raise ParameterError(
                f"part_landmark_ids[{part!r}]: indices must lie in [0, {ids.numel()})"
            )
        region = check_indices(regions[part], v.shape[0], f"regions[{part!r}]")
        region = region[~taken[region]]  # a vertex belongs to the first part that claims it
        if region.numel() == 0:
            continue
        R, t = _rigid(v[ids[which_t]], lm[which_t])
        transforms[part] = (R, t)
        parts[part] = region
        taken[region] = True
        handles.append(region)
        targets.append(v[region] @ R.T + t)
    if not handles:
        return AdaptedTemplate(v.clone(), transforms, parts)
    out = laplacian_editing(
        v, triangles, torch.cat(handles), torch.cat(targets), stiffness=stiffness
    )
    return AdaptedTemplate(out, transforms, parts)


def adapt_method(adapt: Any) -> str | None:
    """register()'s ``adapt`` option as "lb", "posterior" or None (True ≡ "lb", False ≡ None).

    Raises:
        ParameterError: any other value.
    """
    if adapt is True:
        return "lb"
    if adapt is False or adapt is None:
        return None
    if isinstance(adapt, str) and adapt in ADAPT_METHODS:
        return adapt
    raise ParameterError(f"adapt: expected True, False, None, 'lb' or 'posterior', got {adapt!r}")


def posterior_template(
    vertices: Any,
    landmark_ids: Any,
    scan_landmarks: Any,
    regions: Mapping[str, Any] | None = None,
    kernel: Any = None,
    noise: float = 1.0,
) -> AdaptedTemplate:
    """Adapt a globally aligned template to a scan by a GP posterior (thesis §4.3.1, eq. 4.2-4.3).

    The deformation ``u`` of the template is a Gaussian process with the multi-scale,
    per-region kernel of :class:`~torchcranio.registration.gpmm.DeformationKernel`; the landmark
    displacements ``scan_landmarks - vertices[landmark_ids]`` are noisy observations of it, and
    the adapted template is ``vertices + E[u | landmarks]`` (exact, not low-rank).

    Args:
        vertices: (V, 3) float tensor, millimetres, the template after the global similarity
            alignment to the scan.
        landmark_ids: (L,) int64 template vertex ids of the landmarks.
        scan_landmarks: (L, 3) float tensor, millimetres, the same landmarks on the scan.
        regions: region name → vertex ids, for the kernel's per-region weights.
        kernel: a ``DeformationKernel``; None uses the default one.
        noise: landmark noise variance, mm² (1 mm² ≈ landmarks placed to about 1 mm).

    Returns:
        :class:`AdaptedTemplate` (no part transforms; ``parts`` is empty).

    Example:
        >>> names = list(scan.landmarks)
        >>> ids = torch.tensor([tpl.landmarks[n] for n in names])
        >>> scan_lm = torch.stack([scan.landmarks[n] for n in names])
        >>> adapted = posterior_template(v, ids, scan_lm, regions=tpl.regions)
        >>> adapted.vertices.shape, adapted.parts
        (torch.Size([1423, 3]), {})
    """
    from torchcranio.registration.gpmm import gp_regression

    v = check_point_set(vertices, "vertices", dims=(3,))
    ids = check_indices(landmark_ids, v.shape[0], "landmark_ids")
    lm = as_tensor(scan_landmarks, "scan_landmarks", dtype=v.dtype)
    check_shape(lm, "scan_landmarks", ["L", 3], dims={"L": ids.numel()})
    u = gp_regression(v, ids, lm - v[ids], kernel, regions, noise)
    return AdaptedTemplate(v + u)
