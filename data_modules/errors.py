"""The one error type for bad input data: every message names the file and the problem."""

from __future__ import annotations

from pathlib import Path


class DataError(ValueError):
    """Bad input data. ``str(err)`` is one line: ``<file>: <problem>``."""

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        super().__init__(f"{path}: {problem}" if path is not None else problem)


class DiskFull(DataError):
    """A write that found no space left on the device (:mod:`gnnreg.atomic`): ``<path>: <problem>``."""
