"""The implicit field whose zero set is the procedural head (negative inside, millimetres).

The head is a smooth union of simple solids (cranium, mid-face, mandible, neck, nose, brow, lips,
chin, pinnae) minus smooth cavities (eye sockets, the mouth line, the conchae), in the library's
frame: x towards the subject's left, y up, z forward, origin midway between the ear canals.
Every solid is evaluated on ``|x|``, so the field is exactly mirror-symmetric. Distances are
approximate signed distances (ellipsoids after Quilez's bound), good enough for a surface that is
found by ray marching from a fixed centre (see :mod:`torchcranio.synthetic.template`).
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "head_field",
    "ear_coordinates",
    "ear_lift",
    "EAR_FRAME",
    "EYE",
    "MOUTH",
    "NOSE",
    "RAY_CENTRE",
]

# The centre of the rays along which the surface is sampled (synthetic/template.py), mm.
RAY_CENTRE = np.array([0.0, 0.0, -5.0])


def _ellipsoid(p: np.ndarray, c, a) -> np.ndarray:
    q = (p - np.asarray(c)) / np.asarray(a)
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / np.asarray(a), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)


def _round_cone(p: np.ndarray, a, b, ra: float, rb: float) -> np.ndarray:
    # Capsule whose radius varies linearly from ra at a to rb at b (a cheap bound).
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1) - (ra + (rb - ra) * t)


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    # Polynomial smooth minimum: a union with a fillet of about k millimetres.
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def _smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smin(-a, -b, k)


# The left pinna's local frame: centre, then unit axes (length: up and slightly back; breadth:
# backwards; normal: outwards), all in millimetres / unit vectors.
_TILT = np.deg2rad(15.0)
_FLARE = np.deg2rad(22.0)
EAR_FRAME = {
    "centre": np.array([76.0, 4.0, -14.0]),
    "up": np.array([0.0, np.cos(_TILT), -np.sin(_TILT)]),
}
_back = np.array([0.0, -np.sin(_TILT), -np.cos(_TILT)])
# The pinna stands off the scalp: its rear edge is further out (+x) than its front attachment.
EAR_FRAME["back"] = np.cos(_FLARE) * _back + np.sin(_FLARE) * np.array([1.0, 0.0, 0.0])
EAR_FRAME["out"] = np.cross(EAR_FRAME["back"], EAR_FRAME["up"])  # out of the head, about +x


# The ear's central ray and the in-plane axes normal to it (up, and backwards).
_EAR_DIST = float(np.linalg.norm(EAR_FRAME["centre"] - RAY_CENTRE))
_EAR_RAY = (EAR_FRAME["centre"] - RAY_CENTRE) / _EAR_DIST
_EAR_UP = EAR_FRAME["up"] - (EAR_FRAME["up"] @ _EAR_RAY) * _EAR_RAY
_EAR_UP /= np.linalg.norm(_EAR_UP)
_EAR_BACK = np.cross(_EAR_UP, _EAR_RAY)


def _polyline_distance(a: np.ndarray, b: np.ndarray, points) -> np.ndarray:
    """Distance from the planar points (a, b) to a polyline given as [(a0, b0), (a1, b1), ...]."""
    pts = np.asarray(points, float)
    best = np.full(np.shape(a), np.inf)
    for (a0, b0), (a1, b1) in zip(pts[:-1], pts[1:]):
        da, db = a1 - a0, b1 - b0
        t = np.clip(((a - a0) * da + (b - b0) * db) / (da * da + db * db), 0.0, 1.0)
        best = np.minimum(best, np.hypot(a - a0 - t * da, b - b0 - t * db))
    return best


def _ridge(a: np.ndarray, b: np.ndarray, points, width: float) -> np.ndarray:
    return np.exp(-((_polyline_distance(a, b, points) / width) ** 2))


def _bump(a: np.ndarray, b: np.ndarray, centre, radii) -> np.ndarray:
    return np.exp(-(((a - centre[0]) / radii[0]) ** 2 + ((b - centre[1]) / radii[1]) ** 2))


# The pinna in its own plane: a = up / half length, b = backwards (from the ear's centre line)
# / half breadth. Curves and features of the outer (lateral) surface, in those units.
_HALF_LEN, _HALF_BR, _BACK = 31.0, 17.0, 9.0
_ANTIHELIX = [(-0.42, 0.30), (-0.15, 0.52), (0.15, 0.55), (0.38, 0.42), (0.62, 0.10), (0.66, -0.25)]
_INFERIOR_CRUS = [(0.38, 0.42), (0.33, 0.05), (0.30, -0.42)]
_HELIX_CRUS = [(0.42, -0.88), (0.22, -0.62), (0.05, -0.35)]


def _pinna_height(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Height (mm) of the pinna's outer surface above the ear plane, inside its outline."""
    s = np.sqrt(a * a + b * b)
    # Helix: a rolled rim from the crus over the top and down the back, ending at the lobe.
    front = _sig((-b - 0.72) / 0.05) * _sig((0.3 - a) / 0.06)
    on = _sig((a + 0.52 + 0.25 * b) / 0.05) * (1.0 - front)
    h = 1.6 + 3.2 * np.exp(-(((s - 0.87) / 0.12) ** 2)) * on
    # Antihelix with its superior and inferior crura; the scapha and the triangular fossa stay low.
    crura = np.maximum(_ridge(a, b, _ANTIHELIX, 0.1), 0.85 * _ridge(a, b, _INFERIOR_CRUS, 0.08))
    h = h + 3.0 * crura
    # Concha: a flat-bottomed bowl, split into the cymba and the cavum by the crus of the helix.
    r2 = ((a + 0.12) / 0.34) ** 2 + ((b + 0.18) / 0.40) ** 2
    h = h - 7.5 * np.exp(-r2)
    h = h + 4.0 * _ridge(a, b, _HELIX_CRUS, 0.09) * _sig((a - 0.0) / 0.06)
    # Tragus in front of the cavum, antitragus behind the intertragic notch.
    h = h + 4.5 * _bump(a, b, (-0.15, -0.92), (0.16, 0.11))
    h = h + 3.2 * _bump(a, b, (-0.40, 0.22), (0.10, 0.16))
    # Lobe: soft, thick and without cartilage ridges.
    h = h + 2.6 * _bump(a, b, (-0.80, 0.05), (0.2, 0.5))
    return h


