"""The displacement fields that generate the synthetic head population.

Each field is a named, smooth displacement of the template (millimetres per unit coefficient):
the symmetric local modes and the asymmetric modes of known magnitude that
:func:`torchcranio.synthetic.population` combines, the smooth region weights they and the growth
model use, and the scaphocephaly field of the clinical pairs.
"""

from __future__ import annotations

import numpy as np

from torchcranio.synthetic.template import HeadTemplate, head_template

__all__ = ["MODE_SD_MM", "mode_fields", "scaphocephaly_field"]


def _sigmoid(t: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-t))


def _gauss(p: np.ndarray, centre, sigma: float) -> np.ndarray:
    return np.exp(-0.5 * ((p - np.asarray(centre, float)) ** 2).sum(-1) / sigma**2)


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


def _weights(v: np.ndarray) -> dict[str, np.ndarray]:
    """Smooth region weights in [0, 1] on template positions (millimetres)."""
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    face = _sigmoid((z - 35.0) / 14.0) * _sigmoid((40.0 - y) / 12.0)
    lower = face * _sigmoid((-42.0 - y) / 12.0)
    lower = np.maximum(lower, _sigmoid((-60.0 - y) / 14.0))  # the jaw carries the neck below
    head = _sigmoid((y + 95.0) / 14.0)  # 1 on the head, 0 at the bottom of the neck stump
    cranium = (1.0 - face) * head
    nose = _gauss(v * [1.0, 1.0, 1.0], (0.0, -5.0, 102.0), 16.0) * _sigmoid((z - 80.0) / 4.0)
    ax = np.abs(x)
    ear = _gauss(np.stack([ax, y, z], 1), (76.0, 4.0, -14.0), 22.0) * _sigmoid((ax - 60.0) / 4.0)
    return {
        "face": face,
        "lower": lower,
        "head": head,
        "cranium": cranium,
        "nose": nose,
        "ear": ear,
    }


# Standard deviation of each mode, as the peak displacement (mm) or the relative size change.
MODE_SD_MM: dict[str, float] = {
    "vault_length": 6.0,
    "vault_breadth": 5.0,
    "vault_height": 4.0,
    "forehead_slope": 3.0,
    "face_height": 5.0,
    "face_width": 4.0,
    "eye_spacing": 1.8,
    "nose_size": 3.0,
    "nose_projection": 3.0,
    "nose_dorsum": 1.5,
    "lips": 1.5,
    "jaw_width": 4.0,
    "chin_projection": 3.5,
    "cheeks": 2.0,
    "ear_height": 3.0,
    "ear_depth": 3.0,
    "ear_protrusion": 4.0,
    "head_pitch": 6.0,
    "detail_0": 1.0,
    "detail_1": 1.0,
    "detail_2": 1.0,
    "detail_3": 1.0,
    "detail_4": 1.0,
    "detail_5": 1.0,
    # Asymmetric modes: peak displacement of one standard deviation.
    "head_roll": 6.0,
    "head_yaw": 6.0,
    "nose_bend": 2.0,
    "plagiocephaly": 4.0,
}
_ASYMMETRIC = ("head_roll", "head_yaw", "nose_bend", "plagiocephaly")


def _rotation_field(v: np.ndarray, w: np.ndarray, axis, pivot) -> np.ndarray:
    # Linearised rotation about ``axis`` through ``pivot``, weighted per vertex.
    return w[:, None] * np.cross(np.asarray(axis, float), v - np.asarray(pivot, float))


def _peak(field: np.ndarray, peak: float) -> np.ndarray:
    m = float(np.linalg.norm(field, axis=1).max())
    return field * (peak / m) if m > 0 else field


