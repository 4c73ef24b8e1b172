"""BEAT-style corpora: find the takes in a folder and split them into train / val / test.

A take is the set of files sharing one stem, ``{speaker}_{name}_{type}_{start}_{end}`` in BEAT
(``2_scott_0_103_103.bvh``, ``.wav``, ``.TextGrid``, …). Both BEAT layouts are accepted: one
folder per speaker (``<root>/<id>/<stem>.*``, v0.2.x) and flat folders (v0.1 as QPGesture used
it); the walk is recursive, so the v0.2.0 split into ``beat_rawdata_english`` and
``beat_annotations_english`` also works. Nothing is decoded here: only names are looked at (and
the first bytes of candidate transcripts, see :func:`scan_takes`). A name that is not a regular
file (a folder ``X.wav``, a FIFO, a device) is never opened: the take goes without it, and the
report of the take says what the name is (:attr:`Take.not_files`).
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

from .constants import DEFAULT_SPLIT_RULE, FEATURE_FPS, SPLITS
from .errors import CorpusError
from .outputs import special_kind
from .transcript import sniff_transcript

Warn = Callable[[str], None]

FOUR_HOUR_SPEAKERS = frozenset({1, 2, 3, 4, 6, 7, 8, 9, 11, 21})
"""BEAT speakers with about 4 hours of data; the other 20 have about 1 hour."""

SPEECH_HALF_S = 30.0
CONVERSATION_HALF_S = 300.0
"""Where the official rule cuts a 1-hour speaker's held-out take into an "a" and a "b" half."""

LENGTH_TOLERANCE_S = 1.0
"""Audio and motion of a take whose lengths differ by more than this are reported."""

_NAME = re.compile(r"^(\d+)_([A-Za-z]+)_(\d+)_(\d+)_(\d+)$")
_TRANSCRIPT_EXTS = (".tsv", ".json", ".txt")  # in order of preference after .TextGrid
_SUFFIXES = {"bvh": (".bvh",), "audio": (".wav",), "transcript": (".textgrid", *_TRANSCRIPT_EXTS)}


@dataclass(frozen=True)
class TakeName:
    """The fields of a BEAT file name ``{speaker}_{name}_{type}_{start}_{end}``.

    ``type`` is 0 for English speech, 1 English conversation (2–7: other languages); ``start`` and
    ``end`` number the recorded takes: equal in v0.2.x (one take per file, ``2_scott_0_103_103``),
    a range in v0.1 (``1_wayne_0_1_8``).
    """

    speaker: int
    name: str
    type: int
    start: int
    end: int


def parse_take_name(stem: str) -> TakeName | None:
    """Parse a BEAT file stem, or return None when it is not of that form."""
    m = _NAME.match(stem)
    if m is None:
        return None
    speaker, name, kind, start, end = m.groups()
    return TakeName(int(speaker), name, int(kind), int(start), int(end))


