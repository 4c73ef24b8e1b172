"""Read numeric arrays from an ``.npz`` file one key at a time, never unpickling anything.

An ``.npz`` is a zip archive of ``<key>.npy`` members. SMPL-X model files also hold object arrays
(pickled Python objects); loading one would run code from the file. Each member's header is read
first, so an object array is refused by its dtype before any of its bytes are parsed, and arrays
are read with ``allow_pickle=False``; members that are not asked for are never opened.
"""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path
from types import TracebackType

import numpy as np

from ..errors import InputError

_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")  # an archive with members, an empty archive
_NPY_MAGIC = b"\x93NUMPY"
_READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error)


def file_kind(path: str | os.PathLike[str]) -> str:
    """What a file is by its first bytes: ``"npz"``, ``"npy"``, ``"pickle"`` or ``"other"``.

    Raises
    ------
    OSError
        When the file cannot be opened.
    """
    with open(path, "rb") as fh:
        head = fh.read(8)
    if head.startswith(_ZIP_MAGICS):
        return "npz"
    if head.startswith(_NPY_MAGIC):
        return "npy"
    if head[:1] == b"\x80" or head[:1] in (b"(", b"}", b"]"):  # pickle protocols 0-5
        return "pickle"
    return "other"


class NpzReader:
    """An open ``.npz`` file whose arrays are read on request (use as a context manager).

    Parameters
    ----------
    path : str or PathLike
    error : type of InputError
        The error raised for any problem, with ``path`` as its path.
    what : str
        What the file should be, e.g. ``"a BEAT2 motion file"``, for the messages.
    hint : str, optional
        Added to every message.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        error: type[InputError],
        what: str,
        hint: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.error = error
        self.hint = hint
        try:
            kind = file_kind(self.path)
        except OSError as exc:
            reason = "does not exist" if not self.path.exists() else "cannot be read"
            raise error(
                f"{reason} ({exc.strerror}); expected {what}", path=path, hint=hint
            ) from None
        if kind == "pickle":
            raise error(
                f"is a Python pickle, not an npz: qpg never unpickles files; expected {what}",
                path=path,
                hint=hint,
            )
        if kind != "npz":
            found = "a single .npy array" if kind == "npy" else "not an npz (zip) file"
            raise error(f"is {found}; expected {what}", path=path, hint=hint)
        try:
            self._zip = zipfile.ZipFile(self.path)
            names = self._zip.namelist()
        except _READ_ERRORS as exc:
            raise error(f"is a damaged npz (zip) file: {exc}", path=path, hint=hint) from None
        self._members = {n[: -len(".npy")]: n for n in names if n.endswith(".npy")}

    @property
    def keys(self) -> frozenset[str]:
        """The names of the arrays in the file."""
        return frozenset(self._members)

    def header(self, key: str) -> tuple[tuple[int, ...], np.dtype]:
        """Shape and dtype of array ``key``, read from its header only; an error for an array
        of Python objects (which is never unpickled)."""
        try:
            with self._zip.open(self._members[key]) as fh:
                version = np.lib.format.read_magic(fh)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
        except _READ_ERRORS as exc:
            raise self.error(
                f"array {key!r} cannot be read: {exc}", path=self.path, hint=self.hint
            ) from None
        if np.dtype(dtype).hasobject:
            raise self.error(
                f"array {key!r} holds Python objects (pickled data), which qpg never unpickles",
                path=self.path,
                hint=self.hint,
            )
        return tuple(shape), np.dtype(dtype)

    def array(self, key: str) -> np.ndarray:
        """Array ``key``, read without unpickling."""
        self.header(key)  # refuses an object array before any of its data is read
        try:
            with self._zip.open(self._members[key]) as fh:
                return np.lib.format.read_array(fh, allow_pickle=False)
        except _READ_ERRORS as exc:
            raise self.error(
                f"array {key!r} cannot be read: {exc}", path=self.path, hint=self.hint
            ) from None

    def close(self) -> None:
        self._zip.close()

    def __enter__(self) -> NpzReader:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