def ear_coordinates(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Left pinna coordinates of points p: (..., 3) millimetres, x already mirrored to |x|.

    Returns:
        (a, b, w, along): a up and b backwards in the pinna's plane (the outline is roughly the
        unit circle a² + b² = 1), w the height above the plane along the ray from
        :data:`RAY_CENTRE` (mm), and ``along`` the distance along the ear's central ray (the
        coordinates mean something only where it is positive).
    """
    # Features are placed along the rays from the casting centre (a radial height field over
    # the plane normal to the ear's central ray), so that every ray meets the pinna's outer
    # surface once and the mesh has no hidden walls.
    rel = p - RAY_CENTRE
    along = rel @ _EAR_RAY
    q = rel * (_EAR_DIST / np.maximum(along, 1e-6))[..., None] - _EAR_DIST * _EAR_RAY
    u, v = q @ _EAR_UP, q @ _EAR_BACK
    w = np.linalg.norm(rel, axis=-1) * (1.0 - _EAR_DIST / np.maximum(along, 1e-6))
    a = u / _HALF_LEN
    b = (v - _BACK) / (_HALF_BR * (1.0 + 0.18 * np.clip(a, -1.0, 1.0)))
    return a, b, w, along


def _ear(p: np.ndarray) -> np.ndarray:
    """Left pinna (evaluated on |x|) as a solid under a height field over the ear plane.

    The outer surface carries the helix, antihelix with both crura, scapha, triangular fossa,
    concha, crus of the helix, tragus, antitragus and lobe. Behind its outline the surface falls
    back to the scalp along a steep slope (the part of the cranial surface a ray from the head's
    centre can see), so that the head stays star-shaped about its ray-casting centre.
    """
    a, b, w, along = ear_coordinates(p)
    v = b * _HALF_BR * (1.0 + 0.18 * np.clip(a, -1.0, 1.0)) + _BACK
    s = np.sqrt(a * a + b * b)
    # The front attaches to the face along a gentle slope; the rim stands off behind.
    slope = np.where(b < -0.3, 0.8, 1.1)
    outside = np.maximum(s - 1.0, 0.0) * _HALF_BR
    height = _pinna_height(np.clip(a, -1.2, 1.2), np.clip(b, -1.2, 1.2)) - slope * outside
    # The flare: the rear of the pinna stands further off the head; the lobe hangs closer.
    height = height + np.tan(_FLARE) * np.clip(v, -_HALF_BR + _BACK, _HALF_BR + _BACK)
    height = height - 7.0 * _smoothstep(-(a + 0.2) / 0.8)
    # Bounded inwards and around, so that the solid stays under the scalp away from the ear.
    solid = np.maximum(np.maximum((w - height) / 1.4, -w - 40.0), (s - 2.2) * _HALF_BR)
    return np.where(along > 1.0, solid, 50.0)


def _sig(t: np.ndarray) -> np.ndarray:
    return 0.5 + 0.5 * np.tanh(0.5 * t)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# The mouth: stomion (the closed mouth line) at the midline, half its width (cheilion), and the
# heights of the vermilion from the mouth line to its border at the midline, millimetres.
MOUTH = {"stomion_y": -49.5, "half_width": 26.0, "upper": 8.0, "lower": 9.5}


def _mouth_lines(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Heights of the mouth line, upper and lower vermilion borders at |x|, and the taper."""
    s = x / MOUTH["half_width"]
    taper = np.sqrt(np.clip(1.0 - s * s, 0.0, 1.0))
    stomion = MOUTH["stomion_y"] + 1.5 * np.minimum(s, 1.0) ** 2
    # Cupid's bow: the upper border peaks over the philtral columns and dips at the midline.
    bow = 1.1 * np.exp(-(((x - 5.5) / 3.5) ** 2)) - 0.9 * np.exp(-((x / 2.5) ** 2))
    upper = stomion + MOUTH["upper"] * taper**0.8 + bow * taper
    lower = stomion - MOUTH["lower"] * taper**0.7
    return stomion, upper, lower, taper


