"""Write files so that a reader never sees a partial result.

Every output of qpg is written to a temporary name in the destination folder and renamed over the
final name only when complete; an error or interruption leaves the old file (if any) untouched.

The temporary name is ``.<name>.qpg-<pid>-<host>-<random>.tmp``: recognisable, and it says which
process writes it. A process killed before its rename (``kill -9``, a lost machine) leaves its
file behind; the next write of the same output removes the ones whose writer is no longer
running (:func:`remove_stale_temporaries`). A failed write (full disk, file size limit) becomes
one :class:`~qpg_cli.errors.OutputError` naming the output and the cause.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import resource
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import OutputError, QpgError
from .outputs import special_kind

log = logging.getLogger("qpg")


def check_writable(path: str | os.PathLike[str]) -> Path:
    """Fail early, before any work, if ``path`` cannot be created.

    Creates missing parent folders. Raises :class:`OutputError` naming the path otherwise.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputError("is a folder, expected a file name", path=path)
    kind = special_kind(path)
    if kind is not None:  # the rename would replace the device node, FIFO or socket itself
        raise OutputError(
            f"is {kind}, not a regular file: qpg writes a new file and renames it over the old "
            "name, which would replace it",
            path=path,
            hint="give the name of a regular file",
        )
    parent = path.parent if str(path.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create its folder: {exc.strerror}", path=path) from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError("its folder is not writable", path=path, hint="choose another -o")
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError("exists and is not writable", path=path, hint="choose another -o")
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _host() -> str:
    # in the temporary name, so that a folder shared between machines (NFS) is only cleaned of
    # the temporaries of this machine's dead processes: another machine's pids mean nothing here
    return re.sub(r"[^A-Za-z0-9]+", "_", socket.gethostname()) or "host"


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}.qpg-{os.getpid()}-{_host()}-"


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user
        return True
    except OverflowError:
        return False
    return True


def remove_stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files of ``path`` left by writers that no longer run.

    Staleness is decided by the pid in the name (not by a lock on the file: HDF5 takes its own
    ``flock`` on the files it writes, which a lock of ours would block): a temporary of this
    machine whose pid is not a running process is stale. A pid reused by another process only
    delays the removal to a later write, it never removes a live writer's file. Temporaries of
    other machines, of live processes and of older qpg versions (``.<name>.<random>.tmp``) are
    left alone.

    Returns
    -------
    list of Path
        The files removed.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    pattern = re.compile(
        rf"\.{re.escape(path.name)}\.qpg-(\d+)-{re.escape(_host())}-[A-Za-z0-9_]+\.tmp"
    )
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return removed
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m is None or not entry.is_file(follow_symlinks=False) or _alive(int(m.group(1))):
            continue
        with contextlib.suppress(FileNotFoundError):  # another run may have removed it first
            os.unlink(entry.path)
            removed.append(Path(entry.path))
            log.debug("removed %s, left by a writer that no longer runs", entry.path)
    return removed


#: errno values that mean the write itself failed (not the program, not its input).
_WRITE_ERRNOS = {errno.EFBIG, errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EIO}
_WRITE_HINTS = {
    errno.EFBIG: "the file size limit (ulimit -f) is below the output's size: raise it",
    errno.ENOSPC: "free some disk space, or write it elsewhere",
    errno.EDQUOT: "free some of your disk quota, or write it elsewhere",
    errno.EROFS: "write it to another file system",
    errno.EIO: "check the disk, or write it elsewhere",
}


def _chain(exc: BaseException) -> Iterator[BaseException]:
    seen: set[int] = set()
    todo = [exc]
    while todo:
        e = todo.pop()
        if id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo += [c for c in (e.__cause__, e.__context__) if c is not None]


def _write_errno(exc: BaseException, tmp: Path) -> int | None:
    """The errno of a failed write, when ``exc`` is one; None for any other error."""
    for e in _chain(exc):
        if isinstance(e, OSError) and e.errno in _WRITE_ERRNOS:
            return e.errno
    if not isinstance(exc, OSError | RuntimeError):
        return None
    # h5py (RuntimeError "... errno = 27 ...") and libsndfile ("System error") hide the errno
    for e in _chain(exc):
        m = re.search(r"errno = (\d+)", str(e))
        if m and int(m.group(1)) in _WRITE_ERRNOS:
            return int(m.group(1))
    # ... or drop it: then ask the system whether the size limit or the disk was reached
    try:
        size = tmp.stat().st_size
    except OSError:
        size = 0
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and size >= limit:
        return errno.EFBIG
    free = free_space(tmp.parent)
    return errno.ENOSPC if free is not None and free < 1 << 20 else None


def free_space(folder: str | os.PathLike[str]) -> int | None:
    """Bytes this process may still write on the file system of ``folder`` (root may use the
    blocks reserved for it); None when the system does not say."""
    try:
        fs = os.statvfs(folder)
    except OSError:
        return None
    return (fs.f_bfree if os.geteuid() == 0 else fs.f_bavail) * fs.f_frsize


def _write_failed(path: Path, code: int) -> OutputError:
    kept = "the previous file is unchanged" if path.exists() else "nothing was left behind"
    return OutputError(
        f"could not be written: {os.strerror(code)} ({errno.errorcode.get(code, code)}); {kept}",
        path=path,
        hint=_WRITE_HINTS.get(code),
    )


def write_error(
    exc: BaseException,
    *,
    path: str | os.PathLike[str],
    written: str | os.PathLike[str] | None = None,
) -> OutputError | None:
    """The :class:`OutputError` of ``exc`` when it is a failed write of ``path`` (full disk,
    file size limit, ...), as :func:`atomic_path` raises it; None for any other error.

    ``written`` is the file the write went to (default ``path``): when ``exc`` hides its errno,
    its size is compared with the file size limit.
    """
    if not isinstance(exc, Exception) or isinstance(exc, QpgError):
        return None
    code = _write_errno(exc, Path(written if written is not None else path))
    return None if code is None else _write_failed(Path(path), code)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block succeeds.

    The temporary file is removed if the block raises (including KeyboardInterrupt). Stale
    temporaries of ``path`` (from killed writers) are removed first. A write that fails for
    lack of space or a file size limit raises :class:`OutputError`; so does ``path`` being a
    folder, a device, a FIFO or a socket (checked again just before the rename).
    """
    path = check_writable(path)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(prefix=_temporary_prefix(path), suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        os.chmod(tmp_path, 0o666 & ~_umask())  # mkstemp makes 0600; outputs follow the umask
        yield tmp_path
        kind = special_kind(path)
        if kind is not None:  # it appeared while we wrote: never rename over it
            raise OutputError(
                f"became {kind} while it was written; it was left as it is", path=path
            )
        try:
            os.replace(tmp_path, path)
        except OSError as exc:
            raise OutputError(
                f"could not be renamed into place: {exc.strerror}", path=path
            ) from None
    except BaseException as exc:
        error = write_error(exc, path=path, written=tmp_path)
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if error is not None:
            raise error from None
        raise


@contextlib.contextmanager
def atomic_text(path: str | os.PathLike[str], *, newline: str | None = "\n") -> Iterator:
    """Open a text file for writing atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline=newline) as fh:
        yield fh
