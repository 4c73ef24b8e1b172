"""What every worker of ``qpg serve`` is told: its settings, checked, and the log it writes to."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from numbers import Integral, Real

from ..errors import InputError

# uvicorn's own logger: its level and format are those of the server's other lines
log = logging.getLogger("uvicorn.error")

#: Environment variable through which ``serve`` hands its settings to uvicorn's worker processes.
SETTINGS_ENV = "QPG_SERVE_SETTINGS"


@dataclass(frozen=True)
class ServeSettings:
    """What one worker needs to know; the same for every worker of a server.

    Attributes
    ----------
    db : str
        The database file (read only; workers and replicas may share it).
    max_seconds : float
        Longest recording accepted (413 beyond).
    max_upload_mb : float
        Largest request body accepted, in MiB (413 beyond).
    queue : int
        Requests that may wait while one is matched; a request beyond gets 503.
    warm_up : bool
        Load everything at start-up by matching a short synthetic utterance (else on the first
        request).
    """

    db: str
    max_seconds: float = 300.0
    max_upload_mb: float = 50.0
    queue: int = 8
    warm_up: bool = True

    def __post_init__(self) -> None:
        # every way of making the settings (the CLI, create_app, the workers' environment) passes
        # here: NaN would turn the length limit off, and inf or NaN make every upload a 500
        check_positive(self.max_seconds, "max_seconds", example=300)
        check_positive(self.max_upload_mb, "max_upload_mb", example=50)
        if isinstance(self.queue, bool) or not isinstance(self.queue, Integral) or self.queue < 0:
            raise InputError(
                f"queue {self.queue!r} is not a whole number of 0 or more",
                hint="give --queue the requests that may wait per worker, e.g. 8",
            )

    @property
    def max_bytes(self) -> int:
        return int(self.max_upload_mb * 1024 * 1024)


def check_positive(value: object, name: str, *, example: float, zero: bool = False) -> float:
    """``value`` as a float, or an :class:`InputError` unless it is a finite number above 0.

    Parameters
    ----------
    value : object
        The setting as given.
    name : str
        Its keyword (``max_seconds``); the hint names the option (``--max-seconds``).
    example : float
        A value to suggest.
    zero : bool
        Accept 0 too.
    """
    number = isinstance(value, Real) and not isinstance(value, bool)
    if number and math.isfinite(value) and (value > 0 or (zero and value == 0)):  # type: ignore
        return float(value)  # type: ignore[arg-type]
    shown = f"{value:g}" if number else repr(value)
    raise InputError(
        f"{name} {shown} is not a finite number {'of 0 or more' if zero else 'above 0'}",
        hint=f"give --{name.replace('_', '-')} a number such as {example:g}",
    )
