"""``qpg inspect``: say what a BVH, audio or transcript file, or a corpus folder, holds.

Everything is recognised by content. Single files are read fully (a BVH through
:func:`qpg_cli.bvh.read_bvh`); a folder scan is kept fast by reading only BVH headers and
counting motion lines (:func:`qpg_cli.bvh_header.bvh_summary`) and audio headers
(:func:`qpg_cli.audio.audio_info`).
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Iterable
from pathlib import Path

from ..audio import SAMPLE_RATE, audio_info
from ..bvh import Skeleton, read_bvh
from ..bvh_header import bvh_summary
from ..constants import DEFAULT_SPLIT_RULE, SPLITS
from ..corpus import LENGTH_TOLERANCE_S, scan_takes, split_takes
from ..errors import InputError, QpgError
from ..inputs import check_input
from ..transcript import read_transcript

Warn = Callable[[str], None]

_MAX_LISTED = 5

AUDIO_SUFFIXES = frozenset(
    (".wav", ".wave", ".flac", ".mp3", ".ogg", ".oga", ".opus", ".aif", ".aiff", ".aifc", ".au")
)
"""Names that claim audio: such a file that does not decode is an audio error, not a transcript."""


def channel_summary(skeleton: Skeleton) -> str:
    """Channel orders in a few words, e.g. ``"74 joints XYZ, root XYZ+position"``."""

    def label(channels: tuple[str, ...]) -> str:
        order = "".join(c[0] for c in channels if c.endswith("rotation")) or "no rotation"
        return order + ("+position" if any(c.endswith("position") for c in channels) else "")

    root = next((j for j in skeleton.joints if j.parent < 0), None)
    counts = Counter(label(j.channels) for j in skeleton.joints if j is not root)
    parts = [
        f"{n} joint{'s' if n != 1 else ''} {lab}"
        for lab, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    ]
    if root is not None:
        parts.append(f"root {label(root.channels)}")
    return ", ".join(parts)


def _frames_warning(path: Path, header_frames: int | None, frames: int) -> str | None:
    if header_frames is None or header_frames == frames:
        return None
    return (
        f"{path}: the Frames: header says {header_frames}, the file has {frames} motion lines "
        f"({frames} are used)"
    )


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def _listed(names: list[str]) -> str:
    shown = ", ".join(names[:_MAX_LISTED])
    return shown + (f" and {len(names) - _MAX_LISTED} more" if len(names) > _MAX_LISTED else "")


class _Report:
    """Report lines plus warnings, which go to ``warn`` when given, else into the lines."""

    def __init__(self, warn: Warn | None) -> None:
        self.lines: list[str] = []
        self.warn = warn

    def add(self, line: str) -> None:
        self.lines.append(line)

    def warning(self, message: str) -> None:
        if self.warn is not None:
            self.warn(message)
        else:
            self.lines.append(f"  WARNING: {message}")


def _inspect_bvh(path: Path, out: _Report) -> None:
    motion = read_bvh(path)
    skel = motion.skeleton
    ends = sum(j.end_site is not None for j in skel.joints)
    ft = motion.frame_time_text or f"{motion.frame_time:.6f}"
    out.add(f"{path}: BVH motion")
    out.add(
        f"  joints: {len(skel.joints)} ({_plural(ends, 'End Site')}), channels: {skel.num_channels}"
    )
    out.add(f"  channel orders: {channel_summary(skel)}")
    out.add(
        f"  frame rate: {motion.fps:.3f} fps (Frame Time {ft}), frames: {motion.num_frames} "
        f"({motion.duration:.3f} s)"
    )
    warning = _frames_warning(path, motion.header_frames, motion.num_frames)
    if warning:
        out.warning(warning)


def _inspect_audio(path: Path, out: _Report) -> None:
    info = audio_info(path)
    out.add(f"{path}: audio")
    out.add(f"  format: {info.format}, subtype: {info.subtype}")
    out.add(
        f"  sample rate: {info.sample_rate} Hz, channels: {info.channels}, "
        f"duration: {info.duration:.3f} s ({info.frames} samples per channel)"
    )
    ext = path.suffix.lower().lstrip(".")
    if ext and ext != info.format.lower() and not (ext == "wave" and info.format == "WAV"):
        out.add(f"  note: the content is {info.format} although the name ends in .{ext}")
    if info.sample_rate != SAMPLE_RATE or info.channels != 1:
        out.add(f"  note: it will be downmixed to mono and resampled to {SAMPLE_RATE} Hz")


def _inspect_transcript(path: Path, out: _Report) -> None:
    tr = read_transcript(path, warn=out.warning)
    out.add(f"{path}: transcript")
    if tr.timed and tr.words:
        start = min(w.start for w in tr.words)
        span = f"span: {start:.3f}-{tr.duration:.3f} s"
    elif tr.timed:
        span = "no words (silence only)"
    else:
        span = "no times (plain text: aligned to the audio when used)"
    out.add(f"  format: {tr.format}, words: {len(tr.words)}, {span}")


def _kind(path: Path) -> str:
    """'bvh', 'audio' or 'transcript', from the file's content."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
    except OSError as exc:
        raise InputError(f"cannot be read: {exc.strerror}", path=path) from None
    if head.lstrip(b"\xef\xbb\xbf \t\r\n").upper().startswith(b"HIERARCHY"):
        return "bvh"
    if head.startswith(b"PK\x03\x04"):  # a zip: an npz, read as BEAT2 motion
        return "npz"
    try:
        audio_info(path)
    except QpgError:
        # named like audio but not decodable (a truncated header, text saved as .wav): the
        # audio error qpg match would give, not a report of it as plain text
        if path.suffix.lower() in AUDIO_SUFFIXES:
            raise
    else:
        return "audio"
    utf16 = head.startswith((b"\xff\xfe", b"\xfe\xff"))
    if b"\x00" in head and not utf16:
        raise InputError(
            "is neither a BVH file, nor audio, nor a transcript",
            path=path,
            hint="inspect takes .bvh, audio (.wav, .mp3, …), transcripts and corpus folders",
        )
    return "transcript"


