"""Refuse outputs that would destroy an input, another output, or something that is not a file.

Every output of qpg is written under a temporary name and renamed over its final name
(:mod:`qpg_cli.atomic`). A rename replaces whatever has that name: the recording the command is
reading, its transcript, the database, the BVH just written under another option, or a device
node such as ``/dev/full``. Each writing command therefore calls :func:`check_outputs` before any
work. Names are compared after resolving links and ``..`` (:func:`os.path.realpath`) and, for
files that exist, by their (device, inode) pair, so that neither a symbolic link, a hard link nor
another spelling of the same path hides that two names are one file. Standard output, where a
command writes there (``-o -``), is compared by its (device, inode) when it is a regular file: the
shell opened it (``>> in.wav``, ``1<> in.wav``), and qpg would write into that file itself.
"""

from __future__ import annotations

import os
import stat
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

from .errors import OutputError

#: The output name that means standard output, where a command supports it.
STDOUT = "-"

PathLike = str | os.PathLike[str]
#: Paths to check: a mapping from a label (an option such as ``"--trace"``, or a parameter
#: name) to a path, or an iterable of paths or of ``(label, path)`` pairs (where a label
#: repeats). ``None`` paths (an output not asked for) are skipped.
PathSet = Mapping[str, PathLike | None] | Iterable[PathLike | tuple[str, PathLike | None] | None]

_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISSOCK, "a socket"),
)


def special_kind(path: PathLike) -> str | None:
    """What ``path`` is when it exists and is not a regular file, e.g. ``"a character device"``.

    Returns None for a regular file (or a link to one) and for a name that does not exist.
    """
    try:
        mode = os.stat(path).st_mode  # follows links: a link to /dev/null is a device here
    except (OSError, ValueError):
        return None
    if stat.S_ISREG(mode):
        return None
    return next((kind for test, kind in _KINDS if test(mode)), "not a regular file")


def _stdout_ident() -> tuple[int, int] | None:
    """(st_dev, st_ino) of standard output when it is a regular file; None for a pipe, a
    terminal, a device or a stream that has no descriptor."""
    try:
        st = os.fstat(sys.stdout.fileno())
    except (AttributeError, OSError, ValueError):  # None, a StringIO, a closed stream
        return None
    return (st.st_dev, st.st_ino) if stat.S_ISREG(st.st_mode) else None


@dataclass(frozen=True)
class _File:
    label: str | None
    path: Path
    real: str | None  # None: standard output, which has no name
    ident: tuple[int, int] | None  # (st_dev, st_ino) of an existing file

    def same(self, other: _File) -> bool:
        if self.real is not None and self.real == other.real:
            return True
        return self.ident is not None and self.ident == other.ident

    def describe(self, role: str, other: _File) -> str:
        """``the --db input`` / ``another output``, with its own spelling where it differs."""
        if self.real is None:
            return f"the {self.label} output, standard output"
        if self.label:
            name = f"the {self.label} {role}"
        else:
            name = "an input" if role == "input" else "another output"
        return name if str(self.path) == str(other.path) else f"{name} {self.path}"

    def subject(self) -> str:
        """How a message starts: ``the --trace output is`` or ``is``."""
        return f"the {self.label} output is" if self.label else "is"


def _files(paths: PathSet, *, stdout: str | None = None) -> list[_File]:
    if isinstance(paths, Mapping):
        pairs = list(paths.items())
    else:
        pairs = [p if isinstance(p, tuple) else (None, p) for p in paths]
    files = []
    for label, p in pairs:
        if p is None:
            continue
        if stdout is not None and label == stdout and str(p) == STDOUT:
            files.append(_File(label, Path(STDOUT), None, _stdout_ident()))
            continue
        try:
            st = os.stat(p)
            ident = (st.st_dev, st.st_ino)
        except (OSError, ValueError):
            ident = None  # not there (yet): compared by its resolved name only
        files.append(_File(label, Path(p), os.path.realpath(p), ident))
    return files


def check_outputs(
    outputs: PathSet, inputs: PathSet = (), *, stdout: str | None = None
) -> list[Path]:
    """Refuse, before any work, outputs that would destroy an input, each other or a special file.

    Parameters
    ----------
    outputs : mapping of label to path, or iterable of paths or (label, path) pairs
        Every file the command will write (``None`` paths are skipped). The labels, such as
        ``"-o"`` or ``"--trace"``, name the option in the messages.
    inputs : mapping of label to path, or iterable of paths or (label, path) pairs
        Every file the command reads. An input that does not exist is compared by name only.
    stdout : str, optional
        The label of the output that may be ``-``, standard output (``"-o"``): refused only
        when standard output is a regular file that is an input or another output.

    Returns
    -------
    list of Path
        The outputs checked, in order.

    Raises
    ------
    OutputError
        For an output that is one of the inputs, that is another of the outputs, or that exists
        and is not a regular file (a folder, a device, a FIFO, a socket), and for ``-`` where
        ``stdout`` does not name its option.
    """
    sources = _files(inputs)
    checked: list[_File] = []
    for out in _files(outputs, stdout=stdout):
        if out.real is None:  # standard output: the file the shell opened, if it is one
            for source in sources:
                if out.same(source):
                    raise OutputError(
                        f"the {out.label} output is also {source.describe('input', out)}: "
                        "writing it would destroy that input",
                        path="standard output",
                        hint=f"send standard output to a new file or a pipe, or give {out.label} "
                        "a file name",
                    )
            checked.append(out)
            continue
        if str(out.path) == STDOUT:
            raise OutputError(
                f"{out.subject()} '-', but standard output cannot take it here",
                path=out.path,
                hint="give a file name; ./- names a file called '-'",
            )
        kind = special_kind(out.path)
        if kind == "a folder":
            raise OutputError(f"{out.subject()} a folder, expected a file name", path=out.path)
        if kind is not None:
            # the rename that makes a write atomic would replace the device node itself
            raise OutputError(
                f"{out.subject()} {kind}, not a regular file: qpg writes a new file and renames "
                "it over the old name, which would replace it",
                path=out.path,
                hint="give the name of a regular file",
            )
        for source in sources:
            if out.same(source):
                raise OutputError(
                    f"{out.subject()} also {source.describe('input', out)}: writing it would "
                    "destroy that input",
                    path=out.path,
                    hint="choose another output name",
                )
        for other in checked:
            if out.same(other):
                raise OutputError(
                    f"{out.subject()} also {other.describe('output', out)}: one would overwrite "
                    "the other",
                    path=out.path,
                    hint="give each output its own name",
                )
        checked.append(out)
    return [f.path for f in checked]
