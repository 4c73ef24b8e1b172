"""Timing a plain-text transcript against its speech.

Two methods, tried in order:

``pocketsphinx``
    Forced alignment with the optional ``pocketsphinx`` package (``pip install qpg[align]``), whose
    wheel bundles an en-us acoustic model and a 134k-word pronouncing dictionary, fully offline.
    Words missing from the dictionary get a pronunciation guess added to the decoder: numbers are
    read out (years the way they are spoken), words without a vowel letter are spelt
    (``tts`` → T IY T IY EH S), run-together compounds are split into dictionary words
    (``diffusestylegesture`` → diffuse style gesture), and anything else goes through a small set
    of English letter-to-sound rules. Every word is thus aligned against the audio rather than
    dropped, which keeps its neighbours from absorbing its sound. Words with no pronounceable
    letters at all (e.g. a CJK token) share the gap between their aligned neighbours.
``syllable-spread``
    The fallback when pocketsphinx is missing or fails (the reason is logged): speech segments are
    found from the frame energy, and the words are laid over them in order, each word inside one
    segment and its length in proportion to its syllable count (vowel groups).

Words over :data:`~qpg_cli.transcript.MAX_WORD_CHARS` letters are never given to pocketsphinx, and
a transcript of more than :data:`MAX_WORDS_PER_SECOND` words a second of speech is refused.

A transcript that already has times is returned unchanged (method ``"timed"``).
"""

from __future__ import annotations

import logging
import re
import unicodedata
from dataclasses import replace

import numpy as np

from .constants import SAMPLE_RATE
from .errors import TranscriptError
from .transcript import MAX_WORD_CHARS, Transcript, Word

log = logging.getLogger(__name__)

METHODS = ("timed", "pocketsphinx", "syllable-spread")

_FRAME_RATE = 100  # pocketsphinx segments are counted in 10-ms frames
# Fast speech has 5 or 6 words a second: far more words than that cannot be this recording's
# transcript, and pocketsphinx's search grows with the words (20k words: 16 s, then no path).
MAX_WORDS_PER_SECOND = 10.0
# Wide beams: with the decoder's defaults the alignment search loses the path on some files.
_DECODER_ARGS = {"bestpath": False, "beam": 1e-80, "wbeam": 1e-60, "pbeam": 1e-80}

# --- pronunciation guesses ------------------------------------------------------------------------

_NUMBER_WORDS = (
    "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen "
    "fifteen sixteen seventeen eighteen nineteen | _ _ twenty thirty forty fifty sixty seventy "
    "eighty ninety"
)
_ONES, _TENS = (part.split() for part in _NUMBER_WORDS.split("|"))
_SCALES = ((10**9, "billion"), (10**6, "million"), (1000, "thousand"))
_ORDINAL = {
    "one": "first",
    "two": "second",
    "three": "third",
    "five": "fifth",
    "eight": "eighth",
    "nine": "ninth",
    "twelve": "twelfth",
}