def _inspect_folder(root: Path, out: _Report) -> None:
    from ..corpus_beat2 import is_beat2_root

    if is_beat2_root(root):
        from .beat2 import inspect_beat2_folder

        inspect_beat2_folder(root, add=out.add, warning=out.warning)
        return
    takes = scan_takes(root, warn=out.warning)
    complete = [t for t in takes if t.complete]
    with_text = sum(t.transcript is not None for t in takes)
    out.add(
        f"{root}: corpus folder, {_plural(len(takes), 'take')} "
        f"({len(complete)} with BVH and audio, {with_text} with a transcript)"
    )
    if not takes:
        out.warning(f"{root}: no .bvh or .wav file found")
        return

    per_speaker: dict[int, Counter] = {}
    speaker_names: dict[int, str] = {}
    for t in takes:
        if t.name is not None:
            per_speaker.setdefault(t.name.speaker, Counter())[t.name.type] += 1
            speaker_names.setdefault(t.name.speaker, t.name.name)
    for spk in sorted(per_speaker):
        types = ", ".join(
            f"type {k}: {_plural(n, 'take')}" for k, n in sorted(per_speaker[spk].items())
        )
        out.add(f"  speaker {spk} {speaker_names[spk]}: {types}")
    unparsed = [t.stem for t in takes if t.name is None]
    if unparsed:
        out.add(
            f"  other names: {_plural(len(unparsed), 'take')} not named "
            f"speaker_name_type_start_end ({_listed(unparsed)})"
        )

    splits = split_takes(complete, rule=DEFAULT_SPLIT_RULE)
    halves = sum(t.span is not None for t in splits["test"])
    counts = ", ".join(f"{k} {len(splits[k])}" for k in (*SPLITS, "unused"))
    extra = f"; {_plural(halves, 'take')} split in halves between test and val" if halves else ""
    out.add(f"  split (beat rule, complete takes): {counts}{extra}")

    for what, kind, missing in (
        ("BVH", "bvh", [t for t in takes if t.bvh is None]),
        ("audio", "audio", [t for t in takes if t.wav is None]),
        ("transcript", "transcript", [t for t in takes if t.transcript is None]),
    ):
        if missing:
            # a take whose X.wav is a folder (or a FIFO, ...) says so: it is not simply absent
            names = [
                t.stem if (why := t.why_missing(kind)) is None else f"{t.stem}: {why}"
                for t in missing
            ]
            out.add(f"  missing {what}: {_plural(len(missing), 'take')} ({_listed(names)})")

    agree = 0
    for t in complete:
        assert t.bvh is not None and t.wav is not None
        try:
            motion = bvh_summary(t.bvh)
            sound = audio_info(t.wav)
        except QpgError as exc:
            out.warning(f"take {t.stem}: {exc}")
            continue
        warning = _frames_warning(t.bvh, motion.header_frames, motion.frames)
        if warning:
            out.warning(warning)
        diff = sound.duration - motion.duration
        if abs(diff) > LENGTH_TOLERANCE_S:
            out.warning(
                f"take {t.stem}: audio {sound.duration:.3f} s vs BVH {motion.duration:.3f} s "
                f"({motion.frames} frames at {1 / motion.frame_time:.3f} fps), "
                f"{abs(diff):.3f} s apart"
            )
        else:
            agree += 1
    if complete:
        out.add(
            f"  lengths: {agree} of {_plural(len(complete), 'take')} have audio and BVH within "
            f"{LENGTH_TOLERANCE_S:g} s"
        )


