"""HDF5 files written so that a full disk or a file size limit is one error, never a crash.

HDF5 does not recover from a write that fails: closing the file then fails half-way, having
freed part of its state, and the next close, or the interpreter's exit, crashes the process
(h5py issues 914 and 2160; measured with HDF5 2.0 under ``ulimit -f``: a segmentation fault, after
pages of "Exception ignored" tracebacks from the objects h5py frees). So HDF5 is never let to
meet one:

- :class:`HDF5Writer` writes through a Python file object (h5py's ``fileobj`` driver) that keeps
  a failed write to itself and drops the later ones: HDF5 closes the file as usual, and
  :meth:`HDF5Writer.check` raises the failure. For the files whose bytes are free (the build's
  scratch files, the training checkpoints): that driver lays the same values out in other bytes
  than HDF5's own.
- :class:`Room`, before each large write to a file of HDF5's own driver (the database, whose
  bytes must not change), raises the failure that the write would meet, while HDF5 can still
  close the file.

The ``OSError`` raised names the file and keeps the errno (EFBIG, ENOSPC, ...), so that
:func:`~qpg_cli.atomic.write_error` turns it into the one-line error of any other output.
"""

from __future__ import annotations

import errno
import io
import os
import resource
import weakref
from pathlib import Path
from types import TracebackType

import h5py

from .atomic import free_space

__all__ = ["HDF5Writer", "Room"]


class _KeepFailure(io.RawIOBase):
    """The file under an :class:`HDF5Writer`: a write that fails is kept in :attr:`failure` and
    the later writes are dropped, so that HDF5 sees none fail."""

    def __init__(self, path: Path, *, create: bool) -> None:
        super().__init__()
        self._file = open(path, "w+b" if create else "r+b", buffering=0)  # noqa: SIM115
        self.failure: OSError | None = None

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def fileno(self) -> int:
        return self._file.fileno()

    def seek(self, offset: int, whence: int = os.SEEK_SET) -> int:
        return self._file.seek(offset, whence)

    def tell(self) -> int:
        return self._file.tell()

    def readinto(self, buffer: memoryview) -> int:  # type: ignore[override]
        # h5py ignores the count: past the end (or what a dropped write left), zeros, as HDF5's
        # own driver reads there
        view = memoryview(buffer).cast("B")
        got = self._file.readinto(view) or 0
        view[got:] = bytes(len(view) - got)
        return len(view)

    def write(self, data: memoryview) -> int:  # type: ignore[override]
        view = memoryview(data).cast("B")
        if self.failure is None:
            try:
                done = 0
                while done < len(view):  # a write cut by the size limit writes a part first
                    done += self._file.write(view[done:])
            except OSError as exc:
                self.failure = exc
        return len(view)  # h5py ignores it: HDF5 takes every write as done

    def truncate(self, size: int | None = None) -> int:
        if self.failure is None:
            try:
                return self._file.truncate(size)
            except OSError as exc:
                self.failure = exc
        return self.tell() if size is None else size

    def flush(self) -> None:
        pass  # unbuffered

    def close(self) -> None:
        self._file.close()
        super().close()


class HDF5Writer:
    """``path`` open for writing as an HDF5 file, :attr:`file`, that a failed write cannot crash.

    Parameters
    ----------
    path : path
        The file.
    mode : {"w", "r+"}
        ``"w"`` creates (or truncates) it; ``"r+"`` continues an existing one.

    Used as a context manager it gives :attr:`file`, closes it at the end and then raises the
    failed write, if any (also when the block raised: the write caused what followed). The file
    is left in place for the caller, who removes it.
    """

    def __init__(self, path: str | os.PathLike[str], *, mode: str = "w") -> None:
        if mode not in ("w", "r+"):
            raise ValueError(f"mode {mode!r}: use 'w' or 'r+'")
        self.path = Path(path)
        self._sink = _KeepFailure(self.path, create=mode == "w")
        try:
            self.file = h5py.File(self._sink, mode)
        except BaseException:
            self._sink.close()
            raise

    @property
    def failure(self) -> OSError | None:
        """The write that failed, as an ``OSError`` naming the file; None if none did (a file
        with one is not what was written)."""
        kept = self._sink.failure
        return None if kept is None else OSError(kept.errno, kept.strerror, str(self.path))

    def check(self) -> None:
        """Raise :attr:`failure`, if there is one."""
        failure = self.failure
        if failure is not None:
            raise failure from self._sink.failure

    def close(self) -> None:
        """Close the HDF5 file and the file under it (again: nothing); does not :meth:`check`."""
        try:
            if self.file.id.valid:
                self.file.close()
        finally:
            if not self._sink.closed:
                self._sink.close()

    def __enter__(self) -> h5py.File:
        return self.file

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
        self.check()


#: Room kept for the metadata HDF5 allocates between two checks (object headers, chunk index
#: nodes, the small writes no check precedes).
_METADATA = 1 << 20


class Room:
    """Checks, before each large write to ``file`` (open with HDF5's own driver), that the file
    size limit and the disk leave room for it and for what HDF5 still holds.

    Every write HDF5 makes lies below its end of allocated space, but for what it allocates
    next: the metadata of new objects and the chunks that the cache of a chunked dataset holds
    until the dataset is closed (at most ``rdcc_nbytes`` each, and never more than what was
    written into it). :meth:`check` raises the ``OSError`` of a write past the file size limit
    (EFBIG) or onto a full disk (ENOSPC) while all this still fits, so that HDF5 never meets
    one and the file closes as usual. It refuses only within about a MiB (and the caches' data)
    of the limit or of a full disk, where the write might have fitted.
    """

    def __init__(self, file: h5py.File) -> None:
        self.file = file
        self.path = Path(file.filename)
        self._cache = int(file.id.get_access_plist().get_cache()[2])
        #: the chunked datasets written into and still open, and what their caches may hold
        self._held: list[tuple[weakref.ref, int]] = []

    def check(self, nbytes: int, *, into: h5py.Dataset | None = None) -> None:
        """Raise the ``OSError`` that writing ``nbytes`` more (into ``into``, when it is a
        chunked dataset that stays open for more writes) could meet."""
        self._held = [(ref, n) for ref, n in self._held if ref() is not None]
        held = sum(n for _, n in self._held)
        if into is not None and into.chunks is not None:
            mine = [k for k, (ref, _) in enumerate(self._held) if ref() is into]
            before = self._held.pop(mine[0])[1] if mine else 0
            self._held.append((weakref.ref(into), min(before + nbytes, self._cache)))
        end = self.file.id.get_filesize()  # HDF5's end of allocated space (or of the file)
        ahead = nbytes + held + _METADATA
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY and end + ahead > limit:
            raise OSError(errno.EFBIG, os.strerror(errno.EFBIG), str(self.path))
        free = free_space(self.path.parent)
        # below the end, what is allocated but not yet on disk takes blocks too
        stored = os.stat(self.path).st_blocks * 512
        if free is not None and max(end - stored, 0) + ahead > free:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(self.path))
