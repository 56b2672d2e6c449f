"""Synthetic craniofacial data with known ground truth.

A procedural template head, populations driven by age and sex, clinical shapes, simulated 3D scans
and ears.

Frame: millimetres, x towards the subject's left, y up, z forward, origin midway between the ear
canals; the template is mirror-symmetric about x = 0.
"""

from torchcranio.synthetic.albedo import AlbedoField, albedo_fields
from torchcranio.synthetic.cohorts import SURGICAL_CORRECTIONS, scaphocephaly_cohorts
from torchcranio.synthetic.ears import (
    EAR_LANDMARK_NAMES,
    EAR_PARAMETERS,
    EAR_TO_HEAD,
    EarCollection,
    EarLandmarks2D,
    EarPopulation,
    EarTemplate,
    ear_collection,
    ear_landmarks_2d,
    ear_population,
    ear_template,
    from_canonical_right,
    mirror_ear,
    to_canonical_right,
)
from torchcranio.synthetic.models import head_model
from torchcranio.synthetic.population import (
    MODE_SD_MM,
    ClinicalPair,
    Population,
    asymmetric_fraction,
    asymmetry_scale,
    growth_factors,
    mode_fields,
    population,
    scaphocephaly,
)
from torchcranio.synthetic.scan import HOLE_NAMES, Scan, scan
from torchcranio.synthetic.template import LANDMARK_NAMES, REGION_NAMES, HeadTemplate, head_template

__all__ = [
    "HeadTemplate",
    "head_template",
    "head_model",
    "LANDMARK_NAMES",
    "REGION_NAMES",
    "Population",
    "population",
    "mode_fields",
    "growth_factors",
    "MODE_SD_MM",
    "ClinicalPair",
    "scaphocephaly",
    "scaphocephaly_cohorts",
    "SURGICAL_CORRECTIONS",
    "asymmetry_scale",
    "asymmetric_fraction",
    "Scan",
    "scan",
    "HOLE_NAMES",
    "AlbedoField",
    "albedo_fields",
    "EarTemplate",
    "ear_template",
    "EarPopulation",
    "ear_population",
    "EarLandmarks2D",
    "ear_landmarks_2d",
    "EarCollection",
    "ear_collection",
    "EAR_TO_HEAD",
    "mirror_ear",
    "to_canonical_right",
    "from_canonical_right",
    "EAR_LANDMARK_NAMES",
    "EAR_PARAMETERS",
]
