"""Names of the template head's landmarks and regions (shared by every template style)."""

from __future__ import annotations

__all__ = ["LANDMARK_NAMES", "REGION_NAMES"]

LANDMARK_NAMES: tuple[str, ...] = (
    "exocanthion_l",
    "exocanthion_r",
    "endocanthion_l",
    "endocanthion_r",
    "nasion",
    "pronasale",
    "subnasale",
    "alare_l",
    "alare_r",
    "cheilion_l",
    "cheilion_r",
    "labiale_superius",
    "labiale_inferius",
    "pogonion",
    "gnathion",
    "glabella",
    "opisthocranion",
    "vertex",
    "eurion_l",
    "eurion_r",
    "superaurale_l",
    "superaurale_r",
    "subaurale_l",
    "subaurale_r",
    "tragion_l",
    "tragion_r",
)
REGION_NAMES: tuple[str, ...] = (
    "cranium",
    "face",
    "eyes",
    "nose",
    "mouth",
    "ear_l",
    "ear_r",
    "neck",
)
