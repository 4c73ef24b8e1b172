"""The output formats of a match, by the output's suffix: the one place that maps a suffix to
its writer.

=========  ==========  ==================================================================
format     suffix      what is written
=========  ==========  ==================================================================
``bvh``    ``.bvh``    the motion as BVH (any name that is not one of the others, as before)
``npz``    ``.npz``    a BEAT2 motion file (SMPL-X; only from a BEAT2 database), 30 fps
``vrma``   ``.vrma``   VRM Animation, for any VRM 1.0 avatar (not with ``--target``)
=========  ==========  ==================================================================

``qpg match`` takes the format from ``-o``'s suffix (or ``--format``), ``qpg match-many`` from
``--format`` (``OUT_DIR/<stem>.<suffix>``), the Python API from ``out``'s suffix and the service
from its ``format`` query parameter. What a format cannot hold is refused by
:func:`check_format` before any work. The writers write to the path they are given (a temporary
of :func:`~qpg_cli.atomic.atomic_outputs`), so that an output and its trace are written all or
none.

Standard library only at import (``qpg --help`` lists the formats without numpy); each writer
imports what it needs.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import InputError

if TYPE_CHECKING:
    import numpy as np

    from .bvh import BvhMotion

PathLike = str | os.PathLike[str]

#: The frame rate of a BEAT2 npz (the dataset's ``mocap_frame_rate``).
NPZ_FPS = 30.0


@dataclass(frozen=True)
class OutputBody:
    """What a writer needs besides the motion.

    Attributes
    ----------
    duration : float
        Seconds of speech: an npz has exactly ``round(duration × 30)`` frames.
    betas : np.ndarray or None
        The body shape an npz stores (the speaker's; a BEAT2 database's), else None.
    """

    duration: float
    betas: np.ndarray | None = None


def _write_bvh(path: Path, motion: BvhMotion, body: OutputBody) -> None:
    from .bvh import write_bvh

    write_bvh(path, motion)


def _write_npz(path: Path, motion: BvhMotion, body: OutputBody) -> None:
    from .smplx.beat2_npz import write_beat2_npz
    from .smplx.convert import bvh_to_beat2

    # trans: the pelvis's displacement from its rest position on the output skeleton, which is
    # the speaker's; the jaw and eyes at rest (qpg has no face), expressions zero
    take = bvh_to_beat2(motion, betas=body.betas, duration=body.duration, face_at_rest=True)
    write_beat2_npz(path, take)


def _write_vrma(path: Path, motion: BvhMotion, body: OutputBody) -> None:
    from .retarget.vrma import write_vrma

    write_vrma(path, motion)


@dataclass(frozen=True)
class OutputFormat:
    """One output format (see the module's table).

    Attributes
    ----------
    name : str
        ``"bvh"``, ``"npz"`` or ``"vrma"``: ``--format``'s word.
    suffix : str
        The file name's suffix, ``".bvh"``.
    what : str
        In words, for messages.
    media_type : str
        The service's response type.
    binary : bool
        Bytes rather than text.
    fps : float or None
        The frame rate the format always has (an npz's 30); None: the match's.
    write : callable
        ``write(path, motion, body)``: writes the file at ``path`` (a temporary name).
    """

    name: str
    suffix: str
    what: str
    media_type: str
    binary: bool
    fps: float | None
    write: Callable[[Path, BvhMotion, OutputBody], None]


#: The formats, by name; the first is the default.
FORMATS: dict[str, OutputFormat] = {
    f.name: f
    for f in (
        OutputFormat("bvh", ".bvh", "BVH", "text/plain; charset=utf-8", False, None, _write_bvh),
        OutputFormat(
            "npz", ".npz", "BEAT2 npz", "application/octet-stream", True, NPZ_FPS, _write_npz
        ),
        OutputFormat(
            "vrma", ".vrma", "VRM Animation", "model/gltf-binary", True, None, _write_vrma
        ),
    )
}
#: ``--format``'s words, the default first.
FORMAT_NAMES = tuple(FORMATS)
DEFAULT_FORMAT = FORMATS[FORMAT_NAMES[0]]


def format_named(name: str) -> OutputFormat:
    """The format called ``name`` (any case); an InputError listing the formats otherwise."""
    found = FORMATS.get(str(name).strip().lower())
    if found is None:
        raise InputError(f"unknown output format {name!r}", hint=f"use {', '.join(FORMAT_NAMES)}")
    return found


def format_of(path: PathLike | None) -> OutputFormat:
    """The format an output name asks for, by its suffix (any case); a name with another
    suffix, no suffix or ``-`` is a BVH, as every output was before there were others."""
    if path is None:
        return DEFAULT_FORMAT
    suffix = Path(path).suffix.lower()
    return next((f for f in FORMATS.values() if f.suffix == suffix), DEFAULT_FORMAT)


def check_format(
    fmt: OutputFormat,
    *,
    out: PathLike | None,
    layout: str,
    database: PathLike,
    target: PathLike | None,
) -> None:
    """Refuse, before any work, an output its format cannot hold.

    Parameters
    ----------
    fmt : OutputFormat
    out : path or None
        The output, to name it (None: the service's response, or no file).
    layout : str
        The database's body layout (``"beat"``, ``"beat2"``; :mod:`qpg_cli.layout`).
    database : path
        The database, to name it.
    target : path or None
        The character asked for (``--target``).

    Raises
    ------
    InputError
        An npz from a database that is not a BEAT2 one; an npz or a VRM Animation with a
        target (both have their own skeleton).
    QpgError
        A VRM Animation without pygltflib installed.
    """
    if fmt.name == "npz" and layout != "beat2":
        raise InputError(
            f"a BEAT2 npz holds SMPL-X motion, and {database} is a {layout.upper()} database, "
            "not a BEAT2 one",
            path=out,
            hint="write a .bvh or a .vrma, or match with a database built from a BEAT2 folder",
        )
    if target is not None and fmt.name != "bvh":
        kind = "plays on any VRM avatar" if fmt.name == "vrma" else "is on the SMPL-X skeleton"
        raise InputError(
            f"--target gives a BVH character, but a {fmt.what} {kind}",
            path=out,
            hint=f"leave out --target for a {fmt.suffix}, or write a .bvh",
        )
    if fmt.name == "vrma":
        from .retarget.vrma import gltf_writer

        gltf_writer()  # a missing optional dependency is said before any work