@dataclass(frozen=True)
class Take:
    """The files of one recording.

    Attributes
    ----------
    stem : str
        File name without extension, e.g. ``"2_scott_0_1_1"``.
    name : TakeName or None
        Parsed fields; None when the stem is not a BEAT name.
    bvh, wav, transcript : Path or None
        The motion, audio and transcript files (the transcript is optional).
    span : (float, float) or None
        Seconds of the take a split uses, when it uses only part of it (the official BEAT rule
        halves some takes of 1-hour speakers); ``(30.0, inf)`` means from 30 s to the end.
        None means the whole take.
    not_files : tuple of (Path, str)
        Names of the take that are not regular files, with what each is, e.g.
        ``(Path("c/2_scott_0_1_1.wav"), "a folder")``: not used (see :meth:`why_missing`).
    npz : Path or None
        A BEAT2 take's motion (SMPL-X npz, :mod:`qpg_cli.corpus_beat2`), in place of ``bvh``.
    rest_joints : tuple or None
        A BEAT2 take's SMPL-X rest joints for its body shape, (55, 3) in metres as nested tuples:
        the skeleton its motion is read onto (set by the build, which has the model file).
    """

    stem: str
    name: TakeName | None
    bvh: Path | None
    wav: Path | None
    transcript: Path | None
    span: tuple[float, float] | None = None
    not_files: tuple[tuple[Path, str], ...] = ()
    npz: Path | None = None
    rest_joints: tuple[tuple[float, ...], ...] | None = None

    @property
    def complete(self) -> bool:
        """True when both the motion (BVH or BEAT2 npz) and the audio are there."""
        return self.motion_file is not None and self.wav is not None

    @property
    def motion_file(self) -> Path | None:
        """The motion: the BVH, or a BEAT2 take's npz."""
        return self.bvh if self.bvh is not None else self.npz

    def why_missing(self, what: str) -> str | None:
        """Why the take has no ``what`` (``"bvh"``, ``"audio"`` or ``"transcript"``) although a
        name of that kind is there, e.g. ``"c/2_scott_0_1_1.wav is a folder"``; else None."""
        exts = _SUFFIXES[what]
        for path, kind in self.not_files:
            if path.suffix.lower() in exts:
                return f"{path} is {kind}"
        return None

    @property
    def label(self) -> str:
        """The stem, with the half when the take is split (``2_scott_0_65_65[0-30s]``)."""
        if self.span is None:
            return self.stem
        a, b = self.span
        end = "end" if math.isinf(b) else f"{b:g}s"
        return f"{self.stem}[{a:g}s-{end}]"

    @property
    def first_frame(self) -> int:
        """The first 60-fps frame of the take that its split uses (0 for the whole take): where
        the build crops its features, motion and phases, and where evaluation cuts it."""
        return 0 if self.span is None else int(round(self.span[0] * FEATURE_FPS))


def length_mismatch(take: Take, *, audio_seconds: float, motion_seconds: float) -> str | None:
    """A warning naming the take and both lengths when they differ by more than
    :data:`LENGTH_TOLERANCE_S`, else None.

    A build crops every take to the shorter of the two, so a five-minute wav beside a five-second
    BVH (files of different recordings) would otherwise pass silently as a five-second take.
    """
    diff = abs(audio_seconds - motion_seconds)
    if not diff > LENGTH_TOLERANCE_S:
        return None
    motion = "BVH" if take.bvh is not None else "motion"
    return (
        f"take {take.stem}: audio {audio_seconds:.3f} s vs {motion} {motion_seconds:.3f} s, "
        f"{diff:.3f} s apart (check that they belong together)"
    )


def _sort_key(take: Take) -> tuple:
    n = take.name
    if n is None:
        return (1, 0, 0, 0, take.stem)
    return (0, n.speaker, n.type, n.start, take.stem)


def _walk_files(root: Path, *, folder_suffixes: Iterable[str] = ()) -> list[Path]:
    """All non-hidden files below ``root`` in a fixed order (symlinked folders followed once),
    with the folders whose names end in one of ``folder_suffixes`` (lower case, e.g. ``.wav``)
    among them, so that a folder named like a take's file can be reported."""
    suffixes = tuple(folder_suffixes)
    files: list[Path] = []
    seen: set[str] = set()
    for folder, dirs, names in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:  # a symlink loop or a folder linked twice
            dirs[:] = []
            continue
        seen.add(real)
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        named = [d for d in dirs if d.lower().endswith(suffixes)] if suffixes else []
        files.extend(Path(folder) / n for n in sorted(names + named) if not n.startswith("."))
    return files


