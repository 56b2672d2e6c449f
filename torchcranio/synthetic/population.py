"""Synthetic head populations with known generating factors.

Every head is the template plus a linear combination of named displacement fields (the *modes*),
followed by an age- and sex-dependent growth that is a smooth, spatially varying scaling about the
origin (the mid-point of the ear canals):

    x_i = G(age_i, sex_i) ∘ (template + Σ_k b_ik · D_k),   b_ik ~ N(0, 1)

* Growth (thesis §4.8.3, Headspace): from 0 to 20 years the cranium grows by about 19 % in length,
  the upper and middle face by about 33 % and the lower face by about 40 %, the face growing later
  than the cranium; little changes after about 20 years. Men are larger than women after puberty
  (Farkas 1994: head length 197 vs 188 mm, face height 121 vs 111 mm).
* Symmetric local modes: vault length, breadth and height, forehead slope, face height and width,
  eye spacing, nose size, projection and dorsum, lips, jaw width, chin projection, cheeks, ear
  height, depth and protrusion, head pitch and smooth small-scale detail.
* Asymmetric modes of known magnitude: head roll and yaw on the neck (the head–neck angle), a
  lateral nose bend and one-sided posterior vault flattening (positional plagiocephaly).

The displacement fields ``D_k`` are exposed (:attr:`Population.directions`, in the template frame,
millimetres per unit coefficient), so a test can check that a learnt model spans them; they are
built in :mod:`torchcranio.synthetic.head_fields`, whose names are importable from here too.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from torchcranio.errors import ParameterError
from torchcranio.structures import Mesh
from torchcranio.synthetic.albedo import AlbedoField, albedo_fields
from torchcranio.synthetic.head_fields import (
    MODE_SD_MM,
    _sigmoid,
    _weights,
    mode_fields,
    scaphocephaly_field,
)
from torchcranio.synthetic.template import HeadTemplate, head_template

__all__ = [
    "scaphocephaly_field",
    "Population",
    "population",
    "mode_fields",
    "growth_factors",
    "grow",
    "asymmetry_scale",
    "asymmetric_fraction",
    "scaphocephaly",
    "ClinicalPair",
    "MODE_SD_MM",
]


def growth_factors(age, sex) -> np.ndarray:
    """(n, 3) scale factors of the cranium, the upper/middle face and the lower face.

    Args:
        age: (n,) years.
        sex: (n,) 1 for male, 0 for female.

    Growth curves (thesis §4.8.3): the cranium reaches adult size fastest (time constant 4 years,
    newborn/adult length 1/1.19); the upper and middle face (time constant 7 years, 1/1.33) and the
    lower face (7.5 years, 1/1.40) grow more and later. After puberty (about 13 years) men are
    larger than women by ±2.4 % (cranium), ±4.3 % (face) and ±5 % (lower face).
    """
    a = np.asarray(age, float)[:, None]
    s = np.asarray(sex, float)[:, None] * 2.0 - 1.0
    base = 1.0 - np.array([0.16, 0.25, 0.29]) * np.exp(-a / np.array([4.0, 7.0, 7.5]))
    puberty = _sigmoid((a - 13.0) / 1.5)
    return base * (1.0 + s * np.array([0.024, 0.043, 0.05]) * puberty)


def grow(vertices: np.ndarray, weights: dict[str, np.ndarray], factors: np.ndarray) -> np.ndarray:
    """Apply growth: a smooth per-vertex scaling about the origin.

    vertices: (n, V, 3); factors: (n, 3) from :func:`growth_factors`.
    """
    # A partition of unity: lower face (and neck), upper/middle face, cranium.
    wl = weights["lower"]
    wf = (1.0 - wl) * weights["face"]
    wc = (1.0 - wl) * (1.0 - weights["face"])
    s = factors[:, 0:1] * wc + factors[:, 1:2] * wf + factors[:, 2:3] * wl  # (n, V)
    return vertices * s[:, :, None]


@dataclass
class Population:
    """A synthetic population in correspondence with a template.

    Attributes:
        vertices: (n, V, 3) float tensor, millimetres, template frame.
        triangles: (F, 3) int64, the template's triangles.
        age: (n,) float tensor, years.
        sex: (n,) int64 tensor, 1 male, 0 female.
        coeffs: (n, K) float tensor, the generating coefficients (units of SD).
        mode_names: K names, see :data:`MODE_SD_MM`.
        directions: (K, V, 3) float tensor, millimetres per unit coefficient, template frame
            (applied before growth).
        symmetric: (K,) bool tensor, which modes commute with the mirror.
        template: the :class:`HeadTemplate` used.
        albedo: (n, V, 3) each member's albedo (RGB in [0, 1]) at the template's vertices.
        albedo_fields: n continuous :class:`~torchcranio.synthetic.AlbedoField`, for ``scan``.
    """

    vertices: torch.Tensor
    triangles: torch.Tensor
    age: torch.Tensor
    sex: torch.Tensor
    coeffs: torch.Tensor
    mode_names: list[str]
    directions: torch.Tensor
    symmetric: torch.Tensor
    template: HeadTemplate
    albedo: torch.Tensor | None = None
    albedo_fields: list[AlbedoField] | None = None

    def __len__(self) -> int:
        """Return the number of subjects."""
        return int(self.vertices.shape[0])

    @property
    def landmarks(self) -> dict[str, int]:
        """The template's landmarks: name → vertex index (shared by every member)."""
        return dict(self.template.landmarks)

    @property
    def regions(self) -> dict[str, torch.Tensor]:
        """The template's regions: name → vertex indices."""
        return dict(self.template.regions)

    @property
    def sym(self) -> torch.Tensor:
        """(V,) the template's mirror permutation."""
        return self.template.sym

    def landmark_positions(self, names: list[str] | None = None) -> torch.Tensor:
        """(n, L, 3) positions of the named landmarks on every member (all when None)."""
        names = list(self.template.landmarks) if names is None else list(names)
        missing = [k for k in names if k not in self.template.landmarks]
        if missing:
            raise ParameterError(f"names: unknown landmarks {missing}")
        idx = torch.tensor([self.template.landmarks[k] for k in names], dtype=torch.long)
        return self.vertices[:, idx]

    @property
    def asymmetric_directions(self) -> torch.Tensor:
        """(A, V, 3) the asymmetric generating fields (head roll, yaw, nose bend, plagiocephaly)."""
        return self.directions[~self.symmetric]

    def mesh(self, i: int) -> Mesh:
        """Member ``i`` as a :class:`torchcranio.Mesh` with the template's landmarks and regions."""
        t = self.template
        col = None if self.albedo is None else self.albedo[i]
        return Mesh(self.vertices[i], t.triangles, dict(t.landmarks), dict(t.regions), t.sym, col)


