"""One exception hierarchy for every error a user can cause.

Each :class:`QpgError` is printed by the command line as a single line, ``error: <message>``,
and the process exits with code 2 (no traceback unless ``--debug``). The message says what went
wrong, in which file, why, and what to do about it.
"""

from __future__ import annotations

from os import PathLike


class QpgError(Exception):
    """Base class of all user-facing errors.

    Parameters
    ----------
    message : str
        What is wrong and why, e.g. ``"motion line 12 has 227 values, the header declares 228"``.
    path : str or PathLike, optional
        The file or folder concerned; printed first.
    hint : str, optional
        What the user can do about it.
    """

    exit_code = 2

    def __init__(
        self, message: str, *, path: str | PathLike[str] | None = None, hint: str | None = None
    ) -> None:
        self.message = message
        self.path = None if path is None else str(path)
        self.hint = hint
        super().__init__(str(self))

    def __str__(self) -> str:
        text = f"{self.path}: {self.message}" if self.path else self.message
        if self.hint:
            text = f"{text} ({self.hint})"
        return " ".join(text.split())  # always one line


class InputError(QpgError):
    """A user file (BVH, audio, transcript, split file) cannot be used."""


class BvhError(InputError):
    """A BVH file is malformed or lacks what is needed."""


class AudioError(InputError):
    """An audio file cannot be decoded or is empty."""


class TranscriptError(InputError):
    """A transcript cannot be parsed."""


class CorpusError(QpgError):
    """A corpus folder holds no usable takes, or its split cannot be made."""


class DatabaseError(QpgError):
    """A gesture database is missing, truncated, foreign or of another schema version."""


class OutputError(QpgError):
    """An output path cannot be written."""