def _is_transcript(path: Path) -> bool:
    """Cheap check that a .tsv/.json/.txt file is a transcript and not another BEAT annotation."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return False
    if head.startswith((b"\xff\xfe", b"\xfe\xff")):
        encoding = "utf-16"
    else:
        encoding = "utf-8-sig"
        head = head[:-4] if len(head) == 65536 else head  # never end inside a UTF-8 character
    text = head.decode(encoding, errors="replace" if encoding == "utf-16" else "ignore")
    if encoding != "utf-16" and "\x00" in text:
        return False
    return sniff_transcript(text) is not None


def scan_takes(
    root: str | os.PathLike[str],
    *,
    speakers: Iterable[int] | None = None,
    types: Iterable[int] | None = None,
    warn: Warn | None = None,
) -> list[Take]:
    """Group the files below ``root`` into takes, complete or not (see :func:`discover_takes`).

    A stem becomes a take when it has a ``.bvh`` or a ``.wav`` name (extensions compared without
    case; stems from :attr:`Path.stem`); names that are not regular files (a folder, a FIFO, a
    device) are not used but kept in :attr:`Take.not_files`. The transcript is the
    ``.TextGrid`` of the same stem, else a ``.tsv``, ``.json`` or ``.txt`` whose content is a
    transcript (BEAT's facial ``.json`` and semantic ``.txt`` files share the stem and are
    recognised and ignored). When a stem has two files of one kind in different folders, the
    first in path order is used and ``warn`` is told.

    Returns
    -------
    list of Take
        Sorted by (speaker, type, start, stem); unparsed names last, by stem.
    """
    root = Path(root)
    if not root.is_dir():
        what = "does not exist" if not root.exists() else "is not a folder"
        raise CorpusError(f"{what}, expected a corpus folder", path=root)
    speaker_set = None if speakers is None else {int(s) for s in speakers}
    type_set = None if types is None else {int(t) for t in types}
    filtered = speaker_set is not None or type_set is not None

    exts = tuple(ext for group in _SUFFIXES.values() for ext in group)
    groups: dict[str, dict[str, list[Path]]] = {}
    not_files: dict[str, list[tuple[Path, str]]] = {}
    for f in _walk_files(root, folder_suffixes=exts):
        ext = f.suffix.lower()
        if ext not in exts:
            continue
        groups.setdefault(f.stem, {}).setdefault(ext, [])
        kind = special_kind(f)
        if kind is None:
            groups[f.stem][ext].append(f)
        else:  # a folder, a FIFO (which would block the open), a device: never opened
            not_files.setdefault(f.stem, []).append((f, kind))

    takes = []
    for stem, by_ext in groups.items():
        if ".bvh" not in by_ext and ".wav" not in by_ext:
            continue  # annotations or unrelated files, not a recording
        name = parse_take_name(stem)
        if filtered and (
            name is None
            or (speaker_set is not None and name.speaker not in speaker_set)
            or (type_set is not None and name.type not in type_set)
        ):
            continue

        def pick(ext: str, stem: str = stem, by_ext: dict = by_ext) -> Path | None:
            paths = by_ext.get(ext, [])
            if len(paths) > 1 and warn is not None:
                others = ", ".join(str(p) for p in paths[1:])
                warn(f"take {stem}: {len(paths)} {ext} files, using {paths[0]} (not {others})")
            return paths[0] if paths else None

        transcript = pick(".textgrid")
        if transcript is None:
            for ext in _TRANSCRIPT_EXTS:
                candidates = [p for p in by_ext.get(ext, []) if _is_transcript(p)]
                if candidates:
                    transcript = pick(ext, by_ext={ext: candidates})
                    break
        refused = tuple(not_files.get(stem, ()))
        takes.append(Take(stem, name, pick(".bvh"), pick(".wav"), transcript, not_files=refused))
    takes.sort(key=_sort_key)
    return takes


def _missing_files(take: Take) -> str:
    """What keeps a take from being complete, e.g. ``"no BVH file"``, ``"no BVH and audio (.wav)
    file"`` or ``"c/2_scott_0_1_1.wav is a folder, not an audio (.wav) file"``."""
    plain, named = [], []
    for what, kind, path in (("BVH", "bvh", take.bvh), ("audio (.wav)", "audio", take.wav)):
        if path is None:
            why = take.why_missing(kind)
            if why is None:
                plain.append(what)
            else:
                named.append(f"{why}, not {'an' if what[0] in 'aeiou' else 'a'} {what} file")
    parts = ([f"no {' and '.join(plain)} file"] if plain else []) + named
    return " and ".join(parts)


def _describe_filters(speakers: Iterable[int] | None, types: Iterable[int] | None) -> str:
    parts = []
    if speakers is not None:
        parts.append("speakers " + ",".join(str(s) for s in speakers))
    if types is not None:
        parts.append("types " + ",".join(str(t) for t in types))
    return " and ".join(parts) if parts else "no filter"