def _check_range(value, name: str, lo: float, hi: float) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in value)
    except Exception as exc:
        raise ParameterError(f"{name}: expected a (low, high) pair, got {value!r}") from exc
    if not (lo <= a <= b <= hi):
        raise ParameterError(f"{name}: expected {lo} <= low <= high <= {hi}, got {value!r}")
    return a, b


def _age_quadrature(
    age_range: tuple[float, float], child_fraction: float, points: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Ages and weights (summing to 1) of the age distribution :func:`population` draws from."""
    lo, hi = age_range
    child_hi, adult_lo = min(hi, 18.0), max(lo, 18.0)
    p_child = 0.0 if lo >= 18.0 else 1.0 if hi <= 18.0 else float(child_fraction)
    ages, weights = [], []
    for a, b, p in ((lo, max(child_hi, lo), p_child), (adult_lo, max(hi, adult_lo), 1 - p_child)):
        if p <= 0:
            continue
        mid = a + (np.arange(points) + 0.5) * (b - a) / points
        ages.append(mid)
        weights.append(np.full(points, p / points))
    return np.concatenate(ages), np.concatenate(weights)


@functools.lru_cache(maxsize=32)
def _variance_parts(
    resolution: int, age_range: tuple[float, float], child_fraction: float, sex: int | None
) -> tuple[float, float]:
    """Expected symmetric and asymmetric total variance, mm², of a population.

    The asymmetric part per unit ``asymmetry``: growth of the template plus the modes, each scaled
    by the growth field.
    """
    t = head_template(resolution)
    names, d, symmetric = _cached_fields(resolution)
    weights = _cached_weights(resolution)
    ages, w_age = _age_quadrature(age_range, child_fraction)
    sexes = (0, 1) if sex is None else (int(sex),)
    a = np.concatenate([ages] * len(sexes))
    wa = np.concatenate([w_age / len(sexes)] * len(sexes))
    sx = np.concatenate([np.full(len(ages), s) for s in sexes])
    ones = np.ones((len(a), 1, 1))
    scale = grow(ones * np.ones((1, t.n_vertices, 1)), weights, growth_factors(a, sx))[..., 0]
    v = t.vertices.numpy()
    # Alignment (rigid Procrustes, or symmetry-plane alignment + SA-GPA) takes out what a rigid
    # motion of the whole head explains (head roll and yaw are largely such motions): measure
    # every field orthogonally to the six rigid-motion fields of the template.
    n = v.shape[0]
    rigid = [np.tile(np.eye(3)[i], (n, 1)) for i in range(3)]
    rigid += [np.cross(np.eye(3)[i], v - v.mean(0)) for i in range(3)]
    basis, _ = np.linalg.qr(np.stack([r.reshape(-1) for r in rigid], axis=1))  # (3V, 6)

    def free(x: np.ndarray) -> np.ndarray:  # (..., V, 3) minus its rigid part
        flat = x.reshape(-1, 3 * n)
        return (flat - (flat @ basis) @ basis.T).reshape(x.shape)

    grown = scale[:, :, None] * v[None]  # (Q, V, 3) the template at each age
    mean = np.einsum("q,qvd->vd", wa, grown)
    growth_var = float(np.einsum("q,qvd->", wa, free(grown - mean) ** 2))
    field_sq = (free(d) ** 2).sum(-1)  # (K, V)
    mode_var = np.einsum("q,qv,kv->k", wa, scale**2, field_sq)
    return growth_var + float(mode_var[symmetric].sum()), float(mode_var[~symmetric].sum())


def asymmetry_scale(
    fraction: float,
    resolution: int = 30,
    age_range: tuple[float, float] = (1.0, 90.0),
    child_fraction: float = 0.3,
    sex: int | None = None,
) -> float:
    """The ``asymmetry`` multiplier that makes the asymmetric modes ``fraction`` of the variance.

    The fraction is of the expected total variance of the generated heads that no rigid motion
    of the whole head explains (the part that survives alignment): growth of the template over
    the age distribution plus every mode's variance after growth, each field taken orthogonally
    to the six rigid-motion fields of the template. Exactly symmetric heads have fraction 0;
    the default (``asymmetry=1``) is :func:`asymmetric_fraction` (about 2 %).

    Args:
        fraction: in [0, 1).
        resolution: as for :func:`population`.
        age_range: as for :func:`population`.
        child_fraction: as for :func:`population`.
        sex: as for :func:`population`.
    """
    f = float(fraction)
    if not 0.0 <= f < 1.0:
        raise ParameterError(f"asymmetry_fraction: expected a value in [0, 1), got {fraction!r}")
    sym_var, asym_var = _variance_parts(resolution, tuple(age_range), child_fraction, sex)
    return math.sqrt(f * sym_var / ((1.0 - f) * asym_var))


def asymmetric_fraction(
    asymmetry: float = 1.0,
    resolution: int = 30,
    age_range: tuple[float, float] = (1.0, 90.0),
    child_fraction: float = 0.3,
    sex: int | None = None,
) -> float:
    """The asymmetric modes' expected share of a population's variance.

    See :func:`asymmetry_scale`, its inverse.
    """
    sym_var, asym_var = _variance_parts(resolution, tuple(age_range), child_fraction, sex)
    a = float(asymmetry) ** 2 * asym_var
    return a / (sym_var + a)


def population(
    n: int,
    seed: int = 0,
    resolution: int = 30,
    age_range: tuple[float, float] = (1.0, 90.0),
    child_fraction: float = 0.3,
    sex: int | None = None,
    asymmetry: float = 1.0,
    shape_scale: float = 1.0,
    dtype: torch.dtype = torch.float64,
    asymmetry_fraction: float | None = None,
) -> Population:
    """Generate ``n`` heads in correspondence with :func:`head_template`.

    Args:
        n: number of heads (≥ 1).
        seed: random seed (the same seed gives the same population).
        resolution: template resolution (see :func:`head_template`).
        age_range: (low, high) ages in years, within [0, 100]; ages are drawn uniformly over the
            children's part (below 18) with probability ``child_fraction`` and over the adults'
            part otherwise.
        child_fraction: in [0, 1].
        sex: None for a random 50/50 mix, or 1 (male) / 0 (female) for everybody.
        asymmetry: multiplier of the asymmetric modes' standard deviations (0 gives exactly
            symmetric heads).
        shape_scale: multiplier of all modes' standard deviations.
        dtype: floating dtype of the returned tensors.
        asymmetry_fraction: instead of ``asymmetry``, the asymmetric modes' share of the
            population's variance, in [0, 1) (e.g. 0.01, 0.05, 0.10; see
            :func:`asymmetry_scale`). The default multiplier gives about 2 %.

    Returns:
        :class:`Population`.

    Example:
        >>> pop = population(4, seed=1, resolution=12)
        >>> pop.vertices.shape[0], pop.coeffs.shape[1] == len(pop.mode_names)
        (4, True)
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ParameterError(f"n: expected a positive integer, got {n!r}")
    lo, hi = _check_range(age_range, "age_range", 0.0, 100.0)
    if not 0.0 <= float(child_fraction) <= 1.0:
        raise ParameterError(f"child_fraction: expected a value in [0, 1], got {child_fraction}")
    if sex not in (None, 0, 1):
        raise ParameterError(f"sex: expected None, 0 or 1, got {sex!r}")
    for name, val in (("asymmetry", asymmetry), ("shape_scale", shape_scale)):
        if not (math.isfinite(float(val)) and float(val) >= 0):
            raise ParameterError(f"{name}: expected a finite value >= 0, got {val!r}")
    if asymmetry_fraction is not None:
        if asymmetry != 1.0:
            raise ParameterError("asymmetry_fraction: give it or asymmetry, not both")
        asymmetry = asymmetry_scale(asymmetry_fraction, resolution, (lo, hi), child_fraction, sex)
    t = head_template(resolution)
    names, d, symmetric = _cached_fields(resolution)
    rng = np.random.default_rng(seed)
    # Ages: children and adults in the requested range.
    child_hi, adult_lo = min(hi, 18.0), max(lo, 18.0)
    is_child = rng.random(n) < child_fraction
    if lo >= 18.0:
        is_child[:] = False
    if hi <= 18.0:
        is_child[:] = True
    age = np.where(
        is_child, rng.uniform(lo, max(child_hi, lo), n), rng.uniform(adult_lo, max(hi, adult_lo), n)
    )
    sexes = rng.integers(0, 2, n) if sex is None else np.full(n, int(sex))
    coeffs = rng.standard_normal((n, len(names)))
    scale = np.where(symmetric, 1.0, float(asymmetry)) * float(shape_scale)
    b = coeffs * scale
    shapes = t.vertices.numpy()[None] + np.einsum("nk,kvd->nvd", b, d)
    shapes = grow(shapes, _cached_weights(resolution), growth_factors(age, sexes))
    fields = albedo_fields(t, n, seed=seed, age=age)
    albedo = np.stack([field(t.vertices.numpy()) for field in fields])
    return Population(
        vertices=torch.from_numpy(shapes).to(dtype),
        triangles=t.triangles.clone(),
        age=torch.from_numpy(age).to(dtype),
        sex=torch.from_numpy(sexes.astype(np.int64)),
        coeffs=torch.from_numpy(coeffs).to(dtype),
        mode_names=names,
        directions=torch.from_numpy(d * scale[:, None, None]).to(dtype),
        symmetric=torch.from_numpy(symmetric),
        template=t,
        albedo=torch.from_numpy(albedo).to(dtype),
        albedo_fields=fields,
    )


