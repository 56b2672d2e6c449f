"""A procedural skin albedo on the template head's surface, varying by subject.

The albedo is a function of the position on the *template* (the rest position of a surface
point, millimetres, template frame), so every subject's colour is in correspondence with the
template and a scan's true colour follows from its ground-truth correspondence. All features are
placed from the template's landmarks, so the field works at any template resolution:

- skin tone (light to dark) with a redness that reddens cheeks, nose tip and ears, and slightly
  paler hair-free skin on the scalp above the hairline;
- eyebrows: arcs above the eyes in the subject's hair colour;
- eyes: sclera and iris (with pupil) between the canthi;
- lips: the vermilion between the mouth corners, redder and darker than the skin;
- freckle-scale detail: spots of 0.6-1.6 mm radius over the face (more on fair skin) and a few
  moles anywhere, finer than the template's vertex spacing, so a per-vertex colour cannot hold
  them but a texture map can (thesis §4.5, Fig. 4.10).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["AlbedoField", "albedo_fields"]

# Skin tone palette, light to dark (linear RGB-ish reflectances in [0, 1]).
_SKIN = np.array([[0.96, 0.80, 0.70], [0.87, 0.67, 0.54], [0.68, 0.48, 0.35], [0.42, 0.28, 0.20]])
_HAIR = np.array(
    [
        [0.08, 0.06, 0.05],  # black
        [0.22, 0.14, 0.09],  # dark brown
        [0.40, 0.27, 0.16],  # brown
        [0.64, 0.50, 0.32],  # blond
        [0.52, 0.23, 0.11],  # red
        [0.58, 0.56, 0.53],  # grey
    ]
)
_IRIS = np.array(
    [
        [0.30, 0.18, 0.10],  # brown
        [0.45, 0.34, 0.16],  # hazel
        [0.30, 0.44, 0.26],  # green
        [0.33, 0.50, 0.72],  # blue
        [0.50, 0.55, 0.60],  # grey
    ]
)
_SCLERA = np.array([0.93, 0.91, 0.87])
_PUPIL = np.array([0.04, 0.04, 0.05])


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _gauss(p: np.ndarray, centre: np.ndarray, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((p - centre) ** 2).sum(-1) / sigma**2)


@dataclass
class AlbedoField:
    """One subject's albedo: call it on template-frame points.

    Attributes:
        skin: (3,) base skin colour. redness: cheek/nose/ear reddening in [0, 0.1].
        hair: (3,) eyebrow colour. brow_density: in [0, 1]. brow_width: half-height, mm.
        iris: (3,) iris colour. lip: (3,) vermilion colour.
        spots: (K, 3) template-frame centres of freckles and moles, mm.
        spot_radius: (K,) their radii, mm. spot_strength: (K,) their darkening in [0, 1].
        landmarks: name → (3,) template-frame landmark position, mm.
    """

    skin: np.ndarray
    redness: float
    hair: np.ndarray
    brow_density: float
    brow_width: float
    iris: np.ndarray
    lip: np.ndarray
    spots: np.ndarray
    spot_radius: np.ndarray
    spot_strength: np.ndarray
    landmarks: dict[str, np.ndarray]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """RGB albedo in [0, 1] at template-frame points.

        Args:
            points: (P, 3) float array, millimetres, template frame (rest positions).

        Returns:
            (P, 3) float64 array.
        """
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.empty_like(p)
        for start in range(0, len(p), 1 << 16):
            out[start : start + (1 << 16)] = self._colour(p[start : start + (1 << 16)])
        return out

    def _colour(self, p: np.ndarray) -> np.ndarray:
        lm = self.landmarks
        q = np.concatenate([np.abs(p[:, :1]), p[:, 1:]], axis=1)  # mirror onto the left side
        skin = np.broadcast_to(self.skin, p.shape).copy()
        red = np.array([0.02, -0.09, -0.07])
        cheek = 0.5 * (lm["exocanthion_l"] + lm["cheilion_l"]) + np.array([6.0, 0.0, -6.0])
        blush = _gauss(q, cheek, 16.0) + 0.8 * _gauss(q, lm["pronasale"], 9.0)
        blush = blush + 0.6 * _gauss(q, lm["tragion_l"] + np.array([6.0, 4.0, -8.0]), 20.0)
        skin += (self.redness / 0.1) * 0.6 * blush[:, None] * red * self.skin
        # Hair-free scalp above the hairline: a little paler and cooler.
        height = float(np.linalg.norm(lm["nasion"] - lm["gnathion"]))
        scalp = _smoothstep(0.0, 15.0, p[:, 1] - (lm["nasion"][1] + 0.55 * height))
        skin *= 1.0 + scalp[:, None] * np.array([0.03, 0.04, 0.06])
        skin = self._spots(p, skin)
        skin = self._brows(q, skin)
        skin = self._lips(q, skin)
        skin = self._eyes(q, skin)
        return np.clip(skin, 0.0, 1.0)

    def _spots(self, p: np.ndarray, skin: np.ndarray) -> np.ndarray:
        if len(self.spots) == 0:
            return skin
        k = min(4, len(self.spots))
        # Beyond 3.5 radii a spot adds under 0.3 %: the bounded query skips far points fast.
        reach = 3.5 * float(self.spot_radius.max())
        dist, idx = cKDTree(self.spots).query(p, k=k, distance_upper_bound=reach)
        dist, idx = dist.reshape(len(p), k), idx.reshape(len(p), k)
        near = idx < len(self.spots)
        idx = np.where(near, idx, 0)
        w = np.where(
            near,
            self.spot_strength[idx]
            * np.exp(-0.5 * (np.where(near, dist, 0.0) / self.spot_radius[idx]) ** 2),
            0.0,
        )
        dark = 1.0 - np.prod(1.0 - np.clip(w, 0.0, 0.95), axis=1)
        brown = skin * np.array([0.62, 0.45, 0.36])
        return skin + dark[:, None] * (brown - skin)

    def _brows(self, q: np.ndarray, skin: np.ndarray) -> np.ndarray:
        lm = self.landmarks
        inner, outer = lm["endocanthion_l"], lm["exocanthion_l"]
        x0, x1 = inner[0] - 3.0, outer[0] + 6.0
        t = (q[:, 0] - x0) / (x1 - x0)
        centre_y = 0.5 * (inner[1] + outer[1]) + 11.0 + 3.5 * np.sin(np.pi * np.clip(t, 0, 1))
        half = self.brow_width * (1.15 - 0.45 * np.clip(t, 0, 1))
        across = _smoothstep(1.0, 0.6, np.abs(q[:, 1] - centre_y) / half)
        along = _smoothstep(-0.08, 0.05, t) * _smoothstep(1.08, 0.92, t)
        front = _smoothstep(outer[2] - 14.0, outer[2] - 6.0, q[:, 2])
        a = self.brow_density * across * along * front
        return skin + a[:, None] * (self.hair - skin)

    def _lips(self, q: np.ndarray, skin: np.ndarray) -> np.ndarray:
        lm = self.landmarks
        top, bottom, corner = lm["labiale_superius"], lm["labiale_inferius"], lm["cheilion_l"]
        y_mid = 0.5 * (top[1] + bottom[1])
        half_w = max(corner[0], 5.0)
        h = np.where(q[:, 1] > y_mid, top[1] - y_mid + 2.5, y_mid - bottom[1] + 3.0)
        r = (q[:, 0] / half_w) ** 2 + ((q[:, 1] - y_mid) / h) ** 2
        front = _smoothstep(corner[2] - 10.0, corner[2] - 4.0, q[:, 2])
        a = _smoothstep(1.0, 0.8, r) * front
        return skin + a[:, None] * (self.lip - skin)

    def _eyes(self, q: np.ndarray, skin: np.ndarray) -> np.ndarray:
        lm = self.landmarks
        inner, outer = lm["endocanthion_l"], lm["exocanthion_l"]
        centre = 0.5 * (inner + outer)
        half_w = 0.5 * abs(outer[0] - inner[0])
        half_h = 0.36 * half_w
        dx, dy = q[:, 0] - centre[0], q[:, 1] - centre[1]
        front = _smoothstep(min(inner[2], outer[2]) - 8.0, min(inner[2], outer[2]) - 3.0, q[:, 2])
        opening = _smoothstep(1.0, 0.85, (dx / half_w) ** 2 + (dy / half_h) ** 2) * front
        eye = np.broadcast_to(_SCLERA, skin.shape).copy()
        r = np.hypot(dx, dy)
        iris_r = 0.42 * half_w
        iris = _smoothstep(iris_r, iris_r - 0.5, r)
        eye += iris[:, None] * (self.iris - eye)
        pupil = _smoothstep(0.4 * iris_r, 0.4 * iris_r - 0.4, r)
        eye += pupil[:, None] * (_PUPIL - eye)
        return skin + opening[:, None] * (eye - skin)


def _surface_samples(
    vertices: np.ndarray,
    triangles: np.ndarray,
    weight: np.ndarray,
    n: int,
    rng: np.random.Generator,
) -> np.ndarray:
    """Draw n random points on the triangles, drawn with probability ``weight`` (areas, masked)."""
    if n == 0 or weight.sum() <= 0:
        return np.zeros((0, 3))
    pick = rng.choice(len(triangles), size=n, p=weight / weight.sum())
    f = triangles
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    w = np.stack([1.0 - s, s * (1.0 - r2), s * r2], 1)
    return (vertices[f[pick]] * w[:, :, None]).sum(1)


def albedo_fields(
    template, n: int, seed: int = 0, age: np.ndarray | None = None
) -> list[AlbedoField]:
    """Draw ``n`` subjects' albedo fields on a template.

    Args:
        template: the :class:`~torchcranio.synthetic.HeadTemplate` (landmarks and surface).
        n: number of subjects.
        seed: random seed (a stream of its own: the shapes of a population do not change).
        age: (n,) ages in years (older subjects turn grey more often), or None.

    Returns:
        n :class:`AlbedoField` objects.
    """
    v = template.vertices.detach().cpu().double().numpy()
    f = template.triangles.cpu().numpy()
    landmarks = {name: v[i].copy() for name, i in template.landmarks.items()}
    centroid = v[f].mean(1)
    height = float(np.linalg.norm(landmarks["nasion"] - landmarks["gnathion"]))
    face = (
        (centroid[:, 2] > landmarks["tragion_l"][2] + 0.45 * height)
        & (centroid[:, 1] < landmarks["nasion"][1] + 0.45 * height)
        & (centroid[:, 1] > landmarks["gnathion"][1] + 0.1 * height)
    )
    area = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    face_area = np.where(face, area, 0.0)
    rng = np.random.default_rng([int(seed), 11])
    ages = np.full(n, 30.0) if age is None else np.asarray(age, float)
    out = []
    for i in range(n):
        tone = rng.random()
        pos = tone * (len(_SKIN) - 1)
        lo = min(int(pos), len(_SKIN) - 2)
        skin = _SKIN[lo] + (pos - lo) * (_SKIN[lo + 1] - _SKIN[lo])
        skin = skin * (1.0 + rng.normal(0.0, 0.02, 3))
        p_hair = np.array([1.0 + 3 * tone, 1.5 + tone, 1.2, 1.2 * (1 - tone), 0.5 * (1 - tone), 0])
        p_hair[5] = 3.0 * float(ages[i] > 55.0)
        hair = _HAIR[rng.choice(len(_HAIR), p=p_hair / p_hair.sum())]
        p_iris = np.array(
            [1.0 + 4 * tone, 1.0, 1.0 - 0.8 * tone, 1.2 * (1 - tone), 0.6 * (1 - tone)]
        )
        iris = _IRIS[rng.choice(len(_IRIS), p=p_iris / p_iris.sum())]
        lip = skin * np.array([0.86, 0.56, 0.58]) * (1.0 + rng.uniform(-0.05, 0.05))
        density = rng.random() ** 2 * (1.0 - 0.8 * tone)
        n_freckles = int(round(500 * density))
        n_moles = int(rng.poisson(2.0))
        freckles = _surface_samples(v, f, face_area, n_freckles, rng)
        moles = _surface_samples(v, f, area, n_moles, rng)
        spots = np.concatenate([freckles, moles])
        radius = np.concatenate([rng.uniform(0.6, 1.6, n_freckles), rng.uniform(1.2, 2.2, n_moles)])
        strength = np.concatenate(
            [rng.uniform(0.35, 0.8, n_freckles), rng.uniform(0.7, 0.95, n_moles)]
        )
        out.append(
            AlbedoField(
                skin=skin,
                redness=float(rng.uniform(0.0, 0.1)),
                hair=hair,
                brow_density=float(rng.uniform(0.6, 0.95)),
                brow_width=float(rng.uniform(2.2, 3.4)),
                iris=iris,
                lip=lip,
                spots=spots,
                spot_radius=radius,
                spot_strength=strength,
                landmarks=landmarks,
            )
        )
    return out
