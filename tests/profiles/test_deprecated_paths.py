"""The profile modules that moved to ``torchcranio.outlines`` keep working, with a warning."""

from __future__ import annotations

import importlib
import sys

import pytest

import torchcranio.outlines
import torchcranio.profiles

MOVED = {
    "extraction": "extract_profiles",
    "resampling": "resample_profile",
    "landmarks": "profile_landmarks",
    "alignment": "ecn_align",
    "correspondence": "cpd_correspondence",
}


@pytest.mark.parametrize("module, name", sorted(MOVED.items()))
def test_old_module_paths_warn_and_give_the_same_objects(module, name):
    sys.modules.pop(f"torchcranio.profiles.{module}", None)
    with pytest.warns(DeprecationWarning, match=f"torchcranio.outlines.{module}"):
        old = importlib.import_module(f"torchcranio.profiles.{module}")
    new = importlib.import_module(f"torchcranio.outlines.{module}")
    assert getattr(old, name) is getattr(new, name)
    assert old.__all__ == new.__all__
    # Private helpers reached through the old path too (benchmarks used them).
    if module == "extraction":
        assert old._canonical_order is new._canonical_order


def test_the_profiles_namespace_keeps_every_name():
    for name in torchcranio.profiles.__all__:
        value = getattr(torchcranio.profiles, name)
        if name in torchcranio.outlines.__all__:
            assert value is getattr(torchcranio.outlines, name)
    from torchcranio.profiles.clinical import outline_normals

    assert outline_normals is torchcranio.outlines.outline_normals


def test_building_gpa_path_warns_and_gives_the_same_function():
    from torchcranio.geometry.gpa import generalized_procrustes

    sys.modules.pop("torchcranio.building.gpa", None)
    with pytest.warns(DeprecationWarning, match="torchcranio.geometry.gpa"):
        old = importlib.import_module("torchcranio.building.gpa")
    assert old.generalized_procrustes is generalized_procrustes
