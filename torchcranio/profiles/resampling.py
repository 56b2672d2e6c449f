"""Deprecated path: this module moved to :mod:`torchcranio.outlines.resampling`."""

from torchcranio.profiles._moved import forward

__all__, __getattr__, __dir__ = forward(__name__, "torchcranio.outlines.resampling")