def _below_thousand(n: int) -> list[str]:
    words: list[str] = []
    if n >= 100:
        words += [_ONES[n // 100], "hundred"]
        n %= 100
    if n >= 20:
        words.append(_TENS[n // 10])
        n %= 10
        if n:
            words.append(_ONES[n])
    elif n or not words:
        words.append(_ONES[n])
    return words


def number_words(n: int, *, year: bool = False) -> list[str]:
    """English words for a non-negative integer, e.g. ``2023 -> twenty twenty three``.

    With ``year`` a number 1100–2099 is read as a year ("nineteen oh five", "two thousand five").
    """
    if n < 0:
        raise ValueError("n must be non-negative")
    if year and 1100 <= n <= 2099 and not 2000 <= n <= 2009:
        hi, lo = divmod(n, 100)
        if lo == 0:
            return [*_below_thousand(hi), "hundred"]
        return [*_below_thousand(hi), *(["oh", _ONES[lo]] if lo < 10 else _below_thousand(lo))]
    if n == 0:
        return ["zero"]
    words: list[str] = []
    for scale, name in _SCALES:
        if n >= scale:
            words += [*number_words(n // scale), name]
            n %= scale
    if n:
        words += _below_thousand(n)
    return words


def _ordinal(words: list[str]) -> list[str]:
    last = words[-1]
    if last in _ORDINAL:
        last = _ORDINAL[last]
    elif last.endswith("y"):
        last = last[:-1] + "ieth"
    else:
        last += "th"
    return [*words[:-1], last]


# Longest patterns first; each maps letters to ARPAbet phones of the en-us model.
_LTS_MULTI = (
    ("tion", "SH AH N"),
    ("sion", "ZH AH N"),
    ("ough", "AO"),
    ("augh", "AO"),
    ("eigh", "EY"),
    ("igh", "AY"),
    ("tch", "CH"),
    ("dge", "JH"),
    ("sch", "S K"),
    ("ch", "CH"),
    ("sh", "SH"),
    ("th", "TH"),
    ("ph", "F"),
    ("wh", "W"),
    ("gh", "G"),
    ("ck", "K"),
    ("ng", "NG"),
    ("qu", "K W"),
    ("ee", "IY"),
    ("ea", "IY"),
    ("oo", "UW"),
    ("ou", "AW"),
    ("ow", "OW"),
    ("oi", "OY"),
    ("oy", "OY"),
    ("ai", "EY"),
    ("ay", "EY"),
    ("au", "AO"),
    ("aw", "AO"),
    ("ei", "EY"),
    ("ey", "EY"),
    ("ie", "IY"),
    ("ue", "UW"),
    ("er", "ER"),
    ("ir", "ER"),
    ("ur", "ER"),
    ("ar", "AA R"),
    ("or", "AO R"),
)
_LTS_SINGLE = {
    "a": "AE",
    "b": "B",
    "c": "K",
    "d": "D",
    "e": "EH",
    "f": "F",
    "g": "G",
    "h": "HH",
    "i": "IH",
    "j": "JH",
    "k": "K",
    "l": "L",
    "m": "M",
    "n": "N",
    "o": "AA",
    "p": "P",
    "q": "K",
    "r": "R",
    "s": "S",
    "t": "T",
    "u": "AH",
    "v": "V",
    "w": "W",
    "x": "K S",
    "y": "IY",
    "z": "Z",
    "'": "",
}
_VOWELS = set("aeiouy")


def letter_to_sound(word: str) -> str:
    """A rough ARPAbet pronunciation of a lower-case ASCII word by English spelling rules.

    Only a guess for words missing from the dictionary; enough for the aligner to find the
    word's stretch of speech, not a phonetic transcription.
    """
    w = re.sub(r"[^a-z']", "", word.lower())
    if w.startswith(("kn", "wr", "gn")):
        w = w[1:]
    phones: list[str] = []
    i = 0
    while i < len(w):
        for pattern, ph in _LTS_MULTI:
            if w.startswith(pattern, i):
                phones += ph.split()
                i += len(pattern)
                break
        else:
            ch = w[i]
            nxt = w[i + 1] if i + 1 < len(w) else ""
            if ch == nxt and ch not in _VOWELS:  # doubled consonant: one sound
                i += 1
                continue
            if ch == "e" and i == len(w) - 1 and len(w) > 2 and phones:
                i += 1  # silent final e
                continue
            if ch in "cg" and nxt in ("e", "i", "y"):
                ph = "S" if ch == "c" else "JH"
            elif ch == "y" and (i == 0 or nxt in _VOWELS):
                ph = "Y"
            else:
                ph = _LTS_SINGLE.get(ch, "")
            phones += ph.split()
            i += 1
    return " ".join(phones)


def syllable_count(word: str) -> int:
    """Syllables of a word by counting vowel groups (at least 1); numbers are read out."""
    w = _ascii(word)
    if w.isdigit():
        return sum(syllable_count(x) for x in number_words(int(w[:15]), year=len(w) == 4))
    groups = re.findall(r"[aeiouy]+", w)
    n = len(groups)
    if n > 1 and w.endswith("e") and not w.endswith(("le", "ee", "ie", "ye")):
        n -= 1  # silent final e
    return max(n, 1)


def _ascii(text: str) -> str:
    """Lower-case ASCII letters, digits and apostrophes of ``text`` (accents removed)."""
    folded = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    return re.sub(r"[^a-z0-9']", "", folded.lower()).strip("'")


class _Pronouncer:
    """Finds or guesses a pronunciation for each word, adding guesses to the decoder."""

    def __init__(self, decoder) -> None:
        self.decoder = decoder

    def lookup(self, word: str) -> str | None:
        ph = self.decoder.lookup_word(word)
        return ph or None

    def _words_phones(self, words: list[str]) -> str | None:
        out = []
        for w in words:
            ph = self.lookup(w)
            if ph is None:
                return None
            out.append(ph)
        return " ".join(out)

    def _compound(self, word: str) -> str | None:
        """Phones of ``word`` split into the fewest dictionary words of 3+ letters, if any."""
        n = len(word)
        if n < 6 or n > 40:
            return None
        best: list[tuple[int, list[str]] | None] = [None] * (n + 1)
        best[0] = (0, [])
        for end in range(3, n + 1):
            for start in range(0, end - 2):
                prev = best[start]
                if prev is None:
                    continue
                piece = word[start:end]
                if self.lookup(piece) is None:
                    continue
                cand = (prev[0] + 1, [*prev[1], piece])
                if best[end] is None or cand[0] < best[end][0]:  # type: ignore[index]
                    best[end] = cand
        found = best[n]
        if found is None or found[0] < 2:
            return None
        return self._words_phones(found[1])

    def guesses(self, word: str) -> list[str]:
        """Pronunciations for an out-of-dictionary word, most likely first."""
        if word.isdigit():
            n = int(word[:15])
            readings = [number_words(n, year=len(word) == 4), number_words(n)]
            if len(word) > 1 and word.startswith("0"):
                readings = [[_ONES[int(c)] for c in word]]
            out = [self._words_phones(r) for r in readings]
            return list(dict.fromkeys(p for p in out if p))
        m = re.fullmatch(r"(\d+)(st|nd|rd|th)", word)
        if m:
            ph = self._words_phones(_ordinal(number_words(int(m.group(1)[:15]))))
            return [ph] if ph else []
        if re.search(r"\d", word):  # letters and digits, e.g. mp3: each run on its own
            parts = re.findall(r"\d+|[a-z']+", word)
            phones = [self.pronounce(p) for p in parts]
            return [" ".join(p[0] for p in phones if p)] if all(phones) else []
        out: list[str] = []
        if not _VOWELS & set(word) or len(word) <= 3:
            spelt = self._words_phones([c for c in word if c != "'"])
            if spelt:
                out.append(spelt)  # an acronym: read letter by letter
        compound = self._compound(word)
        if compound:
            out.append(compound)
        rules = letter_to_sound(word)
        if rules:
            out.append(rules)
        return list(dict.fromkeys(out))

    def pronounce(self, word: str) -> list[str]:
        ph = self.lookup(word)
        return [ph] if ph else self.guesses(word)

    def add(self, word: str) -> bool:
        """Make ``word`` known to the decoder (with alternates); False if no guess exists."""
        if self.lookup(word) is not None:
            return True
        guesses = self.guesses(word)
        for k, ph in enumerate(guesses):
            self.decoder.add_word(word if k == 0 else f"{word}({k + 1})", ph, True)
        return bool(guesses)


# --- pocketsphinx ------------------------------------------------------------------------------


class AlignmentFailed(RuntimeError):
    """Forced alignment did not produce a usable result (the message says why)."""


def _pocketsphinx_spans(texts: list[str], wav: np.ndarray) -> list[tuple[float, float] | None]:
    """Forced-align words (lower-case ASCII) to 16-kHz audio; None for words left out."""
    try:
        from pocketsphinx import Decoder
    except Exception as exc:  # ImportError, or a broken native library
        raise AlignmentFailed(f"pocketsphinx is not available ({exc.__class__.__name__})") from None
    try:
        decoder = Decoder(samprate=SAMPLE_RATE, loglevel="FATAL", **_DECODER_ARGS)
    except Exception as exc:
        raise AlignmentFailed(f"pocketsphinx could not start: {exc}") from None
    pron = _Pronouncer(decoder)
    aligned = []
    for i, t in enumerate(texts):
        try:
            # a word longer than any word is never given to the decoder: pocketsphinx crashed
            # (segfault) on freeing a decoder that had been given a 2-MB pronunciation guess
            known = bool(t) and len(t) <= MAX_WORD_CHARS and pron.add(t)
        except RuntimeError:  # the decoder refused the guess: time the word from its neighbours
            known = False
        if known:
            aligned.append(i)
    if not aligned:
        raise AlignmentFailed("no word of the transcript can be pronounced")
    pcm = (np.clip(wav, -1.0, 1.0) * 32767.0).round().astype("<i2").tobytes()
    try:
        decoder.set_align_text(" ".join(texts[i] for i in aligned))
        decoder.start_utt()
        decoder.process_raw(pcm, full_utt=True)
        decoder.end_utt()
        segments = list(decoder.seg())
    except Exception as exc:
        # seg() gives None when the search found no path (e.g. text that is not this speech):
        # say that, not the TypeError it causes
        log.debug("pocketsphinx: %s: %s", type(exc).__name__, exc)
        raise AlignmentFailed(
            "pocketsphinx found no alignment of the words in the speech"
        ) from None
    found = []
    for s in segments:
        base = re.sub(r"\(\d+\)$", "", s.word)
        if base.startswith(("<", "[")) or base == "":  # <sil>, <s>, </s>, [NOISE]
            continue
        found.append((base, s.start_frame / _FRAME_RATE, (s.end_frame + 1) / _FRAME_RATE))
    if [f[0] for f in found] != [texts[i] for i in aligned]:
        raise AlignmentFailed(
            f"pocketsphinx aligned {len(found)} of {len(aligned)} words (search lost the path)"
        )
    spans: list[tuple[float, float] | None] = [None] * len(texts)
    for i, (_, start, end) in zip(aligned, found, strict=True):
        spans[i] = (start, end)
    return spans


def _fill_gaps(
    spans: list[tuple[float, float] | None], duration: float
) -> list[tuple[float, float]]:
    """Give words without a span the gap between their neighbours, in equal shares."""
    out: list[tuple[float, float]] = []
    i = 0
    n = len(spans)
    while i < n:
        span = spans[i]
        if span is not None:
            out.append(span)
            i += 1
            continue
        j = i
        while j < n and spans[j] is None:
            j += 1
        lo = out[-1][1] if out else (spans[j][0] if j < n else 0.0)  # type: ignore[index]
        hi = spans[j][0] if j < n else (out[-1][1] if out else duration)  # type: ignore[index]
        hi = max(hi, lo)
        step = (hi - lo) / (j - i)
        out += [(lo + k * step, lo + (k + 1) * step) for k in range(j - i)]
        i = j
    return out


# --- syllable spread -----------------------------------------------------------------------------


def speech_segments(
    wav: np.ndarray,
    *,
    sr: int = SAMPLE_RATE,
    threshold_db: float = -35.0,
    min_gap: float = 0.15,
    min_length: float = 0.05,
) -> np.ndarray:
    """Stretches of speech found from the frame energy.

    Frames of 10 ms (25-ms RMS windows) louder than ``threshold_db`` relative to the recording's
    loud level (its 95th-percentile frame) are speech; pauses shorter than ``min_gap`` (stop
    closures, short breaths) are bridged and segments shorter than ``min_length`` dropped.

    Parameters
    ----------
    wav : np.ndarray, shape (S,)
    sr : int

    Returns
    -------
    np.ndarray, shape (K, 2), float64
        Start and end times in seconds, in order, not overlapping.
    """
    import librosa

    wav = np.asarray(wav, dtype=np.float32)
    hop = sr // 100
    if wav.size < hop:
        return np.zeros((0, 2))
    rms = librosa.feature.rms(y=wav, frame_length=int(0.025 * sr), hop_length=hop, center=True)[0]
    db = 20.0 * np.log10(np.maximum(rms, 1e-8))
    loud = np.percentile(db, 95)
    if loud <= -90.0:  # digital silence
        return np.zeros((0, 2))
    voiced = np.concatenate([[False], db > loud + threshold_db, [False]])
    edges = np.flatnonzero(np.diff(voiced.astype(np.int8)))
    segs = edges.reshape(-1, 2).astype(np.float64) / 100.0  # [start, end) frames -> seconds
    merged: list[list[float]] = []
    for start, end in segs:
        if merged and start - merged[-1][1] < min_gap:
            merged[-1][1] = end
        else:
            merged.append([start, end])
    duration = wav.size / sr
    out = [(max(s, 0.0), min(e, duration)) for s, e in merged if e - s >= min_length]
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def syllable_spread(
    texts: list[str], wav: np.ndarray, *, sr: int = SAMPLE_RATE
) -> list[tuple[float, float]]:
    """Lay words over the speech segments in order, lengths in proportion to syllables.

    Each word is placed wholly inside one segment: the segment holding the middle of the word's
    share of the total speech time. Inside a segment its words fill it end to end, in order.
    Without any detected speech the words are spread over the whole recording.

    Returns
    -------
    list of (start, end) in seconds, one per word, non-decreasing.
    """
    duration = len(wav) / sr
    segs = speech_segments(wav, sr=sr)
    if len(segs) == 0:
        segs = np.array([[0.0, duration]])
    weights = np.array([syllable_count(t) for t in texts], dtype=np.float64)
    if len(texts) == 0:
        return []
    lengths = segs[:, 1] - segs[:, 0]
    seg_cum = np.concatenate([[0.0], np.cumsum(lengths)])
    word_cum = np.concatenate([[0.0], np.cumsum(weights)]) / weights.sum() * seg_cum[-1]
    middles = (word_cum[:-1] + word_cum[1:]) / 2.0
    owner = np.clip(np.searchsorted(seg_cum, middles, side="right") - 1, 0, len(segs) - 1)
    owner = np.maximum.accumulate(owner)  # order is kept even with float ties
    spans: list[tuple[float, float]] = []
    for k in range(len(segs)):
        members = np.flatnonzero(owner == k)
        if members.size == 0:
            continue
        w = weights[members]
        edges = segs[k, 0] + np.concatenate([[0.0], np.cumsum(w)]) / w.sum() * lengths[k]
        edges[-1] = segs[k, 1]
        spans += [(float(edges[m]), float(edges[m + 1])) for m in range(members.size)]
    return spans


# --- entry point ----------------------------------------------------------------------------------


def align_transcript(
    transcript: Transcript, wav: np.ndarray, *, sr: int = SAMPLE_RATE
) -> tuple[Transcript, str]:
    """Give every word of an untimed transcript its time in the speech.

    Parameters
    ----------
    transcript : Transcript
        Untimed (plain text) words; a timed transcript is returned unchanged (once its word
        count has been checked).
    wav : np.ndarray, shape (S,)
        The speech, mono float; resampled to 16 kHz if ``sr`` differs.
    sr : int
        Sample rate of ``wav``.

    Returns
    -------
    transcript : Transcript
        The same words with times in seconds (``timed=True``), in order and non-overlapping.
    method : str
        ``"timed"``, ``"pocketsphinx"`` or ``"syllable-spread"`` (see the module docstring).

    Raises
    ------
    TranscriptError
        When there are more than :data:`MAX_WORDS_PER_SECOND` words a second of speech (plus 10).
    """
    wav = np.asarray(wav, dtype=np.float32)
    if wav.ndim != 1:
        raise ValueError(f"expected mono audio of shape (S,), got shape {wav.shape}")
    duration = wav.size / sr
    # Refused, not placed, timed or not: 330k words over 20 s took 2 minutes and 1.4 GB to
    # place and embed, and a generated TextGrid can hold as many. Timed words past the end of
    # the speech are not counted: they are clipped (a long take's TextGrid on a part of it).
    words = transcript.words
    count = sum(w.start < duration for w in words) if transcript.timed else len(words)
    if count > MAX_WORDS_PER_SECOND * duration + 10:
        raise TranscriptError(
            f"has {count} words for {duration:.1f} s of speech, more than "
            f"{MAX_WORDS_PER_SECOND:g} a second, so it is not the transcript of this recording",
            path=transcript.path,
            hint="give the recording's own transcript, or none",
        )
    if transcript.timed:
        return transcript, "timed"
    if not transcript.words:
        return replace(transcript, timed=True), "syllable-spread"  # nothing to place
    if sr != SAMPLE_RATE:
        from .audio import resample_audio

        wav = resample_audio(wav, orig_sr=sr, sr=SAMPLE_RATE)
    duration = wav.size / SAMPLE_RATE
    texts = [_ascii(w.text) for w in transcript.words]
    method = "pocketsphinx"
    try:
        spans = _fill_gaps(_pocketsphinx_spans(texts, wav), duration)
    except AlignmentFailed as exc:
        log.warning("forced alignment unavailable, spreading words by syllables: %s", exc)
        method = "syllable-spread"
        spans = syllable_spread(texts, wav, sr=SAMPLE_RATE)
    words = []
    cursor = 0.0
    for w, (start, end) in zip(transcript.words, spans, strict=True):
        # clamp into the recording and keep the words in order, never overlapping
        start = min(max(start, cursor, 0.0), duration)
        end = min(max(end, start), duration)
        words.append(Word(start=float(start), end=float(end), text=w.text))
        cursor = end
    return replace(transcript, words=tuple(words), timed=True), method
