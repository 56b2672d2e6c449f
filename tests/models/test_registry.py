"""The one table of native-format model classes."""

from __future__ import annotations

import importlib

import pytest

import torchcranio
import torchcranio.models
from torchcranio.errors import ModelError
from torchcranio.io import register_model_class as io_register
from torchcranio.models.registry import (
    MODEL_CLASSES,
    model_class,
    model_class_name,
    register_model_class,
)


@pytest.mark.parametrize("name", sorted(MODEL_CLASSES))
def test_each_built_in_resolves_to_its_class(name):
    cls = getattr(importlib.import_module(MODEL_CLASSES[name]), name)
    assert model_class(name) is cls
    assert callable(cls.to_native) and callable(cls.from_native)
    # The lazy names of the package and of models come from the same table.
    assert getattr(torchcranio, name) is cls
    assert getattr(torchcranio.models, name) is cls
    assert name in torchcranio.__all__ and name in torchcranio.models.__all__


def test_unknown_names_and_foreign_modules_resolve_to_none():
    assert model_class("NoSuchModel") is None
    # A file naming a module outside the library is not imported on its say-so.
    assert model_class("loads", "json") is None


def test_a_registered_class_round_trips_its_name():
    class Custom:
        def to_native(self):
            return {}, {}

        @classmethod
        def from_native(cls, tensors, metadata):
            return cls()

    assert io_register is register_model_class
    register_model_class("CustomForTest", Custom)
    assert model_class("CustomForTest") is Custom
    assert model_class_name(Custom()) == "CustomForTest"
    assert model_class_name(object()) is None
    with pytest.raises(ModelError, match="to_native"):
        register_model_class("Bad", int)
