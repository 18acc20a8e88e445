"""The package's exception types. Every data error names the file and what is wrong with it."""
from __future__ import annotations

import os


class DVLO4DError(Exception):
    """Base class of every error dvlo4d raises on purpose."""


class DataFormatError(DVLO4DError, ValueError):
    """A file on disk is missing, unreadable or malformed.

    ``path`` is the offending file (or folder); the message always starts with it.
    """

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class ConfigError(DVLO4DError, ValueError):
    """A configuration key is unknown or has a value of the wrong type."""


class TrainingError(DVLO4DError, RuntimeError):
    """A training run cannot give a meaningful result (e.g. it made no optimizer step)."""
