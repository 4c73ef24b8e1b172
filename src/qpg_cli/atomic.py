"""Write files so that a reader never sees a partial result.

Every output of qpg is written to a temporary name in the destination folder and renamed over the
final name only when complete; an error or interruption leaves the old file (if any) untouched.

The temporary name is ``.<name>.qpg-<pid>-<host>-<random>.tmp``: recognisable, and it says which
process writes it. A process killed before its rename (``kill -9``, a lost machine) leaves its
file behind; the next write of the same output removes the ones whose writer is no longer
running (:func:`remove_stale_temporaries`). A failed write (full disk, file size limit) becomes
one :class:`~qpg_cli.errors.OutputError` naming the output and the cause.

The outputs of one run (a BVH and its trace) are renamed into place together, or none of them
(:func:`atomic_outputs`). A missing output folder is made only when its first file is written,
and removed again when that write fails: :func:`check_writable` checks before any work that it
could be made, and makes nothing.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import resource
import socket
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import OutputError, QpgError
from .outputs import special_kind

log = logging.getLogger("qpg")


def _missing_folders(path: Path) -> tuple[Path, list[str]]:
    """The nearest existing folder above ``path``, and the names of the folders below it that a
    write of ``path`` would have to create (outermost first)."""
    missing: list[str] = []
    folder = path.parent
    while True:
        try:
            st = os.stat(folder)
        except FileNotFoundError:
            if folder.parent == folder:
                raise OutputError("its folder cannot be found", path=path) from None
            missing.insert(0, folder.name)
            folder = folder.parent
            continue
        except NotADirectoryError:  # a file where a folder should be, further up
            st = None
        except OSError as exc:  # a path too long (ENAMETOOLONG), a loop of links, ...
            hint = "choose a shorter name" if exc.errno == errno.ENAMETOOLONG else None
            raise OutputError(f"cannot be written: {exc.strerror}", path=path, hint=hint) from None
        if st is None or not stat.S_ISDIR(st.st_mode):
            raise OutputError(
                "cannot be written: a file stands where its folder should be",
                path=path,
                hint="choose another name",
            )
        return folder, missing


def _check_names(path: Path, folder: Path, missing: list[str]) -> None:
    """Refuse a name (of the file, or of a folder to create) longer than the file system takes."""
    try:
        limit = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        limit = 255
    for name in [*missing, path.name]:
        size = len(os.fsencode(name))
        if size > limit:
            what = "its name" if name == path.name else f"the name of its folder {name[:20]}..."
            raise OutputError(
                f"cannot be written: {what} is {size} bytes long, the file system takes at "
                f"most {limit}",
                path=path,
                hint="choose a shorter name",
            )


def _check_target(path: Path) -> tuple[Path, list[str]]:
    """Refuse a ``path`` that is a folder, a special file or a read-only file, whose name is too
    long or whose folder cannot exist; return its nearest existing folder and the names of the
    folders a write of it makes."""
    folder, missing = _missing_folders(path)
    _check_names(path, folder, missing)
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
    if path.exists() and not os.access(path, os.W_OK):
        raise OutputError("exists and is not writable", path=path, hint="choose another -o")
    return folder, missing


def check_writable(path: str | os.PathLike[str]) -> Path:
    """Fail early, before any work, if ``path`` cannot be written.

    Nothing is created: the folders that ``path`` needs are made when it is written
    (:func:`atomic_path`). Here the nearest existing folder above it must take a new entry,
    which is tried (an empty file or folder, removed at once): permissions alone do not say
    that ``/proc`` or ``/sys`` refuse new files. Raises :class:`OutputError` naming the path.
    """
    path = Path(path)
    folder, missing = _check_target(path)
    if not os.access(folder, os.W_OK | os.X_OK):
        what = "its folder is not writable" if not missing else f"{folder} is not writable"
        raise OutputError(what, path=path, hint="choose another -o")
    try:  # what the write does first: a file in its folder, or the first folder it makes
        if missing:
            os.rmdir(tempfile.mkdtemp(prefix=".qpg-probe-", dir=folder))
        else:
            fd, probe = tempfile.mkstemp(prefix=_temporary_prefix(path), suffix=".tmp", dir=folder)
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise OutputError(
            f"cannot be written: {folder} takes no new files ({exc.strerror})",
            path=path,
            hint="write it elsewhere",
        ) from None
    return path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _host() -> str:
    # in the temporary name, so that a folder shared between machines (NFS) is only cleaned of
    # the temporaries of this machine's dead processes: another machine's pids mean nothing here
    return re.sub(r"[^A-Za-z0-9]+", "_", socket.gethostname()) or "host"


#: Bytes a temporary's name may take: a file system's usual NAME_MAX.
_NAME_MAX = 255


def _temporary_stem(path: Path) -> str:
    """``path``'s name as its temporaries spell it: cut (the same way for every writer) where
    the whole temporary name would be longer than a file system takes."""
    # ".<stem>.qpg-<pid, at most 10 digits>-<host>-<8 random>.tmp"
    room = _NAME_MAX - len(f"..qpg-{'0' * 10}-{_host()}-{'x' * 8}.tmp")
    stem = path.name
    while len(os.fsencode(stem)) > room:
        stem = stem[:-1]
    return stem


def _temporary_prefix(path: Path) -> str:
    return f".{_temporary_stem(path)}.qpg-{os.getpid()}-{_host()}-"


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
        rf"\.{re.escape(_temporary_stem(path))}\.qpg-(\d+)-{re.escape(_host())}-[A-Za-z0-9_]+\.tmp"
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


def make_folders(path: str | os.PathLike[str]) -> list[Path]:
    """Make the missing folders above ``path``, which must be a name a file can take.

    For a writer that needs its folder before the output itself (a build's scratch files);
    :func:`atomic_path` makes them itself.

    Returns
    -------
    list of Path
        The folders made, outermost first.
    """
    path = Path(path)
    folder, missing = _check_target(path)
    made = []
    for name in missing:
        folder = folder / name
        try:
            os.mkdir(folder)
        except FileExistsError:  # made meanwhile (or a ".." in the name)
            continue
        except OSError as exc:
            raise OutputError(f"cannot create its folder: {exc.strerror}", path=path) from None
        made.append(folder)
    return made


#: The temporaries of :class:`OutputGroup` outputs being written: :func:`atomic_path` writes
#: one of them directly (its group renames it), so that a writer that writes atomically itself
#: (:func:`~qpg_cli.bvh.write_bvh`) can write into a group.
_STAGED: set[Path] = set()


class OutputGroup:
    """The outputs of one run, each written under a temporary name; see :func:`atomic_outputs`."""

    def __init__(self) -> None:
        self._written: list[tuple[Path, Path]] = []  # (output, its finished temporary)
        self._made: list[Path] = []  # the folders this group created, outermost first

    @contextlib.contextmanager
    def path(self, path: str | os.PathLike[str]) -> Iterator[Path]:
        """Yield a temporary path next to ``path``, renamed to it when the whole group succeeds.

        The folders ``path`` needs are made first. A write that fails for lack of space or a file
        size limit raises :class:`OutputError` naming ``path``; the temporary is removed.
        """
        path = Path(path)
        self._made += make_folders(path)
        remove_stale_temporaries(path)
        try:
            fd, name = tempfile.mkstemp(
                prefix=_temporary_prefix(path), suffix=".tmp", dir=path.parent
            )
        except OSError as exc:  # /proc, /sys, a folder made read-only since the check
            raise OutputError(
                f"cannot be written: {exc.strerror}", path=path, hint="write it elsewhere"
            ) from None
        os.close(fd)
        tmp = Path(name)
        _STAGED.add(tmp)
        try:
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; outputs follow the umask
            yield tmp
        except BaseException as exc:
            error = write_error(exc, path=path, written=tmp)
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            if error is not None:
                raise error from None
            raise
        finally:
            _STAGED.discard(tmp)
        self._written.append((path, tmp))

    @contextlib.contextmanager
    def text(self, path: str | os.PathLike[str], *, newline: str | None = "\n") -> Iterator:
        """Open a text file of the group for writing (see :meth:`path`)."""
        with self.path(path) as tmp, open(tmp, "w", encoding="utf-8", newline=newline) as fh:
            yield fh

    def _commit(self) -> None:
        for path, _ in self._written:  # before any rename: all of them or none
            kind = special_kind(path)
            if kind is not None:  # it appeared while we wrote: never rename over it
                raise OutputError(
                    f"became {kind} while it was written; it was left as it is", path=path
                )
        renamed: list[Path] = []  # the outputs that did not exist before
        for path, tmp in self._written:
            new = not os.path.lexists(path)
            try:
                os.replace(tmp, path)
            except OSError as exc:
                for done in renamed:  # the group's new files go again (replaced ones cannot)
                    with contextlib.suppress(OSError):
                        done.unlink()
                raise OutputError(
                    f"could not be renamed into place: {exc.strerror}", path=path
                ) from None
            if new:
                renamed.append(path)

    def _discard(self) -> None:
        for _, tmp in self._written:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        for folder in reversed(self._made):
            with contextlib.suppress(OSError):  # not empty: someone else writes there too
                folder.rmdir()


@contextlib.contextmanager
def atomic_outputs() -> Iterator[OutputGroup]:
    """Write several outputs (a BVH and its trace) all or none.

    Each output is written to a temporary (:meth:`OutputGroup.path`, :meth:`OutputGroup.text`)
    and all are renamed into place when the block succeeds. If anything fails, including an
    output that became a folder or a device meanwhile (checked for all before the first rename),
    every temporary and every folder the group made is removed, and files that existed are
    unchanged.

    Examples
    --------
    >>> with atomic_outputs() as outputs:  # doctest: +SKIP
    ...     with outputs.path("out.bvh") as tmp:
    ...         write_bvh(tmp, motion)
    ...     with outputs.text("out.trace.json") as fh:
    ...         json.dump(trace, fh)
    """
    group = OutputGroup()
    try:
        yield group
        group._commit()
    except BaseException:
        group._discard()
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block succeeds.

    The temporary file is removed if the block raises (including KeyboardInterrupt), and so are
    the folders it made. Stale temporaries of ``path`` (from killed writers) are removed first.
    A write that fails for lack of space or a file size limit raises :class:`OutputError`; so
    does ``path`` being a folder, a device, a FIFO or a socket (checked again just before the
    rename). A ``path`` that is a temporary of :func:`atomic_outputs` is written directly.
    """
    if Path(path) in _STAGED:  # its group renames it, and says what failed
        yield Path(path)
        return
    with atomic_outputs() as group, group.path(path) as tmp:
        yield tmp


@contextlib.contextmanager
def atomic_text(path: str | os.PathLike[str], *, newline: str | None = "\n") -> Iterator:
    """Open a text file for writing atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline=newline) as fh:
        yield fh
