"""Inputs that are not regular files: refused before they are opened, or (a pipe) waited for.

qpg reads its inputs by name, and a name can also be a folder, a device (``/dev/zero`` never
ends, ``/dev/tty`` waits for a keyboard), a socket, or a FIFO: a named pipe (``mkfifo``) or the
pipe bash passes for a process substitution (``qpg match <(sox in.flac -t wav -) words.txt``
reads ``/dev/fd/63``). Opening a named pipe that no program writes to blocks for ever. One rule
holds for every input:

* A folder, a device or a socket is refused by its name, before it is opened, in one line that
  names the file and what it is: ``x.wav: is a folder, expected an audio file``.
* A FIFO is read only where qpg reads the file once, from start to end: the speech (``match``'s
  SPEECH, ``match-many``'s recordings) and the transcript, through :func:`open_input`. It is
  opened without blocking and given :data:`PIPE_WAIT_S` seconds for its writer's first bytes
  (or its end); one that nothing is written to in that time is refused. (A writer that stops
  half way is the writing program's business: qpg then waits as for a slow disk.)
* Every other input refuses a FIFO as it refuses a device (:func:`check_input`): a database is
  read at places all over the file, ``qpg inspect`` and ``render --audio`` read a file twice (to
  recognise it, then to read it), and a corpus's files are read again at each build stage.

A name that does not exist passes both checks: each reader says that in its own words.
"""

from __future__ import annotations

import os
import select
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from typing import BinaryIO

from .errors import InputError, QpgError
from .outputs import PathLike, special_kind

PIPE_WAIT_S = 10.0
"""Seconds a FIFO input is given for its writer's first bytes (bash's ``<(...)`` needs far less)."""


def _is_fifo(path: PathLike) -> bool:
    try:
        return stat.S_ISFIFO(os.stat(path).st_mode)
    except (OSError, ValueError):
        return False


def check_input(
    path: PathLike,
    *,
    expected: str,
    error: type[QpgError] = InputError,
    pipes: bool = False,
) -> None:
    """Refuse ``path`` when it exists and is not a regular file, without opening it.

    Parameters
    ----------
    path : str or PathLike
    expected : str
        What the reader wants, for the message: ``"an audio file"``, ``"a database file"``.
    error : type of QpgError
        The error to raise (``AudioError``, ``DatabaseError``, ...).
    pipes : bool
        Let a FIFO pass, for a reader that opens it with :func:`open_input`.

    Raises
    ------
    QpgError
        Of type ``error``: ``"is a FIFO (named pipe), expected a database file"``.
    """
    kind = special_kind(path)
    if kind is None or (pipes and _is_fifo(path)):
        return
    if kind == "a folder":
        hint = None
    elif _is_fifo(path):
        hint = "give the file itself: a pipe can only be read once, from start to end"
    else:
        hint = "give a regular file"
    raise error(f"is {kind}, expected {expected}", path=path, hint=hint)


def _wait_for_writer(fd: int, path: PathLike, error: type[QpgError]) -> None:
    poller = select.poll()
    poller.register(fd, select.POLLIN)  # a writer's end (POLLHUP) is reported as well
    if not poller.poll(PIPE_WAIT_S * 1000):
        raise error(
            f"is a FIFO (named pipe) and nothing was written to it in {PIPE_WAIT_S:g} s",
            path=path,
            hint="start the program that writes to it first, or give a regular file",
        )


@contextmanager
def open_input(
    path: PathLike, *, expected: str, error: type[QpgError] = InputError
) -> Iterator[BinaryIO]:
    """Open an input that is read once from start to end: a regular file, or a FIFO with a writer.

    A FIFO is opened without blocking (so a missing writer cannot hang the open) and given
    :data:`PIPE_WAIT_S` seconds to deliver its first bytes; the file handed back blocks as usual.

    Parameters
    ----------
    path : str or PathLike
        An existing name (a missing one is the caller's message).
    expected, error
        As for :func:`check_input`.

    Yields
    ------
    BinaryIO
        The open file, closed when the block ends.

    Raises
    ------
    QpgError
        Of type ``error``: for a folder, a device or a socket (not opened), a FIFO nothing is
        written to in time, or a file that cannot be opened (``"cannot be read: Permission
        denied"``).
    """
    check_input(path, expected=expected, error=error, pipes=True)
    try:
        # O_NONBLOCK makes opening a FIFO return at once; a regular file ignores it
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise error(f"cannot be read: {exc.strerror}", path=path) from None
    try:
        mode = os.fstat(fd).st_mode
        if stat.S_ISFIFO(mode):
            _wait_for_writer(fd, path, error)
        elif not stat.S_ISREG(mode):  # replaced by a special file since it was looked at
            raise error(f"is not a regular file, expected {expected}", path=path)
        os.set_blocking(fd, True)
        file = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with file:
        yield file
