"""Transcripts: word timings from Praat TextGrids, TSV tables and gentle JSON, or plain text.

The format is recognised from the content, never from the extension:

* ``textgrid-long`` / ``textgrid-short``: Praat ``ooTextFile`` TextGrid in the long (labelled) or
  short (values only) text format, UTF-8 or UTF-16. Words come from the tier named ``words``
  (BEAT's first tier); empty or whitespace-only intervals are silence, not words.
* ``tsv``: one word per line, ``start<TAB>end<TAB>word`` or the same separated by spaces
  (the GENEA / Talking-With-Hands style, also QPGesture's ``Transcripts/*.txt``); times in seconds.
* ``gentle-json``: the gentle forced aligner's output (``{"transcript": ..., "words": [...]}``).
* ``plain``: any other text; words without times (punctuation stripped, lower-cased).
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from pathlib import Path

from .atomic import atomic_text
from .errors import TranscriptError
from .inputs import open_input

FORMATS = ("textgrid-long", "textgrid-short", "tsv", "gentle-json", "plain")
"""Values of :attr:`Transcript.format`."""

WORDS_TIER = "words"

MAX_WORD_CHARS = 100
"""Longer runs of letters are refused: no language has such words (English's longest has 45
letters), and the aligner's pronunciation guesses grow with the word's length."""

MAX_TRANSCRIPT_BYTES = 64 * 2**20
"""Larger files are refused before they are read (a one-hour BEAT TextGrid has under 1 MB)."""

Warn = Callable[[str], None]


@dataclass(frozen=True)
class Word:
    """One word and its time span in seconds (``nan`` for both when the transcript is untimed)."""

    start: float
    end: float
    text: str


@dataclass(frozen=True)
class Transcript:
    """The words of one recording.

    Attributes
    ----------
    words : tuple of Word
        In time order (timed transcripts are sorted by start time, stably).
    timed : bool
        False for plain text: every word then has ``start = end = nan``.
    format : str
        One of :data:`FORMATS`.
    path : str or None
        The file it was read from.
    """

    words: tuple[Word, ...]
    timed: bool
    format: str
    path: str | None = None

    @property
    def duration(self) -> float:
        """End of the last word in seconds (0.0 without words, ``nan`` when untimed)."""
        if not self.timed:
            return math.nan
        return max((w.end for w in self.words), default=0.0)

    @property
    def text(self) -> str:
        """The words joined by single spaces."""
        return " ".join(w.text for w in self.words)

    def clip(self, duration: float) -> tuple[Transcript, int]:
        """Fit the words into ``[0, duration]`` seconds (e.g. the audio's length).

        Words starting at or after ``duration`` are dropped; a word that straddles it is cut at
        ``duration``. An untimed transcript is returned unchanged.

        Returns
        -------
        transcript : Transcript
        n_dropped : int
            How many words were dropped, so that the caller can warn.
        """
        if not duration >= 0:
            raise ValueError(f"duration must be >= 0, got {duration}")
        if not self.timed:
            return self, 0
        kept: list[Word] = []
        for w in self.words:
            if w.start >= duration:
                continue
            kept.append(w if w.end <= duration else replace(w, end=float(duration)))
        return replace(self, words=tuple(kept)), len(self.words) - len(kept)


# ----------------------------------------------------------------------------------------------
# reading


def _read_text(path: Path) -> str:
    if not path.exists():
        raise TranscriptError("does not exist", path=path, hint="check the transcript file name")
    # a folder, a device or a socket is refused unopened; a pipe (`<(...)`) gets a bounded wait
    with open_input(path, expected="a transcript file", error=TranscriptError) as file:
        try:
            # Read at most one byte past the limit: the size a stat reports says nothing for a
            # pipe, whose writer may never stop, and a file can grow between a stat and the read.
            raw = file.read(MAX_TRANSCRIPT_BYTES + 1)
        except OSError as exc:
            raise TranscriptError(f"cannot be read: {exc.strerror}", path=path) from None
    if len(raw) > MAX_TRANSCRIPT_BYTES:
        raise TranscriptError(
            f"is over {MAX_TRANSCRIPT_BYTES // 2**20} MiB, too large for a transcript",
            path=path,
            hint="give the words of one recording",
        )
    # Praat writes UTF-16 (with a byte-order mark) as soon as a label is not ASCII.
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        encoding = "utf-16"
    elif raw.startswith(b"\xef\xbb\xbf"):
        encoding = "utf-8-sig"
    else:
        encoding = "utf-8"
    try:
        text = raw.decode(encoding)
    except UnicodeDecodeError:
        raise TranscriptError(
            f"is not {encoding.upper()} text, so not a transcript",
            path=path,
            hint="give a TextGrid, a start/end/word table, gentle JSON or plain UTF-8 text",
        ) from None
    if "\x00" in text:
        raise TranscriptError("is a binary file, not a transcript", path=path)
    return text


def _float(token: str) -> float | None:
    try:
        value = float(token)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _check_span(start: float, end: float, where: str, path: Path) -> None:
    if start < 0:
        raise TranscriptError(f"{where} starts at a negative time ({start})", path=path)
    if end < start:
        raise TranscriptError(f"{where} ends before it starts ({end} < {start})", path=path)


# --- Praat TextGrid -----------------------------------------------------------------------------

_OVERLAP_S = 1e-6  # float rounding in generated files is no overlap

_TG_TOKEN = re.compile(
    r'"(?P<str>(?:[^"]|"")*)"'  # a string; "" is an escaped quote
    r"|(?P<flag><exists>|<absent>)"
    r"|\[[^\]\n]*\]"  # an index such as [1] or []: a label, skipped
    r"|!(?P<comment>[^\n]*)"  # a comment (short format)
    r"|(?P<word>[^\s\"\[!]+)"
)


class _TgValues:
    """The values of a TextGrid in file order (numbers, strings, flags), labels skipped.

    The long and the short text formats hold the same values in the same order; the long one only
    adds labels (``xmin =``, ``intervals [3]:``), so one reader serves both.
    """

    def __init__(self, text: str, path: Path) -> None:
        self.path = path
        self.items: list[tuple[str, object, int]] = []
        line_starts = [0] + [m.end() for m in re.finditer("\n", text)]
        line = 1
        for m in _TG_TOKEN.finditer(text):
            while line < len(line_starts) and line_starts[line] <= m.start():
                line += 1
            if m.group("str") is not None:
                self.items.append(("str", m.group("str").replace('""', '"'), line))
            elif m.group("flag") is not None:
                self.items.append(("flag", m.group("flag"), line))
            elif m.group("word") is not None:
                value = _float(m.group("word"))
                if value is not None:
                    self.items.append(("num", value, line))
                elif m.group("word").lower() in ("nan", "inf", "-inf", "infinity", "-infinity"):
                    raise TranscriptError(
                        f"line {line}: time {m.group('word')!r} is not a finite number", path=path
                    )
        self.pos = 0

    def _take(self, kind: str, what: str) -> object:
        if self.pos >= len(self.items):
            raise TranscriptError(
                f"TextGrid ends early while reading {what} (truncated file?)", path=self.path
            )
        got_kind, value, line = self.items[self.pos]
        if got_kind != kind:
            expected = {"num": "a number", "str": "a quoted text", "flag": "<exists>"}[kind]
            raise TranscriptError(
                f"line {line}: cannot parse {what}: expected {expected}, found {value!r}",
                path=self.path,
            )
        self.pos += 1
        return value

    def number(self, what: str) -> float:
        return float(self._take("num", what))  # type: ignore[arg-type]

    def string(self, what: str) -> str:
        return str(self._take("str", what))

    def count(self, what: str) -> int:
        value = self.number(what)
        if value != int(value) or value < 0:
            raise TranscriptError(f"{what} is not a count: {value}", path=self.path)
        return int(value)

    def flag(self, what: str) -> str:
        return str(self._take("flag", what))


def _parse_textgrid(text: str, path: Path, warn: Warn) -> tuple[list[Word], str]:
    fmt = "textgrid-long" if re.search(r"^\s*xmin\s*=", text, re.MULTILINE) else "textgrid-short"
    vals = _TgValues(text, path)
    vals.string("the file type")
    object_class = vals.string("the object class")
    if object_class != "TextGrid":
        raise TranscriptError(
            f"is a Praat {object_class!r} file, not a TextGrid", path=path, hint="export a TextGrid"
        )
    vals.number("xmin")
    vals.number("xmax")
    tiers: dict[str, tuple[str, list[tuple[float, float, str]]]] = {}
    names: list[str] = []
    if vals.flag("the tiers flag") == "<exists>":
        for t in range(vals.count("the tier count")):
            what = f"tier {t + 1}"
            tier_class = vals.string(f"the class of {what}")
            name = vals.string(f"the name of {what}")
            vals.number(f"xmin of {what}")
            vals.number(f"xmax of {what}")
            n = vals.count(f"the size of {what}")
            entries: list[tuple[float, float, str]] = []
            if tier_class == "IntervalTier":
                for i in range(n):
                    where = f"interval {i + 1} of tier {name!r}"
                    start = vals.number(f"xmin of {where}")
                    end = vals.number(f"xmax of {where}")
                    entries.append((start, end, vals.string(f"the text of {where}")))
            elif tier_class == "TextTier":
                for i in range(n):
                    where = f"point {i + 1} of tier {name!r}"
                    time = vals.number(f"the time of {where}")
                    entries.append((time, time, vals.string(f"the mark of {where}")))
            else:
                raise TranscriptError(f"{what} has an unknown class {tier_class!r}", path=path)
            names.append(name)
            tiers.setdefault(name, (tier_class, entries))
    chosen = WORDS_TIER if WORDS_TIER in tiers else None
    if chosen is None:
        chosen = next((n for n in names if n.strip().lower() == WORDS_TIER), None)
    if chosen is None:
        found = ", ".join(repr(n) for n in names) if names else "none"
        raise TranscriptError(
            f"has no tier named 'words' (tiers found: {found})",
            path=path,
            hint="name the word tier 'words' in Praat",
        )
    tier_class, entries = tiers[chosen]
    if tier_class != "IntervalTier":
        raise TranscriptError(
            f"tier {chosen!r} is a point tier, expected an IntervalTier with word spans", path=path
        )
    words = []
    for i, (start, end, label) in enumerate(entries):
        _check_span(start, end, f"interval {i + 1} of tier {chosen!r}", path)
        if label.strip():  # empty intervals are silence
            words.append(Word(start, end, " ".join(label.split())))
    # Praat keeps a tier's intervals end to end; overlapping ones mean a hand-edited or generated
    # file whose words may be misplaced, which would otherwise pass without a word
    overlaps = [i for i in range(1, len(entries)) if entries[i][0] < entries[i - 1][1] - _OVERLAP_S]
    if overlaps:
        i = overlaps[0]
        warn(
            f"{path}: {len(overlaps)} interval(s) of tier {chosen!r} overlap the one before "
            f"(first: interval {i + 1} starts at {entries[i][0]:g} s, before interval {i} ends "
            f"at {entries[i - 1][1]:g} s); the words are used in start order"
        )
    return words, fmt


# --- start/end/word tables ---------------------------------------------------------------------

_HEADER_WORDS = {"start", "begin", "onset", "start_time", "starttime", "tmin", "xmin", "from"}
# BEAT's semantic-relevance files (``01_beat_align<TAB>0<TAB>3.119<TAB>3.119<TAB>0.1``) share the
# transcripts' stem and extension: recognise them so they are not read as words.
_BEAT_SEMANTIC = re.compile(r"^\d\d_[A-Za-z_]+\t[-+.\deE]+\t[-+.\deE]+\t[-+.\deE]+\t")


def _split_row(line: str) -> list[str]:
    if "\t" in line:
        parts = [p.strip() for p in line.split("\t")]
        return [*parts[:2], parts[2]] if len(parts) >= 3 else parts
    return line.split(None, 2)


def _is_table(lines: list[str]) -> bool:
    rows = [ln for ln in lines if ln.strip()]
    if not rows:
        return False
    row = rows[0]
    if _split_row(row)[0].lower() in _HEADER_WORDS and len(rows) > 1:
        row = rows[1]
    first = _split_row(row)
    # Space-separated rows hold exactly one word; so running text that merely starts with two
    # numbers ("2023 2024 were good years") is not taken for a table.
    if "\t" not in row and len(row.split()) != 3:
        return False
    return len(first) >= 3 and _float(first[0]) is not None and _float(first[1]) is not None


def _parse_table(lines: list[str], path: Path) -> list[Word]:
    words = []
    header_allowed = True
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        parts = _split_row(line)
        if header_allowed and parts and parts[0].lower() in _HEADER_WORDS:
            header_allowed = False
            continue
        header_allowed = False
        if len(parts) < 3 or not parts[2]:
            raise TranscriptError(
                f"line {number}: expected 'start end word', found {line.strip()!r}", path=path
            )
        start, end = _float(parts[0]), _float(parts[1])
        if start is None or end is None:
            raise TranscriptError(
                f"line {number}: cannot parse the times {parts[0]!r} and {parts[1]!r} as seconds",
                path=path,
            )
        _check_span(start, end, f"line {number}", path)
        words.append(Word(start, end, " ".join(parts[2].split())))
    return words


# --- gentle JSON --------------------------------------------------------------------------------


def _is_time(value: object) -> bool:
    # JSON's true/false arrive as Python bools, which are ints: they are no times
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _parse_gentle(text: str, path: Path, warn: Warn) -> list[Word]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise TranscriptError(
            f"is not valid JSON (line {exc.lineno}: {exc.msg})", path=path
        ) from None
    except RecursionError:  # json's decoder recurses once per nesting level
        raise TranscriptError(
            "is JSON nested too deeply to be a gentle alignment", path=path
        ) from None
    if isinstance(data, dict) and "frames" in data and "names" in data:
        raise TranscriptError(
            "is a facial blendshape JSON (BEAT .json), not a transcript",
            path=path,
            hint="use the take's .TextGrid",
        )
    if not isinstance(data, dict) or not isinstance(data.get("words"), list):
        raise TranscriptError(
            "is JSON without a 'words' list, so not a gentle alignment", path=path
        )
    # (text, start, end) with None times for the words gentle could not align.
    entries: list[tuple[str, float | None, float | None]] = []
    damaged: dict[int, str] = {}  # entry index: a word whose times are missing or not numbers
    for i, item in enumerate(data["words"]):
        if not isinstance(item, dict):
            raise TranscriptError(f"words[{i}] is not an object", path=path)
        case = item.get("case")
        if case == "not-found-in-transcript":
            continue  # heard in the audio but not part of the text
        label = item.get("word")
        if not isinstance(label, str) or not label.strip():
            label = item.get("alignedWord")
        if not isinstance(label, str) or not label.strip() or label == "<unk>":
            continue
        start, end = item.get("start"), item.get("end")
        if case in (None, "success") and _is_time(start) and _is_time(end):
            _check_span(float(start), float(end), f"words[{i}] ({label!r})", path)
            entries.append((" ".join(label.split()), float(start), float(end)))
            continue
        # gentle gives an unaligned word no times at all; a success without both, or times that
        # are no numbers ("abc", true), are a damaged file: say so, and place the word as gentle's
        # unaligned ones, rather than refuse the file or fill the times in silently
        if case in (None, "success") or any(
            v is not None and not _is_time(v) for v in (start, end)
        ):
            damaged[len(entries)] = f"words[{i}] ({label!r}): start {start!r}, end {end!r}"
        entries.append((" ".join(label.split()), None, None))
    words: list[Word] = []
    left_out: list[int] = []  # unaligned words before the first or after the last aligned one
    i = 0
    while i < len(entries):
        label, start, end = entries[i]
        if start is not None and end is not None:
            words.append(Word(start, end, label))
            i += 1
            continue
        # A run of unaligned words between two aligned ones shares the gap between them.
        j = i
        while j < len(entries) and entries[j][1] is None:
            j += 1
        if words and j < len(entries):
            # gentle's float noise can make the next start fall a hair before the previous end;
            # never let a filled word start after the next word, so time order is kept.
            gap_end = float(entries[j][1])  # type: ignore[arg-type]
            gap_start = min(words[-1].end, gap_end)
            step = (gap_end - gap_start) / (j - i)
            for k in range(i, j):
                s = gap_start + (k - i) * step
                e = gap_end if k == j - 1 else gap_start + (k - i + 1) * step
                words.append(Word(s, e, entries[k][0]))
        else:
            left_out.extend(range(i, j))
        i = j
    if damaged:
        dropped = sum(k in damaged for k in left_out)
        fate = "so they are timed from their neighbours"
        if dropped == len(damaged):
            fate = "so they are left out: no timed word lies both before and after them"
        elif dropped:
            fate += (
                f", except {dropped} before the first or after the last timed word, which "
                f"{'is' if dropped == 1 else 'are'} left out"
            )
        warn(
            f"{path}: {len(damaged)} word(s) have no numeric start and end, {fate} "
            f"(first: {next(iter(damaged.values()))})"
        )
    return words


# --- plain text ---------------------------------------------------------------------------------

_PLAIN_WORD = re.compile(r"[^\W_]+(?:['’][^\W_]+)*")


def plain_words(text: str) -> list[str]:
    """Split running text into lower-case words, punctuation stripped.

    Apostrophes inside a word are kept (``"don't"``); hyphens and other punctuation separate words.
    """
    return [w.replace("’", "'") for w in _PLAIN_WORD.findall(text.lower())]


def sniff_transcript(text: str) -> str | None:
    """The transcript format of ``text`` (one of :data:`FORMATS`), or None when it is no transcript.

    None is returned for content that shares a transcript's extension but is something else:
    BEAT's facial-blendshape JSON and semantic-relevance tables, other JSON, Praat files that are
    not TextGrids.
    """
    head = text.lstrip("\ufeff \t\r\n")
    if head.startswith("File type") and "ooTextFile" in head[:200]:
        if not re.search(r'Object class\s*=\s*"TextGrid"', head[:400]):
            return None
        long_format = re.search(r"^\s*xmin\s*=", text, re.MULTILINE) is not None
        return "textgrid-long" if long_format else "textgrid-short"
    if head.startswith('"Praat chronological TextGrid'):
        return None
    if head.startswith(("{", "[")):
        prefix = head[:65536]
        if '"words"' in prefix or '"transcript"' in prefix:
            return "gentle-json"
        return None
    lines = text.splitlines()
    first = next((ln for ln in lines if ln.strip()), "")
    if _BEAT_SEMANTIC.match(first):
        return None
    if _is_table(lines):
        return "tsv"
    return "plain"


def _check_word_lengths(words: list[Word], path: Path) -> None:
    """Refuse a "word" no language has: a sign of a file that is no transcript (or lost its
    spaces), which would otherwise reach the aligner and the sentence model."""
    for k, w in enumerate(words):
        longest = max(w.text.split(), key=len, default="")
        if len(longest) > MAX_WORD_CHARS:
            raise TranscriptError(
                f"word {k + 1} ({longest[:20]!r}...) is {len(longest)} characters long, more "
                f"than a word can be ({MAX_WORD_CHARS} at most), so this is not a transcript",
                path=path,
                hint="give the words of the recording, separated by spaces",
            )


def read_transcript(path: str | os.PathLike[str], *, warn: Warn | None = None) -> Transcript:
    """Read a transcript, recognising its format from the content.

    Parameters
    ----------
    path : str or PathLike
        A Praat TextGrid (long or short text format; the tier named ``words`` is used, empty
        intervals are silence), a ``start end word`` table (tab- or space-separated, one word per
        line, an optional header line), gentle's JSON output, or plain text.
    warn : callable, optional
        Receives one line per doubtful but usable content: TextGrid intervals that overlap,
        gentle words without numeric times (``null``, ``"abc"``, ``true``). Default: a warning
        on the ``qpg`` logger.

    Returns
    -------
    Transcript
        Timed words sorted by start time, or (plain text) untimed lower-case words.

    Notes
    -----
    gentle JSON: words with ``case == "success"`` keep their ``start``/``end``. A word gentle could
    not align (``not-found-in-audio``) takes the span from the previous aligned word's end to the
    next aligned word's start, as QPGesture's preprocessing does; a run of several such words
    shares that gap in equal parts, and unaligned words before the
    first or after the last aligned word are dropped (as in the reference). A word whose times
    are missing or not numbers (``"start": "abc"``) is placed the same way, with a warning that
    names the file, the first such word and how many were dropped. The text is the
    transcript's spelling (``word``), ``alignedWord`` only when that is missing. Entries marked
    ``not-found-in-transcript`` are not part of the text and are skipped.

    Raises
    ------
    TranscriptError
        When the file is missing or unreadable, a folder, a device or a socket, or a FIFO that
        nothing is written to (:mod:`qpg_cli.inputs`), a TextGrid has no ``words`` tier (the
        message names the tiers found), a TextGrid's or a table's time cannot be parsed, a time
        is negative, or a word ends before it starts, or the file is another BEAT annotation
        (facial JSON, semantic table); when a word is longer than :data:`MAX_WORD_CHARS` or the
        file larger than :data:`MAX_TRANSCRIPT_BYTES` (not a transcript), or JSON is nested too
        deeply.
    """
    if warn is None:
        warn = logging.getLogger("qpg").warning
    path = Path(path)
    text = _read_text(path)
    if not text.strip():
        raise TranscriptError("is empty", path=path, hint="give the words of the recording")
    fmt = sniff_transcript(text)
    head = text.lstrip("\ufeff \t\r\n")
    if fmt is None and head.startswith(("{", "[")):
        fmt = "gentle-json"  # the JSON reader says precisely why it is not a gentle alignment
    if fmt is None:
        if head.startswith("File type"):
            raise TranscriptError("is a Praat file but not a TextGrid", path=path)
        if head.startswith('"Praat chronological'):
            raise TranscriptError(
                "is a chronological TextGrid, which is not supported",
                path=path,
                hint="save it from Praat as a text file (long or short format)",
            )
        raise TranscriptError(
            "is a BEAT semantic-relevance table (type, start, end, duration, score), "
            "not a transcript",
            path=path,
            hint="use the take's .TextGrid",
        )
    if fmt == "plain":
        untimed = [Word(math.nan, math.nan, w) for w in plain_words(text)]
        _check_word_lengths(untimed, path)
        return Transcript(tuple(untimed), timed=False, format="plain", path=str(path))
    if fmt == "gentle-json":
        words = _parse_gentle(text, path, warn)
    elif fmt == "tsv":
        words = _parse_table(text.splitlines(), path)
    else:
        words, fmt = _parse_textgrid(text, path, warn)
    _check_word_lengths(words, path)
    words.sort(key=lambda w: w.start)  # stable: equal starts keep the file's order
    return Transcript(tuple(words), timed=True, format=fmt, path=str(path))


# ----------------------------------------------------------------------------------------------
# writing


def _tg_number(x: float) -> str:
    # repr gives the shortest text that reads back as the same float, so a round trip is exact.
    return repr(float(x)) if x != int(x) else str(int(x))


def _tg_string(text: str) -> str:
    return '"' + " ".join(text.split()).replace('"', '""') + '"'


def write_textgrid(path: str | os.PathLike[str], transcript: Transcript, *, xmax: float) -> None:
    """Write ``transcript`` as a Praat TextGrid (long text format) with one ``words`` tier.

    The tier covers ``[0, xmax]`` without gaps: silence between words becomes empty intervals, as
    in BEAT's TextGrids. The file is written atomically.

    Parameters
    ----------
    path : str or PathLike
    transcript : Transcript
        Timed words, in time order, not overlapping (overlaps below 1 µs, as gentle's float
        rounding produces, are closed by starting the word at the previous end).
    xmax : float
        End of the tier in seconds (the recording's duration); at least the last word's end.

    Raises
    ------
    ValueError
        For an untimed transcript, overlapping words, or words past ``xmax``.
    """
    if not transcript.timed:
        raise ValueError("an untimed (plain text) transcript cannot be written as a TextGrid")
    if not xmax > 0 or not math.isfinite(xmax):
        raise ValueError(f"xmax must be a positive number of seconds, got {xmax}")
    intervals: list[tuple[float, float, str]] = []
    cursor = 0.0
    for w in transcript.words:
        start, end = float(w.start), float(w.end)
        if start < cursor - 1e-6:
            raise ValueError(f"word {w.text!r} at {start} s overlaps the previous word")
        start = max(start, cursor)
        end = max(end, start)
        if end > xmax + 1e-9:
            raise ValueError(f"word {w.text!r} ends at {end} s, after xmax = {xmax} s")
        if start > cursor:
            intervals.append((cursor, start, ""))
        intervals.append((start, min(end, xmax), w.text))
        cursor = min(end, xmax)
    if cursor < xmax:
        intervals.append((cursor, float(xmax), ""))
    x1 = _tg_number(xmax)
    lines = [
        'File type = "ooTextFile"',
        'Object class = "TextGrid"',
        "",
        "xmin = 0",
        f"xmax = {x1}",
        "tiers? <exists>",
        "size = 1",
        "item []:",
        "    item [1]:",
        '        class = "IntervalTier"',
        f"        name = {_tg_string(WORDS_TIER)}",
        "        xmin = 0",
        f"        xmax = {x1}",
        f"        intervals: size = {len(intervals)}",
    ]
    for i, (start, end, label) in enumerate(intervals, start=1):
        lines += [
            f"        intervals [{i}]:",
            f"            xmin = {_tg_number(start)}",
            f"            xmax = {_tg_number(end)}",
            f"            text = {_tg_string(label)}",
        ]
    with atomic_text(path) as fh:
        fh.write("\n".join(lines) + "\n")


def words_within(words: Iterable[Word], *, start: float, duration: float) -> list[Word]:
    """Words moved to a window ``[start, start + duration)`` of their recording and clipped to it.

    Times become relative to ``start``; words wholly outside are dropped, words straddling an
    edge are cut at it. Used to give a take's span (or its crop to the audio) its own words.
    """
    out = []
    for w in words:
        s, e = w.start - start, w.end - start
        if e <= 0 or s >= duration:
            continue
        out.append(replace(w, start=max(s, 0.0), end=min(e, duration)))
    return out