_FIELD_CACHE: dict[int, tuple[list[str], np.ndarray, np.ndarray]] = {}
_WEIGHT_CACHE: dict[int, dict[str, np.ndarray]] = {}


def _cached_fields(resolution: int):
    if resolution not in _FIELD_CACHE:
        _FIELD_CACHE[resolution] = mode_fields(head_template(resolution))
    names, d, s = _FIELD_CACHE[resolution]
    return list(names), d, s


def _cached_weights(resolution: int) -> dict[str, np.ndarray]:
    if resolution not in _WEIGHT_CACHE:
        _WEIGHT_CACHE[resolution] = _weights(head_template(resolution).vertices.numpy())
    return _WEIGHT_CACHE[resolution]


@dataclass
class ClinicalPair:
    """Pre- and post-correction heads of the same synthetic patients.

    Attributes:
        pre: :class:`Population` before correction (the condition at ``severity``).
        post: :class:`Population` after correction (the same subjects, residual severity).
        severity: (n,) pre-operative severity (1 = typical).
        residual: (n,) post-operative severity.
        field: (V, 3) the condition's displacement at severity 1, millimetres, template frame.
    """

    pre: Population
    post: Population
    severity: torch.Tensor
    residual: torch.Tensor
    field: torch.Tensor


def scaphocephaly(
    n: int,
    seed: int = 0,
    resolution: int = 30,
    age_range: tuple[float, float] = (1.0, 4.0),
    correction: tuple[float, float] = (0.15, 0.35),
    dtype: torch.dtype = torch.float64,
) -> ClinicalPair:
    """Synthetic scaphocephaly patients (long, narrow vault) and their corrected counterparts.

    Each patient is a population member (same covariates and shape coefficients before and after)
    plus ``severity`` times :func:`scaphocephaly_field` (severity ~ U(0.7, 1.3)) before correction
    and ``severity × U(correction)`` after it. The field is added before growth, like the modes.

    Returns:
        :class:`ClinicalPair`.
    """
    lo, hi = _check_range(correction, "correction", 0.0, 1.0)
    base = population(n, seed=seed, resolution=resolution, age_range=age_range, dtype=dtype)
    rng = np.random.default_rng([seed, 7])
    severity = rng.uniform(0.7, 1.3, n)
    residual = severity * rng.uniform(lo, hi, n)
    t = base.template
    field = scaphocephaly_field(t)
    factors = growth_factors(base.age.double().numpy(), base.sex.numpy())
    weights = _cached_weights(resolution)
    # Regrow from the pre-growth shapes so that the condition is added in the template frame.
    d = base.directions.double().numpy()
    pre_growth = t.vertices.numpy()[None] + np.einsum(
        "nk,kvd->nvd", base.coeffs.double().numpy(), d
    )
    pre = grow(pre_growth + severity[:, None, None] * field, weights, factors)
    post = grow(pre_growth + residual[:, None, None] * field, weights, factors)

    def _with(vertices: np.ndarray) -> Population:
        return replace(base, vertices=torch.from_numpy(vertices).to(dtype))

    return ClinicalPair(
        pre=_with(pre),
        post=_with(post),
        severity=torch.from_numpy(severity).to(dtype),
        residual=torch.from_numpy(residual).to(dtype),
        field=torch.from_numpy(field).to(dtype),
    )
