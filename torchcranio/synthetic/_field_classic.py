"""The classic template's implicit field (negative inside, millimetres): ``style="classic"``.

The head is a smooth union of simple solids (cranium, mid-face, mandible, neck, nose, brow, lips,
chin, pinnae) minus smooth cavities (eye sockets, the mouth line, the conchae), in the library's
frame: x towards the subject's left, y up, z forward, origin midway between the ear canals.
Every solid is evaluated on ``|x|``, so the field is exactly mirror-symmetric. Distances are
approximate signed distances (ellipsoids after Quilez's bound), good enough for a surface that is
found by ray marching from a fixed centre (see :mod:`torchcranio.synthetic.template`).
"""

from __future__ import annotations

import numpy as np

from torchcranio.synthetic._field import _ellipsoid, _round_cone, _smax, _smin

__all__ = ["head_field", "EAR_FRAME"]


# The left pinna's local frame: centre, then unit axes (length: up and slightly back; breadth:
# backwards; normal: outwards), all in millimetres / unit vectors.
_TILT = np.deg2rad(15.0)
_FLARE = np.deg2rad(22.0)
EAR_FRAME = {
    "centre": np.array([76.0, 4.0, -14.0]),
    "up": np.array([0.0, np.cos(_TILT), -np.sin(_TILT)]),
}
_back = np.array([0.0, -np.sin(_TILT), -np.cos(_TILT)])
_out = np.cross(EAR_FRAME["up"], _back)  # +x for a left ear
# The pinna stands off the scalp: its rear edge is further out than its front attachment.
EAR_FRAME["back"] = np.cos(_FLARE) * _back + np.sin(_FLARE) * _out
EAR_FRAME["out"] = np.cross(EAR_FRAME["up"], EAR_FRAME["back"])


def _ridge(s: np.ndarray, centre: float, width: float) -> np.ndarray:
    return np.exp(-(((s - centre) / width) ** 2))


def _ear(p: np.ndarray) -> np.ndarray:
    """Left pinna (evaluated on |x|) as a solid whose outer face is a height field.

    The height field is over the ear plane: a leaf-shaped plate with a rolled helix rim, the helix
    root (crus), a Y-shaped antihelix, a deep concha bowl, a tragus and a thick lobe.
    """
    f = EAR_FRAME
    d = p - f["centre"]
    u, v, w = d @ f["up"], d @ f["back"], d @ f["out"]
    half_len, half_br = 31.0, 17.0
    a = u / half_len
    bulge = 1.0 + 0.18 * np.clip(a, -1.0, 1.0)  # broader at the top than at the lobe
    b = (v - 9.0) / (half_br * bulge)
    s = np.sqrt(a * a + b * b)
    # Fraction of the outline that carries the helix: all but the front-lower quadrant.
    helix_on = 1.0 / (1.0 + np.exp(-(a + 0.55 * np.minimum(b, 0.0) + 0.15) / 0.08))
    height = 1.5 + 4.5 * _ridge(s, 0.86, 0.09) * helix_on * (a > -0.75)
    # Helix root: a ridge from the top front of the rim into the concha.
    t = np.clip(((a - 0.55) * -0.45 + (b + 0.75) * 0.6) / (0.45**2 + 0.6**2), 0.0, 1.0)
    crus = np.sqrt((a - 0.55 + 0.45 * t) ** 2 + (b + 0.75 - 0.6 * t) ** 2)
    height = height + 2.5 * np.exp(-((crus / 0.08) ** 2))
    # Antihelix: an inner ridge along the back, forking towards the top.
    anti = _ridge(s, 0.56, 0.08) * (b > -0.25) * (a > -0.55)
    fork = np.exp(-(((a - 0.45) / 0.09) ** 2)) * (b > -0.45) * (b < 0.4)
    height = height + 2.8 * np.maximum(anti, 0.8 * fork)
    # Concha: the bowl in front of the antihelix that leads to the ear canal.
    concha = ((a + 0.12) / 0.33) ** 2 + ((b + 0.2) / 0.42) ** 2
    height = height - 9.0 * np.exp(-(concha**2))
    # Tragus: a small flap at the front of the concha.
    tragus = ((a + 0.18) / 0.18) ** 2 + ((b + 1.0) / 0.22) ** 2
    height = height + 4.0 * np.exp(-tragus)
    # Lobe: soft and thicker below the rim's end.
    height = height + 2.0 * np.clip(-(a + 0.55) / 0.35, 0.0, 1.0) * (s < 1.0)
    outline = (s - 1.0) * half_br
    return np.maximum(np.maximum(w - height, -w - 4.0), outline)


def head_field(p: np.ndarray) -> np.ndarray:
    """Signed field of the template head at points p: (..., 3) float64 millimetres → (...,)."""
    p = np.concatenate([np.abs(p[..., :1]), p[..., 1:]], axis=-1)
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
    # Eye sockets carved out, then the eyeballs (with closed lids) set into them.
    socket = _ellipsoid(p, (31.0, 15.0, 92.0), (19.0, 12.0, 14.0))
    head = _smax(head, -socket, 8.0)
    eyeball = _ellipsoid(p, (30.0, 15.0, 66.0), (12.0, 11.5, 13.0))
    head = _smin(head, eyeball, 3.0)
    # Nose: a bridge widening into the tip, with alae at the base.
    bridge = _round_cone(p, (0.0, 22.0, 86.0), (0.0, -15.0, 108.0), 5.5, 9.0)
    alae = _ellipsoid(p, (10.5, -23.0, 94.0), (6.5, 6.5, 8.0))
    nose = _smin(bridge, alae, 5.0)
    columella = _ellipsoid(p, (0.0, -25.0, 101.0), (6.0, 6.0, 9.0))
    nose = _smin(nose, columella, 4.0)
    head = _smin(head, nose, 5.0)
    # Lips and the mouth line.
    upper = _ellipsoid(p, (0.0, -40.0, 94.0), (27.0, 8.0, 11.0))
    lower = _ellipsoid(p, (0.0, -57.0, 90.0), (24.0, 7.5, 11.0))
    head = _smin(head, _smin(upper, lower, 2.0), 6.0)
    mouth = _ellipsoid(p, (0.0, -49.5, 102.0), (28.0, 1.4, 9.0))
    head = _smax(head, -mouth, 1.5)
    # Ears.
    head = _smin(head, _ear(p), 3.0)
    return head
