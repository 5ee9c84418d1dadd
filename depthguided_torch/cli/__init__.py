"""The ``depthguided`` command line (:func:`main`); each command group is a module of its own."""

from .dispatch import build_parser, main, run_parsed

__all__ = ["main", "build_parser", "run_parsed"]
