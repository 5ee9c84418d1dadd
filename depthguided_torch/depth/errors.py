"""The errors of depth models (:mod:`.sources`, :mod:`.onnx_models`): typed :class:`ValueError` subclasses."""

from __future__ import annotations

from ..core.check import InvalidInputError

__all__ = ["DepthModelError", "DepthModelNotFoundError"]


class DepthModelError(InvalidInputError):
    """A depth model file is missing, unreadable, corrupt, or not a depth network we understand."""


class DepthModelNotFoundError(DepthModelError, FileNotFoundError):
    """The depth model file does not exist (also a ``FileNotFoundError``)."""