def _lips(p: np.ndarray) -> np.ndarray:
    """Outward relief (mm) of the lips over the lower face at points p: (..., 3), x mirrored.

    A skin lip with a philtrum, a vermilion border with its white roll, a closed mouth line,
    the commissures and the mentolabial sulcus.
    """
    x, y = p[..., 0], p[..., 1]
    stomion, upper, lower, taper = _mouth_lines(x)
    up_h = np.maximum(upper - stomion, 0.6)
    lo_h = np.maximum(stomion - lower, 0.6)
    a_up, a_lo = 4.5 * taper**0.7, 4.8 * taper**0.7
    t_up = np.clip((y - stomion) / up_h, 0.0, 1.0)
    t_lo = np.clip((stomion - y) / lo_h, 0.0, 1.0)
    # Each vermilion rises smoothly from the mouth line (where the lips meet without a kink) to
    # its most prominent point near the border.
    h = np.where(y >= stomion, a_up * _smoothstep(1.4 * t_up), a_lo * _smoothstep(1.3 * t_lo))
    # The skin lips fall back from the borders: to the subnasale above, to the sulcus below.
    sn = -31.0
    above = _smoothstep((y - upper) / np.maximum(sn - upper, 1.0))
    h = np.where(y > upper, a_up * (1.0 - above), h)
    below = _smoothstep((lower - y) / 11.0)
    h = np.where(y < lower, a_lo * (1.0 - below), h)
    skin = np.exp(-((x / 27.0) ** 4))
    h = h + np.where(y > upper, 4.8 * skin * above * (1.0 - above), 0.0)  # skin lip fullness
    # White roll along both borders, the philtrum between its columns.
    roll = np.exp(-(((y - upper) / 1.0) ** 2)) + np.exp(-(((y - lower) / 1.0) ** 2))
    h = h + 0.6 * taper * roll
    philtrum = np.exp(-((x / 2.6) ** 2)) * _sig((y - upper) / 0.8) * _sig((sn - 2.0 - y) / 1.5)
    h = h - 0.9 * philtrum
    # The closed mouth line: a shallow crease between the lips, fading into the commissures.
    h = h - 1.5 * (0.35 + 0.65 * taper) * np.exp(-(((y - stomion) / 1.6) ** 2)) * _sig(
        (MOUTH["half_width"] + 1.5 - x) / 1.0
    )
    corner = ((x - MOUTH["half_width"]) / 3.5) ** 2 + ((y - stomion) / 3.0) ** 2
    h = h - 1.2 * np.exp(-corner)
    # Mentolabial sulcus: a soft groove between the lower lip and the chin.
    h = h - 1.8 * np.exp(-(((y - (lower - 9.0)) / 4.0) ** 2)) * np.exp(-((x / 22.0) ** 2))
    return h


