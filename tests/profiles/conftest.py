"""Shared synthetic data for the profile tests: a small population's outlines, extracted once."""

from __future__ import annotations

import pytest

from torchcranio.profiles import extract_profiles, landmark_positions
from torchcranio.synthetic import population


@pytest.fixture(scope="package")
def heads():
    """12 synthetic adult and child heads with their three outlines and true landmarks."""
    pop = population(12, seed=11)
    outlines = [
        extract_profiles(pop.vertices[i], pop.triangles, pop.template.landmarks)
        for i in range(len(pop))
    ]
    truth = [
        landmark_positions(pop.template.landmarks, pop.vertices[i].numpy()) for i in range(len(pop))
    ]
    return pop, outlines, truth
