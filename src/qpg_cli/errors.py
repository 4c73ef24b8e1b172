"""One exception hierarchy for every error a user can cause.

Each :class:`QpgError` is printed by the command line as a single line, ``error: <message>``,
and the process exits with code 2 (no traceback unless ``--debug``). The message says what went
wrong, in which file, why, and what to do about it.
"""

from __future__ import annotations

from numbers import Integral, Real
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


class SmplxModelError(InputError):
    """The SMPL-X body model file (``--smplx-model``) is missing or cannot be used."""


class Beat2Error(InputError):
    """A BEAT2 (SMPL-X) motion npz is malformed or lacks what is needed."""


class RetargetError(InputError):
    """A skeleton's joints cannot be paired with humanoid bones, or a joint map cannot be used."""


class CorpusError(QpgError):
    """A corpus folder holds no usable takes, or its split cannot be made."""


class DatabaseError(QpgError):
    """A gesture database is missing, truncated, foreign or of another schema version."""


class OutputError(QpgError):
    """An output path cannot be written."""


MAX_SEED = 2**32 - 1
"""The largest seed accepted: every generator qpg seeds (numpy, torch) takes 0 .. 2**32 - 1."""


def check_seed(seed: object, *, name: str = "seed") -> int:
    """The seed as an int, or an :class:`InputError` when no generator would take it.

    Checked where the API receives it, so that a negative or huge ``--seed`` is one line up front,
    not a ``ValueError`` traceback from numpy deep inside the work.
    """
    hint = f"give --{name.replace('_', '-')} a whole number from 0 to {MAX_SEED}, e.g. 0"
    if isinstance(seed, bool) or not isinstance(seed, Integral):
        raise InputError(f"{name} {seed!r} is not a whole number", hint=hint)
    if not 0 <= seed <= MAX_SEED:
        raise InputError(f"{name} {seed} is outside 0 to {MAX_SEED}", hint=hint)
    return int(seed)


def check_range(value: object, name: str, low: float, high: float, *, unit: str = "") -> float:
    """``value`` as a float, or an :class:`InputError` when it is not a number in ``[low, high]``.

    NaN fails every comparison, so it is refused too. Used for sizes that are allocated from
    (a frame rate of 1e9 would ask for tens of GiB before failing).
    """
    number = isinstance(value, Real) and not isinstance(value, bool)
    if not (number and low <= value <= high):  # type: ignore[operator]
        shown = f"{value:g}" if number else repr(value)
        raise InputError(
            f"{name} {shown} is outside {low:g} to {high:g}{unit}",
            hint=f"give --{name.replace('_', '-')} between {low:g} and {high:g}",
        )
    return float(value)  # type: ignore[arg-type]