# Eyes: the palpebral fissure from the inner (endocanthion) to the outer (exocanthion) corner.
EYE = {"inner": (16.3, 15.0), "outer": (44.7, 17.0), "open_up": 4.6, "open_down": 3.2}


def _eye_coords(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(r, q): position along the fissure in [-1, 1] and height above its chord (mm)."""
    (x0, y0), (x1, y1) = EYE["inner"], EYE["outer"]
    r = (2.0 * x - x0 - x1) / (x1 - x0)
    chord = y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return r, y - chord


def _lids(p: np.ndarray) -> np.ndarray:
    """Thickness (mm) of the eyelids over the eyeball at points p: (..., 3), x mirrored.

    Upper and lower lids with rounded margins around an almond-shaped fissure, and the upper
    lid's crease.
    """
    r, q = _eye_coords(p[..., 0], p[..., 1])
    open_ = np.sqrt(np.clip(1.0 - r * r, 0.0, 1.0))
    # The upper margin's highest point lies towards the inner corner, the lower one's outwards.
    up = EYE["open_up"] * open_ * (1.0 - 0.15 * r)
    down = -EYE["open_down"] * open_ * (1.0 + 0.2 * r)
    upper_lid = _sig((q - up) / 0.45)
    lower_lid = _sig((down - q) / 0.45)
    t = 1.7 * upper_lid + 1.3 * lower_lid
    crease = np.exp(-(((q - up - 5.5) / 1.4) ** 2)) * np.exp(-((r / 1.1) ** 4))
    return t - 0.9 * crease


# The nose: centre and radii of each ala, and its most lateral point (alare) in (x, y), mm.
NOSE = {"ala": (11.5, -23.0, 95.0), "ala_radii": (5.3, 7.5, 8.5), "alare": (16.8, -23.0)}


def _nose(p: np.ndarray) -> np.ndarray:
    """Field of the external nose at points p: (..., 3), x mirrored.

    Dorsum, tip, alae, the columella and two nostrils closed by smooth pits in the underside.
    """
    dorsum = _round_cone(p, (0.0, 20.0, 88.0), (0.0, -13.0, 103.0), 5.0, 7.0)
    domes = _ellipsoid(p, (2.6, -17.0, 104.0), (6.6, 6.0, 6.5))
    nose = _smin(dorsum, domes, 4.0)
    alae = _ellipsoid(p, NOSE["ala"], NOSE["ala_radii"])
    nose = _smin(nose, alae, 7.0)
    columella = _round_cone(p, (0.0, -20.0, 103.0), (0.0, -29.0, 99.0), 3.6, 3.2)
    nose = _smin(nose, columella, 2.5)
    # Nostrils: pits in the underside between the columella and each ala.
    nostril = _ellipsoid(p, (6.5, -27.8, 99.0), (3.2, 1.6, 4.8))
    nose = _smax(nose, -nostril, 2.0)
    return nose


def _alar_crease(p: np.ndarray) -> np.ndarray:
    """Depth (mm) of the groove that separates each ala from the cheek and the upper lip."""
    q = (p - np.asarray(NOSE["ala"])) / (np.asarray(NOSE["ala_radii"]) + 1.3)
    rho = np.linalg.norm(q, axis=-1)
    # Only around the lateral and lower rim, where the crease faces the rays from the centre.
    where = _sig((NOSE["ala"][2] + 1.0 - p[..., 2]) / 2.0) * _sig((p[..., 0] - 12.0) / 1.5)
    return 0.9 * np.exp(-(((rho - 1.0) / 0.25) ** 2)) * where


def head_field(p: np.ndarray) -> np.ndarray:
    """Signed field of the template head at points p: (..., 3) float64 millimetres → (...,)."""
    p = np.concatenate([np.abs(p[..., :1]), p[..., 1:]], axis=-1)
    return _smin(_head_without_ears(p), _ear(p), 3.0)


def ear_lift(p: np.ndarray) -> np.ndarray:
    """How far (mm) the pinna raises the surface at points p: (..., 3) on the head's surface.

    Positive where a point lies on the pinna outside the head it is attached to (the field of
    the head without its ears is positive there), about zero elsewhere.
    """
    p = np.concatenate([np.abs(p[..., :1]), p[..., 1:]], axis=-1)
    return _head_without_ears(p)


def _head_without_ears(p: np.ndarray) -> np.ndarray:
    cranium = _ellipsoid(p, (0.0, 30.0, 2.0), (74.0, 95.0, 94.0))
    # The forehead is flatter than an ellipsoid: clip the front of the vault gently.
    forehead = _ellipsoid(p, (0.0, 40.0, 30.0), (70.0, 80.0, 66.0))
    cranium = _smin(cranium, forehead, 8.0)
    midface = _ellipsoid(p, (0.0, -8.0, 34.0), (64.0, 48.0, 58.0))
    cheeks = _ellipsoid(p, (44.0, 2.0, 48.0), (20.0, 22.0, 30.0))
    mandible = _ellipsoid(p, (0.0, -61.0, 40.0), (54.0, 41.0, 52.0))
    chin = _ellipsoid(p, (0.0, -84.0, 78.0), (22.0, 16.0, 17.0))
    # Neck: a vertical capsule (elliptic section) whose rounded top hides inside the head.
    q = p * np.array([57.0 / 55.0, 1.0, 1.0]) - np.array([0.0, 0.0, -18.0])
    q_y = q[..., 1] - np.clip(q[..., 1], -260.0, -25.0)
    neck = np.sqrt(q[..., 0] ** 2 + q_y**2 + q[..., 2] ** 2) - 57.0
    head = _smin(cranium, midface, 14.0)
    head = _smin(head, cheeks, 10.0)
    head = _smin(head, mandible, 16.0)
    head = _smin(head, chin, 8.0)
    head = _smin(head, neck, 20.0)
    # Brow ridge and glabella.
    brow = _ellipsoid(p, (20.0, 32.0, 78.0), (27.0, 10.0, 15.0))
    glabella = _ellipsoid(p, (0.0, 35.0, 86.0), (14.0, 9.0, 11.0))
    head = _smin(head, _smin(brow, glabella, 8.0), 10.0)
    # The lip mass, then the lips' relief on the front of the face.
    lipmass = _ellipsoid(p, (0.0, -42.0, 86.0), (30.0, 22.0, 12.0))
    head = _smin(head, lipmass, 10.0)
    front = _sig((p[..., 2] - 62.0) / 4.0)
    head = head - front * _lips(p)
    # Eye sockets carved out, then the eyeballs under their lids set into them.
    socket = _ellipsoid(p, (30.5, 15.0, 94.0), (18.0, 12.5, 14.0))
    head = _smax(head, -socket, 10.0)
    eyeball = _ellipsoid(p, (30.5, 15.5, 66.0), (12.0, 11.5, 13.0))
    cornea = _ellipsoid(p, (30.5, 16.0, 74.0), (6.5, 6.5, 6.2))
    eye = _smin(eyeball, cornea, 2.0) - _lids(p) * _sig((p[..., 2] - 70.0) / 2.0)
    head = _smin(head, eye, 2.5)
    # Nose, and the crease around each ala.
    head = _smin(head, _nose(p), 4.0)
    head = head + _alar_crease(p)
    return head
