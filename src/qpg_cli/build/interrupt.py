"""Ctrl-C during a build: stop at the next safe point, with the scratch files valid.

A ``KeyboardInterrupt`` raised wherever the signal lands could fall between two writes that
belong together (a take's dataset created but not yet filled, which a resumed build would take
for finished). During a build the first SIGINT only sets a flag; the build checks it where its
scratch files are consistent (after each take, each training step, each block it writes) and
stops there by raising ``KeyboardInterrupt`` itself. A second SIGINT stops at once, as usual.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable, Iterator

log = logging.getLogger("qpg")

__all__ = ["StopRequest", "deferred_interrupt"]


class StopRequest:
    """Whether a Ctrl-C asked the build to stop; :meth:`check` stops it at a safe point."""

    def __init__(self) -> None:
        self.requested = False
        #: Called first by :meth:`check`: each raises when the build must stop for another
        #: reason (a write to the scratch files that failed).
        self.checks: list[Callable[[], None]] = []

    def check(self) -> None:
        """Raise what a registered check raises, or ``KeyboardInterrupt`` if a stop was asked
        for."""
        for check in self.checks:
            check()
        if self.requested:
            raise KeyboardInterrupt

    def _handler(self, signum: int, frame: object) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("interrupt: stopping at the next safe point (Ctrl-C again to stop at once)")


@contextlib.contextmanager
def deferred_interrupt() -> Iterator[StopRequest]:
    """Defer SIGINT to :meth:`StopRequest.check` for the block (main thread only: elsewhere
    signals cannot be handled, and the request is never set)."""
    request = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield request
        return
    previous = signal.signal(signal.SIGINT, request._handler)
    try:
        yield request
    finally:
        signal.signal(signal.SIGINT, previous)
