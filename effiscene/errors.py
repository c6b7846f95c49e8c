"""Exceptions shared by the library and the command line.

Every error a user can cause (a missing or malformed file, images of the wrong
size, missing calibration, a model of the wrong kind) is an ``InputError``:
the CLI prints its message as one line and exits with code 2. The message
names the file first, then the problem: ``"flow.png: not a 16-bit 3-channel
PNG (got uint8, 1 channel)"``.
"""

from __future__ import annotations

from os import PathLike

__all__ = ["EffisceneError", "InputError", "FormatError", "ModelError"]


class EffisceneError(Exception):
    """Base class of effiscene's own errors."""


class InputError(EffisceneError, ValueError):
    """Bad input supplied by the user (file, option, array shape)."""

    def __init__(self, what: str | PathLike[str] | None, problem: str) -> None:
        self.what = None if what is None else str(what)
        self.problem = problem
        super().__init__(problem if self.what is None else f"{self.what}: {problem}")

    def __reduce__(self):
        # rebuilt from (what, problem), so that an error raised in a worker process reaches the
        # parent as itself (the default pickles the one-line message, which __init__ cannot take)
        return (type(self), (self.what, self.problem))


class FormatError(InputError):
    """A file exists but its content is not the format it should be."""


class ModelError(InputError):
    """A model file is missing, of the wrong kind, or of an incompatible version."""
