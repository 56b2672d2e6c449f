"""Deprecated path: this module moved to :mod:`torchcranio.outlines.landmarks`."""

from torchcranio.profiles._moved import forward

__all__, __getattr__, __dir__ = forward(__name__, "torchcranio.outlines.landmarks")
