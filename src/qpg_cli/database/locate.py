"""Finding the database file (``--db``, ``$QPG_DB``, ``./db/``) and opening it, validated."""

from __future__ import annotations

import errno
import os
import re
from pathlib import Path

import h5py

from ..errors import DatabaseError
from ..inputs import check_input
from .reader import GestureDatabase
from .validate import _Validator


def locate_database(db: str | os.PathLike[str] | None = None) -> Path:
    """Find the database to use: ``db``, else ``$QPG_DB``, else the only ``*.h5`` in ``./db/``.

    Raises
    ------
    DatabaseError
        When none is found, or ``./db/`` holds several (they are listed).
    """
    if db is not None:
        path = Path(db)
    elif os.environ.get("QPG_DB"):
        path = Path(os.environ["QPG_DB"])
    else:
        found = sorted(Path("db").glob("*.h5"))
        if not found:
            raise DatabaseError(
                "no database given and none found in ./db/",
                hint="build one with 'qpg build-db CORPUS', or pass --db / set QPG_DB",
            )
        if len(found) > 1:
            names = ", ".join(str(p) for p in found)
            raise DatabaseError(
                f"several databases in ./db/ ({names})", hint="choose one with --db or QPG_DB"
            )
        path = found[0]
    check_input(path, expected="a database file", error=DatabaseError)  # a FIFO, a folder, ...
    if not path.is_file():
        raise DatabaseError("database file not found", path=path, hint="check --db or QPG_DB")
    return path


def _lock_errno(exc: OSError) -> int | None:
    """The errno of a failed file lock (``unable to lock file, errno = 11``), else None."""
    if isinstance(exc, BlockingIOError):
        return errno.EAGAIN
    found = re.search(r"unable to lock file, errno = (\d+)", str(exc))
    return int(found.group(1)) if found else None


def _check_file(path: Path) -> None:
    try:
        with open(path, "rb") as fh:
            magic = fh.read(8)
    except OSError as exc:
        raise DatabaseError(f"cannot be read: {exc.strerror}", path=path) from None
    if magic != b"\x89HDF\r\n\x1a\n":
        raise DatabaseError(
            "is not an HDF5 file, so not a qpg database",
            path=path,
            hint="build one with qpg build-db",
        )


def open_database(
    path: str | os.PathLike[str], *, require_complete: bool = True
) -> GestureDatabase:
    """Open and validate a database file.

    Raises
    ------
    DatabaseError
        For a missing, truncated or foreign file, or one of another schema version (both named).
    """
    path = Path(path)
    check_input(path, expected="a database file", error=DatabaseError)  # never opened: no hang
    if not path.is_file():
        raise DatabaseError("database file not found", path=path)
    _check_file(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise _open_error(path, exc) from None
    try:
        tables = _Validator(h5, path, complete=require_complete).run()
    except BaseException:
        h5.close()
        raise
    return GestureDatabase(path, h5, tables=tables)


def _open_error(path: Path, exc: OSError) -> DatabaseError:
    """Why HDF5 could not open a file that starts like one: a lock held by another process
    (the file may be healthy: never advise a rebuild for that), else truncation or damage."""
    code = _lock_errno(exc)
    if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
        return DatabaseError(
            "is locked: another process has it open for writing (a qpg build-db still running, "
            "or another program)",
            path=path,
            hint="wait until that process has closed it, then try again: the file itself may "
            "well be fine",
        )
    if code is not None:
        return DatabaseError(
            f"cannot be locked for reading: {os.strerror(code)} (the file system may not "
            "support locks)",
            path=path,
            hint="set HDF5_USE_FILE_LOCKING=FALSE to read it without a lock",
        )
    return DatabaseError(
        "cannot be opened as HDF5 (truncated or damaged?)",
        path=path,
        hint="rebuild it with qpg build-db",
    )