def discover_takes(
    root: str | os.PathLike[str],
    *,
    speakers: Iterable[int] | None = None,
    types: Iterable[int] | None = (0,),
    warn: Warn | None = None,
) -> list[Take]:
    """Find the usable takes (BVH and audio both present) below a corpus folder.

    Parameters
    ----------
    root : str or PathLike
        The corpus folder: ``<root>/<speaker id>/<stem>.*`` (BEAT v0.2.x) or flat folders of
        files; searched recursively.
    speakers : iterable of int, optional
        Keep only these speaker ids (None: all).
    types : iterable of int, optional
        Keep only these take types (default English speech, 0; None: all).
    warn : callable, optional
        Called with one line per take skipped for a missing BVH or audio file (naming the take and
        what is missing), and for duplicate files.

    Returns
    -------
    list of Take
        Sorted by (speaker, type, start, stem). Names that are not BEAT names are kept only when
        neither ``speakers`` nor ``types`` is given (they cannot be filtered), and come last.

    Raises
    ------
    CorpusError
        When the folder does not exist or no take is left; the message names the folder and the
        filters.
    """
    speakers = None if speakers is None else tuple(int(s) for s in speakers)
    types = None if types is None else tuple(int(t) for t in types)
    takes = scan_takes(root, speakers=speakers, types=types, warn=warn)
    complete = []
    for take in takes:
        if take.complete:
            complete.append(take)
            why = take.why_missing("transcript") if take.transcript is None else None
            if warn is not None and why is not None:
                warn(f"take {take.stem}: {why}, not a transcript; the take is used without one")
        elif warn is not None:
            warn(f"take {take.stem} skipped: {_missing_files(take)}")
    if not complete:
        filters = _describe_filters(speakers, types)
        if takes:
            hint = "every take lacks its BVH or its .wav: check that both are in the folder"
        elif speakers is not None or types is not None:
            hint = (
                "check the speaker ids and types; names that are not "
                "{speaker}_{name}_{type}_{start}_{end} are only used without a filter "
                "(types=None)"
            )
        else:
            hint = "expected .bvh and .wav files sharing a name, e.g. 2_scott_0_1_1.bvh/.wav"
        raise CorpusError(f"no usable take found ({filters})", path=root, hint=hint)
    return complete


# ----------------------------------------------------------------------------------------------
# splits


def _ranges(*spans: tuple[int, int] | int) -> frozenset[int]:
    out: set[int] = set()
    for s in spans:
        if isinstance(s, tuple):
            out.update(range(s[0], s[1] + 1))
        else:
            out.add(s)
    return frozenset(out)


# Official BEAT v0.2 rule, per (type, take number). 4-hour speakers: whole takes.
_FOUR_HOUR = {
    "test": {0: _ranges((1, 8), 65, 73, 81, 87, 95, 103, 111), 1: _ranges(1)},
    "val": {0: _ranges((57, 64), 72, 80, 86, 94, 102, 110, 118), 1: _ranges(12)},
    "train": {
        0: _ranges(
            (9, 56), (66, 71), (74, 79), (82, 85), (88, 93), (96, 101), (104, 109), (112, 117)
        ),
        1: _ranges((2, 11)),
    },
}
# 1-hour speakers: whole takes, plus held-out takes cut in halves ("a" test, "b" val).
_ONE_HOUR = {
    "train": {0: _ranges((9, 16), 66, 74, 82, 88, 96, 104, 112, 118), 1: _ranges(2, 3)},
    "val": {0: _ranges((5, 8)), 1: frozenset()},
    "test": {0: _ranges((1, 4)), 1: frozenset()},
}
_ONE_HOUR_HALVES = {0: _ranges(65, 73, 81, 87, 95, 103, 111), 1: _ranges(1)}
_SPEAKER_29_EXTRA = {1: _ranges(0, 4)}  # the rule lists 1_0_0 and 1_4_4 for speaker 29 only


def _beat_whole(name: TakeName, take_no: int) -> str | None:
    table = _FOUR_HOUR if name.speaker in FOUR_HOUR_SPEAKERS else _ONE_HOUR
    for split in SPLITS:
        if take_no in table[split].get(name.type, ()):
            return split
    if name.speaker == 29 and take_no in _SPEAKER_29_EXTRA.get(name.type, ()):
        return "train"
    return None