def inspect_paths(
    paths: Iterable[str | os.PathLike[str]], *, warn: Warn | None = None
) -> list[str]:
    """Describe files and corpus folders, one report line per fact.

    Parameters
    ----------
    paths : iterable of str or PathLike
        BVH files (joints, End Sites, channels and their orders, fps, real frame count), audio
        files (format and subtype recognised by content, sample rate, channels, duration),
        transcripts (format, word count, time span) and corpus folders (takes per speaker and
        type, the beat-rule split, takes missing a BVH, audio or transcript, and takes whose audio
        and BVH lengths differ by more than :data:`LENGTH_TOLERANCE_S`).
    warn : callable, optional
        Receives each warning (``Frames:`` header disagreeing with the motion lines, length
        mismatches, duplicate or unreadable files in a folder). None puts them into the report as
        ``"  WARNING: …"`` lines.

    Returns
    -------
    list of str
        The report, in the order of ``paths``.

    Raises
    ------
    QpgError
        An :class:`InputError` subclass for a missing path, one that is neither a regular file nor
        a folder (a FIFO, a device, a socket: refused unopened), or a single file that cannot be
        read (inside a folder, unreadable files are warnings instead).
    """
    out = _Report(warn)
    for p in paths:
        path = Path(p)
        if path.is_dir():
            _inspect_folder(path, out)
        elif not path.exists():
            raise InputError("does not exist", path=path, hint="check the path")
        else:
            # before any open: a FIFO nothing writes to would block it for ever, and a pipe
            # that has a writer could not be read twice (to recognise it, then to read it)
            check_input(path, expected="a BVH, audio or transcript file or a corpus folder")
            kind = _kind(path)
            if kind == "bvh":
                _inspect_bvh(path, out)
            elif kind == "npz":
                from .beat2 import inspect_beat2_file

                inspect_beat2_file(path, add=out.add)
            elif kind == "audio":
                _inspect_audio(path, out)
            else:
                _inspect_transcript(path, out)
    return out.lines
