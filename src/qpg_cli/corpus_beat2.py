"""BEAT2 corpora: find the takes of a ``beat_english_v2.0.0`` folder and their split.

A BEAT2 root holds ``smplxflame_30/<id>.npz`` (SMPL-X motion at 30 fps), ``wave16k/<id>.wav``,
``textgrid/<id>.TextGrid`` and ``train_test_split.csv`` (columns ``id,type``, type ``train``,
``val``, ``test`` or ``additional``); ``sem/``, ``weights/`` and the rest are not used. ``<id>``
is a BEAT take name, ``2_scott_0_1_1``. As the dataset's loaders do, a speaker is the integer
before the first ``_``, and ``additional`` takes are left out unless asked for (then they train).
Only names are looked at here; :func:`qpg_cli.smplx.beat2_npz.beat2_frames` checks a motion file
without reading its motion.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from .constants import SPLITS
from .corpus import Take, TakeName, parse_take_name, read_split_file
from .errors import CorpusError

Warn = Callable[[str], None]

#: The folders of a BEAT2 root: motion, audio, transcripts.
MOTION_DIR = "smplxflame_30"
AUDIO_DIR = "wave16k"
TEXT_DIR = "textgrid"
#: BEAT2's split file.
SPLIT_FILE = "train_test_split.csv"


@dataclass(frozen=True)
class Beat2Take:
    """The files of one BEAT2 take.

    Attributes
    ----------
    stem : str
        ``<id>``, e.g. ``"2_scott_0_1_1"``.
    name : TakeName or None
        Parsed fields; None when the id is not a BEAT name.
    npz, wav, transcript : Path or None
        Motion, audio and TextGrid.
    split : str
        ``train``, ``val``, ``test`` or ``unused`` (``additional``, or not in the csv).
    listed : str or None
        The csv's split for the take, ``unused`` for ``additional``; None when it is not listed.
    """

    stem: str
    name: TakeName | None
    npz: Path | None
    wav: Path | None
    transcript: Path | None
    split: str
    listed: str | None

    @property
    def complete(self) -> bool:
        """True when both the motion and the audio are there."""
        return self.npz is not None and self.wav is not None


def is_beat2_root(root: str | os.PathLike[str]) -> bool:
    """Whether ``root`` is a BEAT2 folder: it has a ``smplxflame_30/`` folder."""
    return (Path(root) / MOTION_DIR).is_dir()


def _files(folder: Path, suffix: str) -> dict[str, Path]:
    """``{stem: path}`` of the non-hidden files of ``folder`` ending in ``suffix`` (any case)."""
    if not folder.is_dir():
        return {}
    found = {}
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        name = entry.name
        if name.startswith(".") or not name.lower().endswith(suffix) or not entry.is_file():
            continue
        found[name[: -len(suffix)]] = Path(entry.path)
    return found


def scan_beat2(
    root: str | os.PathLike[str],
    *,
    speakers: Iterable[int] | None = None,
    additional: bool = False,
    warn: Warn | None = None,
) -> list[Beat2Take]:
    """The takes of a BEAT2 root, complete or not, with their split from the csv.

    Parameters
    ----------
    root : str or PathLike
        The folder holding ``smplxflame_30/`` (:func:`is_beat2_root`).
    speakers : iterable of int, optional
        Keep only these speaker ids (None: all; ids that are not BEAT names are then dropped).
    additional : bool
        Put the csv's ``additional`` takes into train, as the dataset's loaders do on request;
        False: they are unused.
    warn : callable, optional
        Told about takes the csv does not list (unused), and a root without the csv.

    Returns
    -------
    list of Beat2Take
        Sorted by (speaker, type, start, stem); names that are not BEAT names last.

    Raises
    ------
    CorpusError
        When ``root`` is not a BEAT2 folder, or its csv is malformed.
    """
    root = Path(root)
    if not is_beat2_root(root):
        raise CorpusError(f"has no {MOTION_DIR}/ folder, so it is not a BEAT2 root", path=root)
    wanted = None if speakers is None else {int(s) for s in speakers}
    motion = _files(root / MOTION_DIR, ".npz")
    audio = _files(root / AUDIO_DIR, ".wav")
    text = _files(root / TEXT_DIR, ".textgrid")
    csv = root / SPLIT_FILE
    # read_split_file reads BEAT2's "additional" as "unused": the csv's only type besides the
    # three splits
    listed = read_split_file(csv) if csv.is_file() else {}
    if not csv.is_file() and warn is not None:
        warn(f"{csv}: not found, so every take is unused by the split")
    takes, unlisted = [], []
    for stem in sorted(set(motion) | set(audio)):
        name = parse_take_name(stem)
        if wanted is not None and (name is None or name.speaker not in wanted):
            continue
        kind = listed.get(stem)
        if kind is None:
            unlisted.append(stem)
        split = "unused" if kind is None else "train" if kind == "unused" and additional else kind
        takes.append(
            Beat2Take(stem, name, motion.get(stem), audio.get(stem), text.get(stem), split, kind)
        )
    if unlisted and listed and warn is not None:
        shown = ", ".join(unlisted[:5]) + (
            f" and {len(unlisted) - 5} more" if len(unlisted) > 5 else ""
        )
        warn(f"{csv}: {len(unlisted)} takes are not listed and are unused: {shown}")
    takes.sort(key=_sort_key)
    return takes


def _sort_key(take: Beat2Take) -> tuple:
    n = take.name
    return (1, 0, 0, 0, take.stem) if n is None else (0, n.speaker, n.type, n.start, take.stem)


def split_counts(takes: Iterable[Beat2Take]) -> dict[str, int]:
    """Complete takes per split (``train``, ``val``, ``test``, ``unused``)."""
    counts = dict.fromkeys((*SPLITS, "unused"), 0)
    for take in takes:
        if take.complete:
            counts[take.split] += 1
    return counts


def discover_beat2(
    root: str | os.PathLike[str],
    *,
    speakers: Iterable[int] | None = None,
    types: Iterable[int] | None = None,
    additional: bool = False,
    warn: Warn | None = None,
) -> tuple[list[Take], dict[str, str]]:
    """The usable takes of a BEAT2 root (motion and audio both there), as a build reads them.

    Parameters
    ----------
    root : str or PathLike
        The folder holding ``smplxflame_30/``.
    speakers, types : iterable of int, optional
        Keep only these speaker ids and take types (None: all).
    additional : bool
        Train on the csv's ``additional`` takes too (:func:`scan_beat2`).
    warn : callable, optional
        Told about each take skipped for a missing file, and what :func:`scan_beat2` says.

    Returns
    -------
    takes : list of Take
        Each with ``npz`` (not ``bvh``), sorted as :func:`scan_beat2` sorts them.
    split : dict
        The csv's split of every take (``train``, ``val``, ``test`` or ``unused``), by stem.

    Raises
    ------
    CorpusError
        When no take is left; the message names the root and the filters.
    """
    wanted = None if types is None else {int(t) for t in types}
    found = scan_beat2(root, speakers=speakers, additional=additional, warn=warn)
    if wanted is not None:
        found = [t for t in found if t.name is not None and t.name.type in wanted]
    takes, split = [], {}
    for take in found:
        if not take.complete:
            if warn is not None:
                lacks = [
                    what
                    for what, path in (("motion (.npz)", take.npz), ("audio (.wav)", take.wav))
                    if path is None
                ]
                warn(f"take {take.stem} skipped: no {' and '.join(lacks)} file")
            continue
        takes.append(Take(take.stem, take.name, None, take.wav, take.transcript, npz=take.npz))
        split[take.stem] = take.split
    if not takes:
        filters = [
            f"{what} {','.join(str(v) for v in values)}"
            for what, values in (("speakers", speakers), ("types", types))
            if values is not None
        ]
        raise CorpusError(
            f"no usable BEAT2 take found ({' and '.join(filters) or 'no filter'})",
            path=root,
            hint=f"expected {MOTION_DIR}/<id>.npz and {AUDIO_DIR}/<id>.wav sharing an id",
        )
    return takes, split