def _split_beat(takes: list[Take]) -> dict[str, list[Take]]:
    out: dict[str, list[Take]] = {k: [] for k in (*SPLITS, "unused")}
    for take in takes:
        n = take.name
        if n is None:
            out["unused"].append(take)
            continue
        one_hour = n.speaker not in FOUR_HOUR_SPEAKERS
        if one_hour and n.start == n.end and n.start in _ONE_HOUR_HALVES.get(n.type, ()):
            cut = SPEECH_HALF_S if n.type % 2 == 0 else CONVERSATION_HALF_S
            out["test"].append(replace(take, span=(0.0, cut)))
            out["val"].append(replace(take, span=(cut, math.inf)))
            continue
        # A v0.1 range file belongs to a split only when every take it covers does.
        splits = {_beat_whole(n, k) for k in range(n.start, n.end + 1)} if n.end >= n.start else {}
        split = next(iter(splits)) if len(splits) == 1 else None
        out[split or "unused"].append(take)
    return out


def _split_qpgesture(takes: list[Take]) -> dict[str, list[Take]]:
    out: dict[str, list[Take]] = {k: [] for k in (*SPLITS, "unused")}
    for take in takes:
        n = take.name
        if n is not None and (n.start, n.end) == (81, 86):
            out["unused"].append(take)
        elif n is not None and n.start == 103:
            out["test"].append(take)
        elif n is not None and n.start == 111:
            out["val"].append(take)
        else:
            out["train"].append(take)
    return out


_SPLIT_ALIASES = {
    "train": "train",
    "training": "train",
    "val": "val",
    "valid": "val",
    "validation": "val",
    "dev": "val",
    "test": "test",
    "tst": "test",
    "additional": "unused",
    "unused": "unused",
    "skip": "unused",
}


