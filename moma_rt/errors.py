"""Errors a user can cause. Every one is a :class:`MomaError` and names the file (and line, for text)."""

from __future__ import annotations

from pathlib import Path


class MomaError(Exception):
    """Base of every error caused by user input (files, settings, models).

    ``str(err)`` reads ``path:line: message`` when a path (and line) is known.
    """

    def __init__(self, message: str, *, path: str | Path | None = None, line: int | None = None):
        self.message = message
        self.path = str(path) if path is not None else None
        self.line = line
        super().__init__(self._render())

    def _render(self) -> str:
        where = ""
        if self.path is not None:
            where = self.path
            if self.line is not None:
                where += f":{self.line}"
            where += ": "
        return where + self.message

    def with_path(self, path: str | Path) -> "MomaError":
        """The same error, naming ``path`` if it named no file yet."""
        if self.path is None:
            self.path = str(path)
            self.args = (self._render(),)
        return self


class ParseError(MomaError):
    """A file that cannot be parsed: bad syntax, wrong counts, truncated data."""


class UnsupportedFormatError(MomaError):
    """A file type or feature that moma-rt does not read or write."""


class MissingSkinError(MomaError):
    """A glTF/GLB file that was asked for a skinned character but holds no skin."""


class ClipNotFoundError(MomaError):
    """An animation clip asked for by name or index that the file does not hold."""


class InvalidDataError(MomaError):
    """Numerically invalid input: NaN or infinite values, zero quaternions, bad shapes."""


class MappingError(MomaError):
    """A skeleton that cannot be mapped onto the super-skeleton, or a bad mapping file."""


class ModelError(MomaError):
    """A model file that is missing, unreadable, or has an unknown contract or slot set."""


class OptionalDependencyError(MomaError):
    """A feature that needs an optional dependency which is not installed."""


class LimitError(MomaError):
    """A file that declares more than :mod:`moma_rt.limits` allows (frames, seconds, joints, bytes, nesting)."""