def mode_fields(template: HeadTemplate | None = None) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The generating displacement fields on a template.

    Returns:
        ``(names, fields, symmetric)``: the K mode names (see :data:`MODE_SD_MM`); (K, V, 3)
        float64 displacements in millimetres for a unit (1 SD) coefficient, each field's largest
        vertex displacement equal to ``MODE_SD_MM[name]``; (K,) bool, whether the field commutes
        with the mirror (``D[sym] = F D``).
    """
    t = head_template() if template is None else template
    v = t.vertices.numpy()
    f = t.triangles.numpy()
    sym = t.sym.numpy()
    n = _normals(v, f)
    w = _weights(v)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    side = np.sign(x)
    zero = np.zeros_like(v)
    lm = {k: v[i] for k, i in t.landmarks.items()}
    fields: dict[str, np.ndarray] = {}

    def put(name: str, field: np.ndarray) -> None:
        fields[name] = _peak(field, MODE_SD_MM[name])

    c = w["cranium"]
    put("vault_length", zero + np.stack([0 * x, 0 * x, z * c], 1))
    put("vault_breadth", zero + np.stack([x * c, 0 * x, 0 * x], 1))
    put("vault_height", zero + np.stack([0 * x, np.maximum(y, 0.0) * c, 0 * x], 1))
    put("forehead_slope", n * _gauss(np.c_[np.abs(x), y, z], (0.0, 70.0, 80.0), 30.0)[:, None])
    fa = w["face"]
    put("face_height", np.stack([0 * x, (y - lm["nasion"][1]) * fa, 0 * x], 1))
    put("face_width", np.stack([x * fa, 0 * x, 0 * x], 1))
    eye = _gauss(np.c_[np.abs(x), y, z], (30.0, 15.0, 75.0), 14.0)
    put("eye_spacing", np.stack([side * eye, 0 * x, 0 * x], 1))
    no = w["nose"]
    put("nose_size", (v - [0.0, 0.0, 80.0]) * no[:, None])
    put("nose_projection", np.stack([0 * x, 0 * x, _gauss(v, lm["pronasale"], 12.0)], 1))
    put("nose_dorsum", np.stack([0 * x, 0 * x, _gauss(v, (0.0, 5.0, 106.0), 7.0)], 1))
    lips = _gauss(v, (0.0, -49.0, 95.0), 14.0) * _sigmoid((z - 75.0) / 5.0)
    put("lips", np.stack([0 * x, 0 * x, lips], 1))
    jaw = w["lower"] * _sigmoid((np.abs(x) - 25.0) / 10.0) * w["head"]
    put("jaw_width", np.stack([x * jaw, 0 * x, 0 * x], 1))
    put("chin_projection", np.stack([0 * x, 0 * x, _gauss(v, lm["pogonion"], 16.0)], 1))
    cheek = _gauss(np.c_[np.abs(x), y, z], (48.0, -15.0, 60.0), 16.0)
    put("cheeks", n * cheek[:, None])
    e = w["ear"]
    put("ear_height", np.stack([0 * x, e, 0 * x], 1))
    put("ear_depth", np.stack([0 * x, 0 * x, e], 1))
    back = np.clip(-(z + 5.0) / 25.0, 0.0, 1.5)
    put("ear_protrusion", np.stack([side * e * back, 0 * x, 0 * x], 1))
    pivot = (0.0, -110.0, -15.0)
    put("head_pitch", _rotation_field(v, w["head"], (1.0, 0.0, 0.0), pivot))
    # Smooth small-scale detail: fixed symmetric bumps (the same for every population).
    rng = np.random.default_rng(20240611)
    for k in range(6):
        centre = v[rng.integers(len(v))]
        centre = np.array([abs(centre[0]), centre[1], centre[2]])
        bump = _gauss(np.c_[np.abs(x), y, z], centre, 25.0)
        put(f"detail_{k}", n * bump[:, None])
    # Asymmetric modes.
    put("head_roll", _rotation_field(v, w["head"], (0.0, 0.0, 1.0), pivot))
    put("head_yaw", _rotation_field(v, w["head"], (0.0, 1.0, 0.0), pivot))
    span = lm["nasion"][1] - lm["pronasale"][1]
    bend = w["nose"] * np.clip((lm["nasion"][1] - y) / span, 0.0, 1.3)
    put("nose_bend", np.stack([bend, 0 * x, 0 * x], 1))
    # Plagiocephaly: the back of the vault flattens on one side and bulges on the other; an
    # antisymmetric field (its mirror image is its negative).
    flat = -n * _gauss(v, (42.0, 35.0, -78.0), 28.0)[:, None]
    put("plagiocephaly", flat - (flat * [-1.0, 1.0, 1.0])[sym])

    names = list(MODE_SD_MM)
    d = np.stack([fields[k] for k in names])
    symmetric = np.array([k not in _ASYMMETRIC for k in names])
    return names, d, symmetric


def scaphocephaly_field(template: HeadTemplate) -> np.ndarray:
    """(V, 3) displacement of full-severity scaphocephaly (sagittal synostosis), millimetres.

    A long, narrow vault with a sagittal keel and frontal and occipital bossing.
    """
    v = template.vertices.numpy()
    n = _normals(v, template.triangles.numpy())
    w = _weights(v)
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    c = w["cranium"]
    up = _sigmoid((y + 10.0) / 15.0)  # the vault above the ears changes most
    length = np.stack([0 * x, 0 * x, 0.13 * z * c * up], 1)
    breadth = np.stack([-0.11 * x * c * up, 0 * x, 0 * x], 1)
    keel = n * (5.0 * np.exp(-0.5 * (x / 14.0) ** 2) * c * _sigmoid((y - 60.0) / 10.0))[:, None]
    frontal = n * (4.0 * _gauss(np.c_[np.abs(x), y, z], (25.0, 65.0, 80.0), 22.0))[:, None]
    occipital = n * (4.0 * _gauss(v, (0.0, 30.0, -95.0), 25.0))[:, None]
    return length + breadth + keel + frontal + occipital