def read_split_file(path: str | os.PathLike[str]) -> dict[str, str]:
    """Read a split file into ``{stem: split}`` (split one of train, val, test, unused).

    Two layouts are recognised: lines ``stem<whitespace>split`` (blank lines and ``#`` comments
    ignored), and BEAT2's ``train_test_split.csv`` (header ``id,type``). Split names are
    case-insensitive; ``validation``/``valid``/``dev`` mean val; BEAT2's ``additional`` takes
    (extra material PantoMatrix adds to training only on request) are read as ``unused``.

    Raises
    ------
    CorpusError
        When the file cannot be read, a line is malformed, a split name is unknown, or a stem is
        listed twice with different splits.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or "not UTF-8 text"
        raise CorpusError(f"split file cannot be read: {reason}", path=path) from None
    lines = text.splitlines()
    first = next((i for i, ln in enumerate(lines) if ln.strip()), None)
    csv = first is not None and [c.strip().lower() for c in lines[first].split(",")] == [
        "id",
        "type",
    ]
    mapping: dict[str, str] = {}
    for number, line in enumerate(lines, start=1):
        content = line.split("#", 1)[0].strip() if not csv else line.strip()
        if not content or (csv and number == first + 1):
            continue
        fields = [c.strip() for c in content.split(",")] if csv else content.split()
        if len(fields) != 2 or not fields[0]:
            layout = "'id,type'" if csv else "'stem split'"
            raise CorpusError(
                f"line {number}: expected {layout}, found {line.strip()!r}", path=path
            )
        stem, split_name = fields
        split = _SPLIT_ALIASES.get(split_name.lower())
        if split is None:
            raise CorpusError(
                f"line {number}: unknown split {split_name!r}",
                path=path,
                hint="use train, val, test (or BEAT2's additional)",
            )
        if mapping.get(stem, split) != split:
            raise CorpusError(
                f"line {number}: {stem} is listed as {mapping[stem]} and as {split}", path=path
            )
        mapping[stem] = split
    return mapping


def _split_file(takes: list[Take], path: Path, warn: Warn | None) -> dict[str, list[Take]]:
    mapping = read_split_file(path)
    out: dict[str, list[Take]] = {k: [] for k in (*SPLITS, "unused")}
    missing = []
    for take in takes:
        split = mapping.get(take.stem)
        if split is None:
            missing.append(take.stem)
            split = "unused"
        out[split].append(take)
    if missing and warn is not None:
        shown = ", ".join(missing[:5]) + (
            f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        )
        warn(f"{path}: {len(missing)} takes are not listed and are left unused: {shown}")
    return out


def split_takes(
    takes: Iterable[Take],
    *,
    rule: str | os.PathLike[str] = DEFAULT_SPLIT_RULE,
    warn: Warn | None = None,
) -> dict[str, list[Take]]:
    """Assign takes to ``"train"``, ``"val"`` and ``"test"`` (and ``"unused"``).

    Parameters
    ----------
    takes : iterable of Take
        E.g. from :func:`discover_takes`; their order is kept within each split.
    rule : {"beat", "qpgesture"} or path
        ``"beat"`` (default): the official BEAT v0.2 rule. 4-hour speakers (1, 2, 3, 4, 6, 7, 8,
        9, 11, 21): test = speech takes 1–8, 65, 73, 81, 87, 95, 103, 111 and conversation 1;
        val = speech 57–64, 72, 80, 86, 94, 102, 110, 118 and conversation 12; train = the other
        speech takes and conversation 2–11. Other (1-hour) speakers: train = speech 9–16, 66, 74,
        82, 88, 96, 104, 112, 118 and conversation 2, 3 (speaker 29 also 0 and 4); val = speech
        5–8; test = speech 1–4; speech takes 65, 73, 81, 87, 95, 103, 111 and conversation 1 are
        cut in two: the first 30 s (300 s for conversation) go to test, the rest to val, as two
        :class:`Take` entries whose ``span`` says which part. A v0.1 range file (``1_8``) goes to a
        split only when all takes it covers belong to it. Takes the rule does not list (other
        emotions of 1-hour speakers, other languages, names that are not BEAT names) are unused.

        ``"qpgesture"``: the reference implementation's rule, applied to the parsed name instead of
        substrings of the path: a take whose range is exactly 81–86 (v0.1's sadness file) is
        unused, one starting at 103 is test, one starting at 111 is val, everything else train
        (names that are not BEAT names included). With v0.2 single-take names this yields one
        test take (103) and one val take (111) per speaker and type, and skips nothing: 81_81 …
        86_86 are single takes, not the 81_86 range.

        A path: a split file, ``stem split`` lines or BEAT2's ``train_test_split.csv`` (see
        :func:`read_split_file`); takes it does not list are unused, and ``warn`` is told.
    warn : callable, optional
        Receives one line about takes missing from a split file.

    Returns
    -------
    dict
        Keys ``"train"``, ``"val"``, ``"test"``, ``"unused"``, each a list of Take.

    Raises
    ------
    CorpusError
        For an unknown rule that is not an existing file, or a bad split file.
    """
    takes = list(takes)
    if isinstance(rule, str) and rule == "beat":
        return _split_beat(takes)
    if isinstance(rule, str) and rule == "qpgesture":
        return _split_qpgesture(takes)
    path = Path(rule)
    if not path.is_file():
        raise CorpusError(
            f"unknown split rule {str(rule)!r}: neither 'beat', 'qpgesture' nor an existing file",
            path=path if path.parent != Path(".") else None,
            hint="give 'beat', 'qpgesture' or the path of a split file",
        )
    return _split_file(takes, path, warn)


def corpus_fingerprint(takes: list[Take]) -> str:
    """SHA-256 over every used file's name, size and first megabyte (cheap, content-based), and
    a BEAT2 take's rest joints (the skeleton the model file gives it)."""
    digest = hashlib.sha256()
    for take in takes:
        for path in (take.bvh, take.npz, take.wav, take.transcript):
            if path is None:
                continue
            digest.update(path.name.encode())
            digest.update(str(path.stat().st_size).encode())
            with open(path, "rb") as file:
                digest.update(file.read(1 << 20))
        digest.update(repr(take.span).encode())
        if take.rest_joints is not None:
            digest.update(repr(take.rest_joints).encode())
    return digest.hexdigest()[:16]
