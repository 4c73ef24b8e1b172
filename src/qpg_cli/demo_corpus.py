"""The built-in demo corpus: synthetic speech, transcripts and gestures in the BEAT v0.2 layout.

``qpg demo-corpus DIR`` writes a small corpus that every stage of qpg accepts as if it were BEAT,
so that the tool can be tried (and tested) without the 76 hours of real data. It is synthetic,
deterministic and cheap (ten minutes of corpus in a few seconds), and it carries the structure that
speech-driven gesture matching exploits, planted on purpose so that tests can prove the method
finds it.

Layout (BEAT v0.2 naming, type 0 = speech)::

    DIR/<speaker id>/<id>_<name>_0_<take>_<take>.bvh        75-joint BEAT skeleton, 120 fps
    DIR/<speaker id>/<id>_<name>_0_<take>_<take>.wav        16 kHz mono PCM16
    DIR/<speaker id>/<id>_<name>_0_<take>_<take>.TextGrid   long format, tier "words"

Speakers (:data:`SPEAKERS`) use the ids of BEAT's ten 4-hour speakers (1, 2, 3, 4, 6, 7, 8, 9, 11,
21) with synthetic names (``1_alba``, ``2_bruno``, ...), so the official BEAT split applies.

Take numbering (:func:`demo_takes`): of ``takes`` takes per speaker, ``round(takes / 10)`` (at
least one when ``takes >= 2``) are test takes, numbered 1, 2, ... 8, 65, 73, 81, 87, 95, 103, 111;
as many (at least one when ``takes >= 3``) are validation takes 57, 58, ... 64, 72, 80, ...; the
rest are training takes 9, 10, ... 56, 66, ... For 10 takes: test 1, validation 57, training 9-16.
The official BEAT split (docs/beat-format.md §3) then gives about 10 % test, 10 % validation.

Planted relations (what the tests of the whole project check):

* **Words sound the same.** A vocabulary of 57 English words (:data:`VOCABULARY`, ARPAbet-like
  pronunciations) is synthesised by a source-filter model: a glottal pulse train (speaker pitch,
  1 % jitter, 5 % shimmer, phrase declination) through time-varying formant resonators, plus
  band-pass noise for fricatives and stop bursts and aspiration. Each word has fixed phones,
  durations and formant targets, so it always sounds the same up to the speaker's pitch, tempo and
  vocal-tract length (and the intonation of its phrase). Each word has one stressed syllable,
  louder (+4 dB), longer (x1.4 vowel) and higher (+6 % pitch).
* **Pitch accents.** Each content word carries a pitch accent with probability
  :data:`ACCENT_RATE` (semantic words always do): its stressed syllable is a further +3 dB louder
  and rises +16 % instead of +6 %. Accents are drawn per occurrence, so they are heard in the
  audio but not written in the transcript.
* **Phrases and pauses.** Takes are random phrases of 2-7 words from templates
  (:data:`PHRASE_TEMPLATES`), separated by pauses of 0.3-1.2 s; the TextGrid has an empty interval
  for each pause. Word times are exact (the synthesis timeline), rounded to 1 ms.
* **Beats on accents.** Each accented word's stressed-syllable onset
  (:attr:`TakePlan.accented_onsets`) gets a beat stroke of the dominant hand (down and slightly
  forward), whose wrist-speed peak lies within ±40 ms of the onset (jitter N(0, 15 ms) clipped; a
  stroke closer than 0.3 s to the previous one is skipped). Unaccented words get none, so only
  the audio tells which words of a phrase are beaten, as beat gestures follow prosodic prominence
  in real speech. A phrase is gestured with both hands with a speaker-specific probability.
  Before a phrase the hands rise into gesture space, and they return to rest (arms hanging beside
  the hips, idle sway) in pauses longer than 0.6 s. The head nods with the beats.
* **Semantic gestures** (:data:`SEMANTIC_GESTURES`), over the word, with their stroke at the
  stressed onset: "big" spreads both arms (wrists about a metre apart), "small" brings both hands
  close together in front, "me" puts the dominant hand on the chest, "you" points forward with
  the dominant arm, "up" raises the dominant hand above the head, "no" shakes the head.
* **Style and variation.** Per speaker (:class:`DemoSpeaker`): pitch, tempo, vocal-tract length,
  gesture amplitude, handedness, two-handed rate and bone scale. Per take: random phrase choice,
  order and pause lengths, stroke amplitude and direction jitter, hold-position drift, idle sway,
  so no two takes are copies. Fingers keep a relaxed constant pose and the legs are still.

The ground truth is not written to disk (the tool never needs it): :func:`plan_take` regenerates
it from ``(speaker, take, seconds, seed)``, and :func:`stressed_onsets` recomputes the stressed
onsets from any transcript of vocabulary words (which of them are accented only the plan knows).
Each take draws its random numbers from ``SeedSequence([seed, speaker id, take, stream])``
(stream 0 plan, 1 audio, 2 motion), so the same arguments always give byte-identical files and
one take can be regenerated alone.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy import signal
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.special import ndtr

from .atomic import atomic_path, check_writable
from .beat_skeleton import beat_skeleton
from .bvh import BvhMotion, Skeleton, write_bvh
from .errors import CorpusError, check_seed
from .kinematics import forward_kinematics, forward_kinematics_rotations
from .outputs import check_outputs
from .rotations import euler_to_matrix, matrix_to_euler
from .transcript import Transcript, Word, write_textgrid

SAMPLE_RATE = 16000
"""Audio sample rate of the demo corpus (Hz)."""

FPS = 120
"""Motion frame rate of the demo corpus (BEAT's)."""

FRAME_TIME_TEXT = "0.008333"
"""The ``Frame Time:`` line of the demo BVH files, as BEAT writes it."""

_PLAN, _AUDIO, _MOTION = 0, 1, 2  # random streams of one take

# ----------------------------------------------------------------------------------------------
# speakers


@dataclass(frozen=True)
class DemoSpeaker:
    """Style of one synthetic speaker.

    Attributes
    ----------
    id : int
        BEAT speaker id (one of the 4-hour speakers).
    name : str
        Lower-case synthetic name, the second field of the file names.
    pitch : float
        Mean fundamental frequency in Hz.
    vocal_tract : float
        Formant frequency scale (shorter vocal tract: higher formants).
    tempo : float
        Speaking rate; phone durations are divided by it.
    amplitude : float
        Gesture stroke amplitude factor.
    hand : str
        Dominant hand, ``"right"`` or ``"left"``.
    two_handed : float
        Probability that a phrase is gestured with both hands.
    scale : float
        Bone length scale of the BEAT skeleton (body size).
    """

    id: int
    name: str
    pitch: float
    vocal_tract: float
    tempo: float
    amplitude: float
    hand: str
    two_handed: float
    scale: float


SPEAKERS: tuple[DemoSpeaker, ...] = (
    DemoSpeaker(1, "alba", 205.0, 1.10, 1.00, 1.00, "right", 0.30, 0.94),
    DemoSpeaker(2, "bruno", 112.0, 1.00, 0.92, 1.15, "right", 0.45, 1.04),
    DemoSpeaker(3, "clara", 222.0, 1.12, 1.08, 0.85, "left", 0.25, 0.92),
    DemoSpeaker(4, "dario", 126.0, 0.98, 1.05, 1.25, "right", 0.55, 1.00),
    DemoSpeaker(6, "elena", 192.0, 1.08, 0.95, 1.10, "right", 0.35, 0.96),
    DemoSpeaker(7, "felix", 101.0, 0.96, 1.00, 0.90, "left", 0.30, 1.06),
    DemoSpeaker(8, "greta", 232.0, 1.12, 1.10, 1.05, "right", 0.40, 0.93),
    DemoSpeaker(9, "hugo", 118.0, 1.00, 0.90, 1.20, "right", 0.50, 1.08),
    DemoSpeaker(11, "iris", 200.0, 1.10, 1.02, 0.80, "left", 0.20, 0.95),
    DemoSpeaker(21, "jonas", 108.0, 0.97, 0.97, 1.00, "right", 0.35, 1.02),
)
"""The ten demo speakers, in the order ``write_demo_corpus(speakers=n)`` takes them."""


def demo_speaker(speaker: int | str | DemoSpeaker) -> DemoSpeaker:
    """The :class:`DemoSpeaker` with this BEAT id or name."""
    if isinstance(speaker, DemoSpeaker):
        return speaker
    for s in SPEAKERS:
        if speaker in (s.id, s.name):
            return s
    known = ", ".join(f"{s.id}_{s.name}" for s in SPEAKERS)
    raise KeyError(f"no demo speaker {speaker!r} (known: {known})")


# ----------------------------------------------------------------------------------------------
# take numbers and the official split

_TEST_TAKES = (*range(1, 9), 65, 73, 81, 87, 95, 103, 111)
_VAL_TAKES = (*range(57, 65), 72, 80, 86, 94, 102, 110, 118)
_TRAIN_TAKES = (
    *range(9, 57),
    *range(66, 72),
    *range(74, 80),
    *range(82, 86),
    *range(88, 94),
    *range(96, 102),
    *range(104, 110),
    *range(112, 118),
)


def demo_takes(takes: int) -> list[tuple[int, str]]:
    """Take numbers of a speaker with ``takes`` takes, and their official BEAT split.

    Parameters
    ----------
    takes : int
        Takes per speaker, 1 to 110.

    Returns
    -------
    list of (int, str)
        ``(take number, "train" | "val" | "test")`` in increasing take number. About 10 % test
        (at least one when ``takes >= 2``), 10 % validation (at least one when ``takes >= 3``).
    """
    if not 1 <= takes <= 110:
        raise CorpusError(
            f"cannot make {takes} takes per speaker",
            hint="give 1 to 110 takes (the BEAT speech take numbers that fit the official split)",
        )
    tenth = int(takes / 10 + 0.5)
    n_test = 0 if takes < 2 else max(1, tenth)
    n_val = 0 if takes < 3 else max(1, tenth)
    n_train = takes - n_test - n_val
    out = [(t, "test") for t in _TEST_TAKES[:n_test]]
    out += [(t, "val") for t in _VAL_TAKES[:n_val]]
    out += [(t, "train") for t in _TRAIN_TAKES[:n_train]]
    return sorted(out)


def demo_stem(speaker: int | str | DemoSpeaker, take: int) -> str:
    """BEAT v0.2 file stem of a demo take, e.g. ``"1_alba_0_9_9"``."""
    s = demo_speaker(speaker)
    return f"{s.id}_{s.name}_0_{take}_{take}"


# ----------------------------------------------------------------------------------------------
# vocabulary and phones

# Pronunciations: phones separated by spaces, syllables by ".", the stressed syllable marked "'".
VOCABULARY: dict[str, str] = {
    # function words (no beat gesture)
    "i": "'ay",
    "we": "'w iy",
    "it": "'ih t",
    "is": "'ih z",
    "the": "'dh ah",
    "a": "'ah",
    "and": "'ae n d",
    "so": "'s ow",
    "that": "'dh ae t",
    "this": "'dh ih s",
    "to": "'t uw",
    "of": "'ah v",
    "in": "'ih n",
    "not": "'n aa t",
    "can": "'k ae n",
    "do": "'d uw",
    "my": "'m ay",
    "are": "'aa r",
    "have": "'h ae v",
    # content words
    "think": "'th ih ng k",
    "feel": "'f iy l",
    "see": "'s iy",
    "like": "'l ay k",
    "go": "'g ow",
    "really": "'r ih . l iy",
    "very": "'v eh . r iy",
    "people": "'p iy . p ah l",
    "time": "'t ay m",
    "thing": "'th ih ng",
    "way": "'w ey",
    "good": "'g uh d",
    "important": "ih m . 'p ao r . t ah n t",
    "always": "'ao l . w ey z",
    "maybe": "'m ey . b iy",
    "work": "'w er k",
    "family": "'f ae . m ah . l iy",
    "money": "'m ah . n iy",
    "friends": "'f r eh n d z",
    "happy": "'h ae . p iy",
    "problem": "'p r aa . b l ah m",
    "story": "'s t ao . r iy",
    "world": "'w er l d",
    "together": "t ah . 'g eh . dh er",
    "music": "'m y uw . z ih k",
    "city": "'s ih . t iy",
    "learn": "'l er n",
    "day": "'d ey",
    "home": "'h ow m",
    "different": "'d ih . f r ah n t",
    "around": "ah . 'r aw n d",
    "everything": "'eh v . r iy . th ih ng",
    # content words with their own gesture
    "big": "'b ih g",
    "small": "'s m ao l",
    "me": "'m iy",
    "you": "'y uw",
    "up": "'ah p",
    "no": "'n ow",
}
"""Every word of the demo corpus and its pronunciation (stressed syllable marked ``'``)."""

FUNCTION_WORDS = frozenset(
    {
        "i",
        "we",
        "it",
        "is",
        "the",
        "a",
        "and",
        "so",
        "that",
        "this",
        "to",
        "of",
        "in",
        "not",
        "can",
        "do",
        "my",
        "are",
        "have",
    }
)
"""Words that never carry a pitch accent, so never a beat (all others are content words)."""

SEMANTIC_GESTURES: dict[str, str] = {
    "big": "both arms spread wide, wrists about a metre apart",
    "small": "both hands close together in front of the belly",
    "me": "the dominant hand on the chest",
    "you": "the dominant arm pointing forward at shoulder height",
    "up": "the dominant hand raised above the head",
    "no": "a head shake (about 3 Hz)",
}
"""The words that come with their own gesture, and what it is."""

# Phrase templates: slots in braces; "{adj}" etc. draw from _SLOTS.
PHRASE_TEMPLATES: tuple[str, ...] = (
    "i think it is {adj}",
    "{subj} like the {noun}",
    "{subj} see the {noun}",
    "it is {adv} {adj}",
    "this is a {adj} {noun}",
    "that is a {adj} {noun}",
    "no {subj} can not do it",
    "{subj} feel {adj}",
    "you can see the {noun}",
    "my {noun} is {adj}",
    "we do it together",
    "it is up to {obj}",
    "so {subj} go up",
    "and {subj} have a {adj} {noun}",
    "the {noun} of the {noun}",
    "maybe {subj} can see {obj}",
    "the {noun} is {adv} {adj} to me",
    "no it is not {adj}",
    "i like {noun} and {noun}",
    "everything is different",
    "{subj} learn {adv} {adj} {noun}",
    "this is my {noun}",
    "{subj} go around the {noun}",
    "i think {subj} are {adj}",
)
"""Phrase templates of the demo transcripts."""

_SLOTS: dict[str, tuple[str, ...]] = {
    "subj": ("i", "we", "you", "people"),
    "obj": ("me", "you", "it", "this", "that"),
    "adj": ("big", "small", "good", "important", "happy", "different"),
    "adv": ("really", "very", "always", "maybe"),
    "noun": (
        "thing",
        "way",
        "time",
        "people",
        "work",
        "family",
        "money",
        "friends",
        "problem",
        "story",
        "world",
        "music",
        "city",
        "day",
        "home",
    ),
}

# Vowels: duration (s) and formants F1-F3 (Hz) of an adult male voice.
_VOWELS: dict[str, tuple[float, tuple[float, float, float]]] = {
    "iy": (0.11, (270, 2290, 3010)),
    "ih": (0.08, (390, 1990, 2550)),
    "eh": (0.09, (530, 1840, 2480)),
    "ae": (0.12, (660, 1720, 2410)),
    "aa": (0.12, (730, 1090, 2440)),
    "ao": (0.12, (570, 840, 2410)),
    "uh": (0.08, (440, 1020, 2240)),
    "uw": (0.11, (300, 870, 2240)),
    "ah": (0.08, (640, 1190, 2390)),
    "er": (0.11, (490, 1350, 1690)),
}
_DIPHTHONGS = {"ay": ("aa", "iy"), "ey": ("eh", "iy"), "ow": ("ao", "uw"), "aw": ("aa", "uh")}
_DIPHTHONG_DURATION = 0.16

# Noise colours (band-pass, Hz): fricatives and stop bursts.
_NOISE_BANDS: dict[str, tuple[float, float]] = {
    "s": (4000, 7600),
    "sh": (2000, 5000),
    "f": (1200, 7000),
    "th": (1500, 7600),
    "lab": (300, 2500),
    "alv": (3000, 6500),
    "vel": (1500, 3500),
}
_NOISE_TYPES = tuple(_NOISE_BANDS)

_LOCI = {
    "lab": (300, 900, 2200),
    "alv": (300, 1700, 2700),
    "vel": (300, 1900, 2300),
    "pal": (300, 2000, 2600),
}

_NEUTRAL = (500.0, 1500.0, 2500.0)


@dataclass(frozen=True)
class _Seg:
    """One piece of a phone: constant source levels over ``dur`` seconds."""

    dur: float
    av: float = 0.0  # voicing level
    asp: float = 0.0  # aspiration (noise through the formants)
    noise: str | None = None  # frication / burst colour
    level: float = 0.0  # its level
    f_start: tuple[float, float, float] | None = None
    f_end: tuple[float, float, float] | None = None
    nasal: bool = False


def _stop(place: str, voiced: bool, burst: str) -> list[_Seg]:
    locus = _LOCI[place]
    if voiced:
        return [
            _Seg(0.05, av=0.08, f_start=locus, f_end=locus),
            _Seg(0.010, av=0.25, noise=burst, level=0.25, f_start=locus, f_end=locus),
        ]
    return [
        _Seg(0.06, f_start=locus, f_end=locus),
        _Seg(0.012, noise=burst, level=0.5, f_start=locus, f_end=locus),
        _Seg(0.035, asp=0.35),
    ]


def _fricative(colour: str, level: float, dur: float, voiced: bool, place: str) -> list[_Seg]:
    locus = _LOCI[place]
    av = 0.3 if voiced else 0.0
    lev = level * (0.6 if voiced else 1.0)
    return [_Seg(dur, av=av, noise=colour, level=lev, f_start=locus, f_end=locus)]


def _voiced(dur: float, av: float, formants: tuple[float, ...], nasal: bool = False) -> list[_Seg]:
    f = (float(formants[0]), float(formants[1]), float(formants[2]))
    return [_Seg(dur, av=av, f_start=f, f_end=f, nasal=nasal)]


_CONSONANTS: dict[str, list[_Seg]] = {
    "p": _stop("lab", False, "lab"),
    "b": _stop("lab", True, "lab"),
    "t": _stop("alv", False, "alv"),
    "d": _stop("alv", True, "alv"),
    "k": _stop("vel", False, "vel"),
    "g": _stop("vel", True, "vel"),
    "s": _fricative("s", 0.35, 0.10, False, "alv"),
    "z": _fricative("s", 0.35, 0.08, True, "alv"),
    "sh": _fricative("sh", 0.4, 0.10, False, "pal"),
    "f": _fricative("f", 0.15, 0.09, False, "lab"),
    "v": _fricative("f", 0.15, 0.06, True, "lab"),
    "th": _fricative("th", 0.12, 0.08, False, "alv"),
    "dh": _fricative("th", 0.12, 0.05, True, "alv"),
    "h": [_Seg(0.06, asp=0.5)],
    "m": _voiced(0.07, 0.4, (250, 1000, 2200), nasal=True),
    "n": _voiced(0.06, 0.4, (250, 1700, 2600), nasal=True),
    "ng": _voiced(0.07, 0.4, (250, 2000, 2400), nasal=True),
    "l": _voiced(0.06, 0.6, (360, 1300, 2700)),
    "r": _voiced(0.06, 0.6, (420, 1300, 1600)),
    "w": _voiced(0.05, 0.6, (300, 700, 2200)),
    "y": _voiced(0.05, 0.6, (280, 2200, 3000)),
}


def _vowel(phone: str) -> list[_Seg]:
    if phone in _DIPHTHONGS:
        a, b = _DIPHTHONGS[phone]
        return [_Seg(_DIPHTHONG_DURATION, av=1.0, f_start=_VOWELS[a][1], f_end=_VOWELS[b][1])]
    dur, f = _VOWELS[phone]
    return [_Seg(dur, av=1.0, f_start=f, f_end=f)]


def _is_vowel(phone: str) -> bool:
    return phone in _VOWELS or phone in _DIPHTHONGS


@dataclass(frozen=True)
class _WordSound:
    """A word's segments at tempo 1, and where its stressed syllable lies (seconds)."""

    segs: tuple[_Seg, ...]
    duration: float
    stress_start: float
    stress_end: float
    stress_vowel: float  # centre of the stressed vowel


@cache
def _word_sound(word: str) -> _WordSound:
    pron = VOCABULARY[word]
    syllables = [s.strip() for s in pron.split(".")]
    polysyllabic = len(syllables) > 1
    function = word in FUNCTION_WORDS
    segs: list[_Seg] = []
    t = 0.0
    stress = (0.0, 0.0, 0.0)
    for syl in syllables:
        stressed = syl.startswith("'")
        s0 = t
        vowel_centre = t
        for phone in syl.lstrip("'").split():
            vowel = _is_vowel(phone)
            parts = _vowel(phone) if vowel else _CONSONANTS[phone]
            if stressed:
                dur_k, amp_k = (1.4, 1.6) if vowel else (1.1, 1.3)
            elif polysyllabic:
                dur_k, amp_k = (0.8, 0.8) if vowel else (1.0, 0.9)
            else:
                dur_k, amp_k = 1.0, 1.0
            if function:
                dur_k, amp_k = dur_k * 0.85, amp_k * 0.8
            for p in parts:
                seg = _Seg(
                    p.dur * dur_k,
                    p.av * amp_k,
                    p.asp * amp_k,
                    p.noise,
                    p.level * amp_k,
                    p.f_start,
                    p.f_end,
                    p.nasal,
                )
                if vowel:
                    vowel_centre = t + seg.dur / 2
                segs.append(seg)
                t += seg.dur
        if stressed:
            stress = (s0, t, vowel_centre)
    return _WordSound(tuple(segs), t, *stress)


def word_duration(word: str, *, tempo: float = 1.0) -> float:
    """Spoken duration of a vocabulary word in seconds, rounded to 1 ms."""
    return round(_word_sound(word).duration / tempo, 3)


def stress_fraction(word: str) -> float:
    """Where a vocabulary word's stressed syllable starts, as a fraction of the word's duration.

    It does not depend on the speaker: tempo scales all of a word's phones alike.
    """
    ws = _word_sound(word)
    return ws.stress_start / ws.duration


def stressed_onsets(words: Iterable[Word] | Transcript, *, content_only: bool = True) -> np.ndarray:
    """Stressed-syllable onset times of the vocabulary words of a transcript.

    Parameters
    ----------
    words : Transcript or iterable of Word
        Timed words (e.g. read back from a demo TextGrid); words outside :data:`VOCABULARY` are
        ignored.
    content_only : bool
        Only content words (those that may carry a pitch accent, and with it a beat or a
        semantic gesture); otherwise function words too.

    Returns
    -------
    np.ndarray, shape (N,), float64
        Onset times in seconds, in word order.
    """
    items = words.words if isinstance(words, Transcript) else words
    out = [
        w.start + stress_fraction(w.text) * (w.end - w.start)
        for w in items
        if w.text in VOCABULARY and not (content_only and w.text in FUNCTION_WORDS)
    ]
    return np.asarray(out, dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# the plan of one take (the ground truth)


@dataclass(frozen=True)
class PlannedWord:
    """One spoken word of a take.

    Attributes
    ----------
    text : str
    start, end : float
        Seconds (multiples of 1 ms).
    stress_onset, stress_end : float
        The stressed syllable's span in seconds.
    phrase : int
        Index of its phrase in :attr:`TakePlan.phrases`.
    accented : bool
        Whether it carries a pitch accent (content words only): its stressed syllable is then
        louder and higher, and it gets the beat. Heard in the audio, not written in the
        transcript.
    """

    text: str
    start: float
    end: float
    stress_onset: float
    stress_end: float
    phrase: int
    accented: bool = False

    @property
    def content(self) -> bool:
        return self.text not in FUNCTION_WORDS


@dataclass(frozen=True)
class Stroke:
    """One planted gesture stroke.

    Attributes
    ----------
    time : float
        When the wrist speed peaks (seconds): ``onset`` plus a jitter of at most 40 ms.
    onset : float
        The stressed-syllable onset it is locked to.
    word : int
        Index of the word in :attr:`TakePlan.words`.
    kind : str
        ``"beat"`` or a semantic word of :data:`SEMANTIC_GESTURES` (except ``"no"``, which is a
        head shake listed in :attr:`TakePlan.head_shakes`, and also gets a beat).
    hands : str
        ``"dominant"`` or ``"both"``.
    amplitude : float
        Beat displacement in units of the arm length (semantic gestures: target jitter scale).
    direction : tuple of 3 float
        Beat direction (unit vector, world axes, right-handed speaker; x is mirrored for the
        left hand) or the semantic target's jitter (arm lengths).
    """

    time: float
    onset: float
    word: int
    kind: str
    hands: str
    amplitude: float
    direction: tuple[float, float, float]


@dataclass(frozen=True)
class TakePlan:
    """Everything planted in one take; regenerated by :func:`plan_take`.

    Attributes
    ----------
    speaker : DemoSpeaker
    take : int
    seconds : float
    seed : int
    words : tuple of PlannedWord
    phrases : tuple of (float, float)
        Start and end of each phrase (seconds).
    two_handed : tuple of bool
        Per phrase, whether the non-dominant hand gestures too.
    holds : tuple of (float, float, float)
        Per phrase, the jitter of the gesture-space hold position (arm lengths).
    strokes : tuple of Stroke
        In time order.
    head_shakes : tuple of (float, float)
        Onset and end of each "no".
    """

    speaker: DemoSpeaker
    take: int
    seconds: float
    seed: int
    words: tuple[PlannedWord, ...]
    phrases: tuple[tuple[float, float], ...]
    two_handed: tuple[bool, ...]
    holds: tuple[tuple[float, float, float], ...]
    strokes: tuple[Stroke, ...]
    head_shakes: tuple[tuple[float, float], ...]

    @property
    def stem(self) -> str:
        return demo_stem(self.speaker, self.take)

    @property
    def transcript(self) -> Transcript:
        """The words as a timed transcript (what the TextGrid holds)."""
        words = tuple(Word(w.start, w.end, w.text) for w in self.words)
        return Transcript(words, timed=True, format="textgrid-long")

    @property
    def accented_onsets(self) -> np.ndarray:
        """Stressed-syllable onsets of the accented words (where the beats fall), seconds."""
        return np.array([w.stress_onset for w in self.words if w.accented], dtype=np.float64)

    @property
    def num_frames(self) -> int:
        return round(self.seconds * FPS)

    @property
    def num_samples(self) -> int:
        return round(self.seconds * SAMPLE_RATE)


def _take_rng(speaker: DemoSpeaker, take: int, seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, speaker.id, take, stream]))


def _phrase_words(rng: np.random.Generator, forced: str | None) -> list[str]:
    """One phrase from a random template; ``forced`` (a semantic word) must appear in it."""
    templates = [
        t
        for t in PHRASE_TEMPLATES
        if forced is None
        or forced in t.split()
        or any(forced in _SLOTS[s] for s in re.findall(r"\{(\w+)\}", t))
    ]
    template = templates[rng.integers(len(templates))]
    out: list[str] = []
    placed = forced is None or forced in template.split()
    for token in template.split():
        if token.startswith("{"):
            choices = _SLOTS[token[1:-1]]
            if not placed and forced in choices:
                out.append(forced)
                placed = True
            else:
                out.append(choices[rng.integers(len(choices))])
        else:
            out.append(token)
    return out


def _vec3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


_MIN_SECONDS = 3.0
_MAX_SECONDS = 600.0  # a take is held in memory whole while it is made (BEAT's longest: 10 min)


def _check_length_and_seed(seconds: float, seed: int) -> None:
    """Refuse a take length or seed that cannot make a take, before anything is computed."""
    if not _MIN_SECONDS <= seconds <= _MAX_SECONDS:  # NaN fails too
        raise CorpusError(
            f"a demo take lasts {_MIN_SECONDS:g} to {_MAX_SECONDS:g} s, not {seconds}",
            hint=f"give --seconds between {_MIN_SECONDS:g} and {_MAX_SECONDS:g}",
        )
    check_seed(seed)


_BEAT_DIRECTION = np.array([0.05, -1.0, 0.25])  # right hand; down and a little forward
_STROKE_GAP = 0.3
#: Chance that a content word carries a pitch accent (semantic words always do). Only accented
#: words get beats, so the transcript alone cannot tell where the beats fall: the audio can.
ACCENT_RATE = 0.5
_ACCENT_GAIN = 1.4  # +3 dB on an accented word's stressed syllable


def plan_take(
    speaker: int | str | DemoSpeaker, take: int, *, seconds: float = 60.0, seed: int = 0
) -> TakePlan:
    """The planted ground truth of one demo take (words, phrases, strokes), from its seed.

    Parameters
    ----------
    speaker : int, str or DemoSpeaker
        BEAT id, name or the speaker itself.
    take : int
        Take number.
    seconds : float
        Length of the take (at least 3 s).
    seed : int
        Corpus seed (non-negative).

    Returns
    -------
    TakePlan
    """
    spk = demo_speaker(speaker)
    _check_length_and_seed(seconds, seed)
    rng = _take_rng(spk, take, int(seed), _PLAN)

    # Semantic words come in a shuffled cycle every other phrase or so, so that each take
    # of reasonable length shows most of them; the other phrases are free draws.
    semantic_cycle: list[str] = []
    words: list[PlannedWord] = []
    phrases: list[tuple[float, float]] = []
    # The lead-in is long enough for the hands to start at rest (frame 0 is a rest pose).
    t = round(float(rng.uniform(1.2, 1.8)), 3)
    end_limit = seconds - 0.25
    misses = 0
    while True:
        forced = None
        if rng.random() < 0.6:
            if not semantic_cycle:
                semantic_cycle = list(rng.permutation(list(SEMANTIC_GESTURES)))
            forced = str(semantic_cycle.pop())
        texts = _phrase_words(rng, forced)
        durs = [word_duration(w, tempo=spk.tempo) for w in texts]
        total = sum(durs)
        if t + total > end_limit:
            # A shorter phrase may still fit at the very end; otherwise the take is done.
            misses += 1
            if t + 1.2 < end_limit and misses < 8:
                continue
            break
        index = len(phrases)
        start = t
        for text, dur in zip(texts, durs, strict=True):
            ws = _word_sound(text)
            scale = dur / ws.duration
            end = round(t + dur, 3)
            accented = text not in FUNCTION_WORDS and (
                text in SEMANTIC_GESTURES or bool(rng.random() < ACCENT_RATE)
            )
            words.append(
                PlannedWord(
                    text,
                    t,
                    end,
                    t + ws.stress_start * scale,
                    t + ws.stress_end * scale,
                    index,
                    accented,
                )
            )
            t = end
        phrases.append((start, t))
        t = round(t + float(rng.uniform(0.3, 1.2)), 3)

    two_handed = tuple(bool(rng.random() < spk.two_handed) for _ in phrases)
    holds = tuple(_vec3(rng.normal(0.0, 0.04, 3)) for _ in phrases)

    strokes: list[Stroke] = []
    shakes: list[tuple[float, float]] = []
    last = -np.inf
    for i, w in enumerate(words):
        if not w.accented:
            continue
        jitter = float(np.clip(rng.normal(0.0, 0.015), -0.04, 0.04))
        amp = float(spk.amplitude * rng.uniform(0.75, 1.25))
        if w.text in SEMANTIC_GESTURES and w.text != "no":
            hands = "both" if w.text in ("big", "small") else "dominant"
            jit = _vec3(rng.normal(0.0, 0.03, 3))
            strokes.append(
                Stroke(w.stress_onset + jitter, w.stress_onset, i, w.text, hands, amp, jit)
            )
            last = w.stress_onset + jitter
            continue
        if w.text == "no":
            shakes.append((w.stress_onset, w.end))
        direction = _BEAT_DIRECTION + rng.normal(0.0, 0.12, 3)
        direction /= np.linalg.norm(direction)
        time = w.stress_onset + jitter
        if time - last < _STROKE_GAP:
            continue
        hands = "both" if two_handed[w.phrase] else "dominant"
        strokes.append(Stroke(time, w.stress_onset, i, "beat", hands, 0.18 * amp, _vec3(direction)))
        last = time
    return TakePlan(
        spk,
        take,
        float(seconds),
        int(seed),
        tuple(words),
        tuple(phrases),
        two_handed,
        holds,
        tuple(strokes),
        tuple(shakes),
    )


# ----------------------------------------------------------------------------------------------
# speech synthesis


def _segment_table(plan: TakePlan) -> dict[str, np.ndarray]:
    """All segments of the take, silence included, as arrays over segments."""
    start, dur, av, asp, level, nasal = [], [], [], [], [], []
    noise, fa, fb = [], [], []
    vt = plan.speaker.vocal_tract
    cursor = 0.0

    def silence(until: float) -> None:
        nonlocal cursor
        if until > cursor + 1e-9:
            start.append(cursor)
            dur.append(until - cursor)
            av.append(0.0)
            asp.append(0.0)
            level.append(0.0)
            nasal.append(0.0)
            noise.append(-1)
            fa.append((np.nan,) * 3)
            fb.append((np.nan,) * 3)
            cursor = until

    for w in plan.words:
        silence(w.start)
        ws = _word_sound(w.text)
        scale = (w.end - w.start) / ws.duration
        t = w.start
        u = 0.0  # time within the word at tempo 1
        for s in ws.segs:
            gain = _ACCENT_GAIN if w.accented and ws.stress_start <= u < ws.stress_end else 1.0
            u += s.dur
            start.append(t)
            dur.append(s.dur * scale)
            av.append(s.av * gain)
            asp.append(s.asp * gain)
            level.append(s.level * gain)
            nasal.append(float(s.nasal))
            noise.append(_NOISE_TYPES.index(s.noise) if s.noise else -1)
            fa.append(tuple(f * vt for f in s.f_start) if s.f_start else (np.nan,) * 3)
            fb.append(tuple(f * vt for f in s.f_end) if s.f_end else (np.nan,) * 3)
            t += s.dur * scale
        cursor = t
    silence(plan.seconds + 1.0)
    return {
        "start": np.array(start),
        "dur": np.array(dur),
        "av": np.array(av),
        "asp": np.array(asp),
        "level": np.array(level),
        "nasal": np.array(nasal),
        "noise": np.array(noise),
        "fa": np.array(fa, dtype=np.float64).reshape(-1, 3),
        "fb": np.array(fb, dtype=np.float64).reshape(-1, 3),
    }


def _gate(start: np.ndarray, dur: np.ndarray, value: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Piecewise-constant levels per segment with short linear ramps (6 ms) between them."""
    r = np.minimum(0.006, 0.45 * dur)
    x = np.stack([start + r, start + dur - r], axis=1).ravel()
    y = np.repeat(value, 2)
    return np.interp(t, x, y, left=0.0, right=0.0)


_PULSE_TABLE = 4096


@cache
def _pulse_derivative() -> np.ndarray:
    """One period of the differentiated Rosenberg glottal pulse (derivative per unit phase)."""
    frac = np.arange(_PULSE_TABLE) / _PULSE_TABLE
    tp, tn = 0.40, 0.16  # opening and closing parts of the period
    rise = 0.5 * np.pi / tp * np.sin(np.pi * frac / tp)
    fall = -0.5 * np.pi / tn * np.sin(0.5 * np.pi * (frac - tp) / tn)
    return np.where(frac < tp, rise, np.where(frac < tp + tn, fall, 0.0))


def _glottal_source(f0: np.ndarray, rng: np.random.Generator, *, sr: int) -> np.ndarray:
    """Glottal excitation at ``f0`` Hz (per sample) with 1 % period jitter and 5 % shimmer.

    The pulse derivative models lip radiation; taking it per unit phase (not per second) keeps
    the level independent of pitch.
    """
    phase0 = np.cumsum(f0 / sr)
    n_cycles = int(phase0[-1]) + 2
    jitter = 1.0 + 0.01 * rng.standard_normal(n_cycles)
    phase = np.cumsum(f0 * jitter[phase0.astype(np.int64)] / sr)
    cycle = phase.astype(np.int64)
    table_index = ((phase - cycle) * _PULSE_TABLE).astype(np.int64)
    shimmer = 1.0 + 0.05 * rng.standard_normal(int(cycle[-1]) + 1)
    return _pulse_derivative()[table_index] * shimmer[cycle]


def _smooth_white(white: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-smoothed white noise along axis 0, scaled back to unit variance.

    The scale is the analytic one, 1 / std of a unit-variance white noise after a Gaussian of
    ``sigma`` samples, so a short take sways as much as a long one.
    """
    smooth = gaussian_filter1d(white, sigma, axis=0, mode="reflect")
    return smooth * math.sqrt(2.0 * math.sqrt(math.pi) * sigma)


_PITCH_STRESS = 0.06  # pitch rise on every stressed syllable (lexical stress)
_PITCH_ACCENT = 0.16  # ... and on an accented word's, instead


def _pitch_track(plan: TakePlan, rng: np.random.Generator, t: np.ndarray) -> np.ndarray:
    """f0 in Hz at times ``t``: declination per phrase, accents on stresses, slow drift."""
    step = 0.005
    grid = np.arange(0.0, plan.seconds + 2 * step, step)
    if plan.phrases:
        px = np.array([[a, b] for a, b in plan.phrases]).ravel()
        py = np.tile([1.06, 0.92], len(plan.phrases))
        decl = np.interp(grid, px, py)
    else:
        decl = np.ones_like(grid)
    accents = np.zeros_like(grid)
    for w in plan.words:
        ws = _word_sound(w.text)
        centre = w.start + ws.stress_vowel * (w.end - w.start) / ws.duration
        i = min(round(centre / step), grid.size - 1)
        accents[i] += _PITCH_ACCENT if w.accented else _PITCH_STRESS
    # Unit-peak Gaussian bumps of 60 ms around each stressed vowel.
    accents = gaussian_filter1d(accents, 0.06 / step, mode="constant") * (
        math.sqrt(2 * math.pi) * 0.06 / step
    )
    drift = 0.02 * _smooth_white(rng.standard_normal(grid.size), 0.3 / step)
    f0 = plan.speaker.pitch * decl * (1.0 + accents) * (1.0 + drift)
    return np.interp(t, grid, f0)


_N_FFT = 512
_HOP = 128  # a quarter of the window: periodic Hann windows then overlap-add to a constant
_GAIN = 0.008


@cache
def _hann() -> np.ndarray:
    return (0.5 - 0.5 * np.cos(2 * np.pi * np.arange(_N_FFT) / _N_FFT)).astype(np.float32)


def _stft(x: np.ndarray) -> np.ndarray:
    """Frames f cover samples [f·hop − n_fft/2, f·hop + n_fft/2); shape (frames, n_fft/2+1)."""
    n_frames = len(x) // _HOP + 1
    pad = np.zeros((n_frames + 3) * _HOP, dtype=np.float32)
    pad[_N_FFT // 2 : _N_FFT // 2 + len(x)] = x
    frames = np.lib.stride_tricks.sliding_window_view(pad, _N_FFT)[::_HOP][:n_frames]
    return np.fft.rfft(frames * _hann(), axis=1)


def _istft(spec: np.ndarray, n: int) -> np.ndarray:
    """Weighted overlap-add inverse of :func:`_stft` (Hann synthesis window)."""
    frames = np.fft.irfft(spec, n=_N_FFT, axis=1) * _hann()
    n_frames = frames.shape[0]
    blocks = np.zeros((n_frames + 3, _HOP), dtype=np.float32)
    for c in range(_N_FFT // _HOP):
        blocks[c : c + n_frames] += frames[:, c * _HOP : (c + 1) * _HOP]
    out = blocks.ravel()[_N_FFT // 2 : _N_FFT // 2 + n]
    return out / 1.5  # the sum of squared periodic Hann windows at 75 % overlap


@cache
def _noise_shapes(sr: int) -> np.ndarray:
    """Magnitude responses of the noise colours, shape (colours, n_fft/2+1)."""
    out = []
    for lo, hi in _NOISE_BANDS.values():
        sos = signal.butter(4, [lo, min(hi, 0.47 * sr)], btype="bandpass", fs=sr, output="sos")
        _, h = signal.sosfreqz(sos, worN=_N_FFT // 2 + 1, whole=False, fs=sr)
        mag = np.abs(h)
        out.append(mag / np.sqrt(np.mean(mag**2)))
    return np.array(out)


def _white(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.standard_normal(n, dtype=np.float32)


def synthesize_speech(plan: TakePlan, *, sr: int = SAMPLE_RATE) -> np.ndarray:
    """The speech waveform of a take.

    Parameters
    ----------
    plan : TakePlan
    sr : int
        Sample rate in Hz.

    Returns
    -------
    np.ndarray, shape (round(plan.seconds * sr),), float32
        Samples in [-1, 1].
    """
    rng = _take_rng(plan.speaker, plan.take, plan.seed, _AUDIO)
    n = round(plan.seconds * sr)
    t = np.arange(n) / sr
    seg = _segment_table(plan)
    starts, durs = seg["start"], seg["dur"]

    # Sources: glottal pulses and aspiration (both shaped by the formants) and frication noise
    # (shaped by its colour), gated at sample resolution so that bursts stay sharp.
    f0 = _pitch_track(plan, rng, t)
    pulses = _glottal_source(f0, rng, sr=sr)
    voiced = _gate(starts, durs, seg["av"], t) * pulses
    voiced += _gate(starts, durs, seg["asp"], t) * 0.5 * _white(rng, n)
    frication = _gate(starts, durs, seg["level"], t) * 6.0 * _white(rng, n)
    spec_v, spec_n = _stft(voiced), _stft(frication)
    tf = np.arange(spec_v.shape[0]) * _HOP / sr

    # Formant envelope per frame: a cascade of five resonances, three of them moving (float32:
    # this is the largest array of the synthesis).
    has_f = ~np.isnan(seg["fa"][:, 0])
    cx = np.stack([starts + 0.25 * durs, starts + 0.75 * durs], axis=1)[has_f].ravel()
    vt = plan.speaker.vocal_tract
    nasal = _gate(starts, durs, seg["nasal"], tf)
    f2 = (np.fft.rfftfreq(_N_FFT, 1.0 / sr) ** 2).astype(np.float32)[None, :]
    fixed = np.ones(f2.shape, dtype=np.float32)
    for fc, bandwidth in ((3400.0 * vt, 250.0), (4300.0 * vt, 300.0)):
        fixed *= (fc**4 / ((fc**2 - f2) ** 2 + bandwidth**2 * f2)).astype(np.float32)
    power = np.broadcast_to(fixed, spec_v.shape)
    for k, bandwidth in enumerate((80.0 + 40.0 * nasal, 100.0 + 300.0 * nasal, 150 + 450 * nasal)):
        if has_f.any():
            pairs = np.stack([seg["fa"][has_f, k], seg["fb"][has_f, k]], axis=1).ravel()
            fc = np.interp(tf, cx, pairs)
        else:
            fc = np.full(tf.shape, _NEUTRAL[k] * vt)
        fc2 = (fc**2).astype(np.float32)[:, None]
        bw2 = (bandwidth**2).astype(np.float32)[:, None]
        den = fc2 - f2
        den *= den
        den += bw2 * f2
        power = power * (fc2 * fc2) / den
    spec = spec_v * np.sqrt(power)

    # Frication colour per frame: the level-weighted mix of the colours present.
    weights = np.stack(
        [
            _gate(starts, durs, np.where(seg["noise"] == k, seg["level"], 0.0), tf)
            for k in range(len(_NOISE_TYPES))
        ],
        axis=1,
    )
    total = weights.sum(axis=1, keepdims=True)
    shape = (weights / np.maximum(total, 1e-9)) @ _noise_shapes(sr)
    spec += spec_n * shape

    out = _istft(spec, n) * _GAIN + 3e-4 * _white(rng, n)  # faint room noise
    return np.clip(out, -1.0, 1.0).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# motion synthesis

# Wrist targets relative to the shoulder joint, in arm lengths (upper arm + forearm), world axes
# (x to the character's left, y up, z forward), written for the right arm; x is mirrored for
# the left arm.
_REST = np.array([-0.08, -0.965, 0.05])  # arm hanging beside the hips
_HOLD = np.array([-0.02, -0.50, 0.55])  # gesture space in front of the belly
_SEMANTIC_TARGETS = {
    "big": np.array([-0.75, -0.28, 0.45]),
    "small": np.array([0.28, -0.42, 0.55]),
    "me": np.array([0.30, -0.16, 0.24]),
    "you": np.array([0.08, -0.05, 0.95]),
    "up": np.array([-0.20, 0.70, 0.25]),
}
_PREPARATION = 1.0  # seconds for the hands to rise into gesture space (or return to rest)
_REST_GAP = 0.6  # pauses at least this long (s) let the hands return to rest
_STROKE_RISE = 0.035  # s, spread of the stroke's descent (its speed peak is ~1/(2.5 of it))
_STROKE_RECOVERY = (0.3, 0.13)  # s, delay and spread of the slower return
_POLE = np.array([-0.45, -0.55, -0.7])  # elbows point back, down and out

# Relaxed finger pose (degrees, XYZ) for the right hand; the left hand mirrors it (X, -Y, -Z).
_FINGERS_RIGHT = {
    "RightHand": (0.0, 0.0, 8.0),
    "RightHandMiddle1": (2.0, -4.0, 20.0),
    "RightHandMiddle2": (0.0, 0.0, 24.0),
    "RightHandMiddle3": (0.0, 0.0, 14.0),
    "RightHandRing": (-5.0, -1.5, -1.0),
    "RightHandRing1": (1.0, -6.0, 24.0),
    "RightHandRing2": (-1.0, 0.0, 26.0),
    "RightHandRing3": (0.0, 0.0, 14.0),
    "RightHandPinky": (-5.0, -2.0, -1.0),
    "RightHandPinky1": (-2.0, -6.0, 26.0),
    "RightHandPinky2": (-3.0, 0.0, 28.0),
    "RightHandPinky3": (-3.0, 0.0, 18.0),
    "RightHandIndex": (-3.0, 5.0, 1.0),
    "RightHandIndex1": (8.0, -16.0, 14.0),
    "RightHandIndex2": (1.0, 0.0, 18.0),
    "RightHandIndex3": (1.0, 0.0, 12.0),
    "RightHandThumb1": (45.0, 4.0, 2.0),
    "RightHandThumb2": (0.0, -4.0, 4.0),
    "RightHandThumb3": (3.0, -5.0, 9.0),
}


def _mirror(side: str, v: np.ndarray) -> np.ndarray:
    """A right-arm vector for ``side`` (mirror x for the left arm)."""
    return v if side == "right" else v * np.array([-1.0, 1.0, 1.0])


def _smooth_noise(
    rng: np.random.Generator, n: int, *, seconds: float, fps: int, channels: int = 1
) -> np.ndarray:
    """Unit-variance noise smoothed over about ``seconds``, shape (n, channels).

    Smoothed on a coarse grid (10 points per ``seconds``) and interpolated by a cubic spline,
    which is much cheaper than a long Gaussian kernel at the frame rate.
    """
    step = seconds / 10.0
    m = int(n / (fps * step)) + 42
    white = rng.standard_normal((m, channels))
    coarse = _smooth_white(white, 10.0)[20:-20]
    return CubicSpline(np.arange(coarse.shape[0]) * step, coarse, axis=0)(np.arange(n) / fps)


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vectors ``a`` (3,) to ``b`` (..., 3); (..., 3, 3)."""
    v = np.cross(a, b)
    c = b @ a
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2] = -v[..., 2], v[..., 1]
    k[..., 1, 0], k[..., 1, 2] = v[..., 2], -v[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -v[..., 1], v[..., 0]
    return np.eye(3) + k + (k @ k) / (1.0 + c)[..., None, None]


def _envelope(t: np.ndarray, blocks: Sequence[tuple[float, float]], ramp: float) -> np.ndarray:
    """1 inside each block, smooth (smoothstep) ramps of ``ramp`` seconds outside, 0 far off."""
    out = np.zeros_like(t)
    for a, b in blocks:
        x = np.clip(np.minimum(t - (a - ramp), (b + ramp) - t) / ramp, 0.0, 1.0)
        out = np.maximum(out, x * x * (3.0 - 2.0 * x))
    return out


def _blocks(spans: Sequence[tuple[float, float]], *, gap: float) -> list[tuple[float, float]]:
    """Merge spans whose gap is shorter than ``gap``."""
    merged: list[list[float]] = []
    for a, b in spans:
        if merged and a - merged[-1][1] < gap:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    return [(a, b) for a, b in merged]


def _two_bone_ik(
    shoulder: np.ndarray, target: np.ndarray, pole: np.ndarray, l1: float, l2: float
) -> tuple[np.ndarray, np.ndarray]:
    """Elbow and (reachable) wrist positions, both (T, 3), for wrist targets (T, 3)."""
    d = target - shoulder
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    u = d / np.maximum(dist, 1e-9)
    dist = np.clip(dist, abs(l1 - l2) + 0.05 * min(l1, l2), 0.995 * (l1 + l2))
    x = (l1**2 - l2**2 + dist**2) / (2.0 * dist)
    r = np.sqrt(np.maximum(l1**2 - x**2, 0.0))
    p = pole - (u @ pole)[:, None] * u
    p /= np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)
    return shoulder + x * u + r * p, shoulder + dist * u


_SHOULDER_CHAIN = (
    "Hips",
    "Spine",
    "Spine1",
    "Spine2",
    "Spine3",
    "RightShoulder",
    "RightArm",
    "LeftShoulder",
    "LeftArm",
)


def demo_skeleton(speaker: int | str | DemoSpeaker) -> Skeleton:
    """The BEAT skeleton scaled to a demo speaker's body size."""
    return beat_skeleton(scale=demo_speaker(speaker).scale)


def synthesize_motion(plan: TakePlan) -> np.ndarray:
    """The BVH channel values of a take.

    Parameters
    ----------
    plan : TakePlan

    Returns
    -------
    np.ndarray, shape (plan.num_frames, 228), float64
        One row per frame at 120 fps, columns in the order of :func:`demo_skeleton`
        (Hips position in cm, then every joint's X, Y, Z rotation in degrees).
    """
    rng = _take_rng(plan.speaker, plan.take, plan.seed, _MOTION)
    skel = demo_skeleton(plan.speaker)
    names = skel.names
    idx = {n: i for i, n in enumerate(names)}
    n = plan.num_frames
    t = np.arange(n) / FPS
    spk = plan.speaker
    dominant = spk.hand
    other = "left" if dominant == "right" else "right"

    angles = np.zeros((n, len(names), 3))
    root = np.zeros((n, 3))

    # Body: a slight forward lean, slow sway, breathing; the head nods with the beats.
    sway_root = _smooth_noise(rng, n, seconds=1.5, fps=FPS, channels=2)
    root[:, 0], root[:, 2] = 0.5 * sway_root[:, 0], 0.3 * sway_root[:, 1]
    angles[:, idx["Hips"], 1] = 1.5 * _smooth_noise(rng, n, seconds=2.0, fps=FPS)[:, 0]
    breath = np.sin(2 * np.pi * 0.25 * t + rng.uniform(0, 2 * np.pi))
    beat_times = np.array([s.time for s in plan.strokes if s.kind == "beat"])
    nod = np.zeros(n)
    if beat_times.size:
        # Gaussian bumps just after each stroke (sum over strokes near each frame).
        d = t[None, :] - (beat_times[:, None] + 0.05)
        nod = np.exp(-0.5 * (d / 0.08) ** 2).sum(axis=0)
    spine = _smooth_noise(rng, n, seconds=1.2, fps=FPS, channels=9).reshape(n, 3, 3)
    for k, (name, lean, sway) in enumerate(
        (("Spine", 3.0, 1.0), ("Spine1", 2.0, 0.6), ("Spine2", 1.0, 0.4))
    ):
        angles[:, idx[name]] = sway * spine[:, k] * (1.0, 1.0, 0.5)
        angles[:, idx[name], 0] += lean + 0.4 * nod
    angles[:, idx["Spine3"], 0] = 0.6 * breath
    head = _smooth_noise(rng, n, seconds=0.8, fps=FPS, channels=9).reshape(n, 3, 3)
    for k, (name, amp) in enumerate((("Neck", 2.0), ("Neck1", 1.5), ("Head", 1.5))):
        angles[:, idx[name]] = amp * head[:, k]
    angles[:, idx["Head"], 0] += 4.0 * nod - 2.0
    for onset, end in plan.head_shakes:
        env = ndtr((t - onset) / 0.05) * (1.0 - ndtr((t - (end + 0.15)) / 0.08))
        angles[:, idx["Neck1"], 1] += 14.0 * np.sin(2 * np.pi * 3.2 * (t - onset)) * env
    angles[:, idx["RightShoulder"], 2] = 4.0
    angles[:, idx["LeftShoulder"], 2] = -4.0

    # Fingers: a constant relaxed pose, mirrored for the left hand.
    for name, (x, y, z) in _FINGERS_RIGHT.items():
        angles[:, idx[name]] = (x, y, z)
        angles[:, idx["Left" + name[5:]]] = (x, -y, -z)

    # Hips, spine and shoulders are final now: place the shoulder joints (forward kinematics
    # of that chain alone; the arms hang from it).
    chain = [idx[c] for c in _SHOULDER_CHAIN]
    chain_parents = np.array([chain.index(p) if p >= 0 else -1 for p in skel.parents[chain]])
    local = euler_to_matrix(angles[:, chain], "XYZ")
    glob_chain = forward_kinematics_rotations(parents=chain_parents, rotations=local)
    pos_chain = forward_kinematics(
        parents=chain_parents, offsets=skel.offsets[chain], rotations=local, root_positions=root
    )
    glob = {name: glob_chain[:, k] for k, name in enumerate(_SHOULDER_CHAIN)}
    pos = {name: pos_chain[:, k] for k, name in enumerate(_SHOULDER_CHAIN)}

    # Gesture space: the hands rise before a phrase and rest in long pauses.
    spans = [(a - 0.15, b + 0.2) for a, b in plan.phrases]
    env = {
        dominant: _envelope(t, _blocks(spans, gap=_REST_GAP), _PREPARATION),
        other: _envelope(
            t,
            _blocks(
                [s for s, two in zip(spans, plan.two_handed, strict=True) if two], gap=_REST_GAP
            ),
            _PREPARATION,
        ),
    }
    hold = np.zeros((n, 3))
    if plan.phrases:
        centres = np.array([(a + b) / 2 for a, b in plan.phrases])
        jit = np.array(plan.holds)
        for k in range(3):
            hold[:, k] = np.interp(t, centres, jit[:, k])

    for side in ("right", "left"):
        prefix = side.capitalize()
        sh, arm, fore, hand = (prefix + s for s in ("Shoulder", "Arm", "ForeArm", "Hand"))
        l1 = float(np.linalg.norm(skel.offsets[idx[fore]]))
        l2 = float(np.linalg.norm(skel.offsets[idx[hand]]))
        length = l1 + l2
        g = env[side][:, None]
        base = _REST + g * (_HOLD - _REST + hold)
        target = _mirror(side, base)
        target = target + 0.012 * _smooth_noise(rng, n, seconds=0.7, fps=FPS, channels=3)
        amp_side = 1.0 if side == dominant else 0.7
        for s in plan.strokes:
            if s.kind != "beat" or (side != dominant and s.hands != "both"):
                continue
            lo, hi = np.searchsorted(t, [s.time - 0.6, s.time + 1.0])
            tt = t[lo:hi] - s.time
            # Fast descent (speed peak at the stroke time), slower recovery.
            delay, spread = _STROKE_RECOVERY
            shape = ndtr(tt / _STROKE_RISE) - ndtr((tt - delay) / spread)
            target[lo:hi] += (
                amp_side * s.amplitude * shape[:, None] * _mirror(side, np.array(s.direction))
            )
        for s in plan.strokes:
            if s.kind == "beat" or (side != dominant and s.hands != "both"):
                continue
            word = plan.words[s.word]
            w = ndtr((t - s.time) / 0.07) * (1.0 - ndtr((t - (word.end + 0.15)) / 0.15))
            goal = _mirror(side, _SEMANTIC_TARGETS[s.kind] + s.amplitude * np.array(s.direction))
            target = (1.0 - w[:, None]) * target + w[:, None] * goal

        shoulder = pos[arm]
        elbow, wrist = _two_bone_ik(
            shoulder, shoulder + length * target, _mirror(side, _POLE), l1, l2
        )
        g_sh = glob[sh]
        rest_arm = skel.offsets[idx[fore]] / l1
        rest_fore = skel.offsets[idx[hand]] / l2
        d_arm = np.einsum("tji,tj->ti", g_sh, (elbow - shoulder) / l1)
        r_arm = _rotation_between(rest_arm, d_arm / np.linalg.norm(d_arm, axis=1, keepdims=True))
        g_arm = g_sh @ r_arm
        d_fore = np.einsum("tji,tj->ti", g_arm, (wrist - elbow) / l2)
        r_fore = _rotation_between(
            rest_fore, d_fore / np.linalg.norm(d_fore, axis=1, keepdims=True)
        )
        angles[:, idx[arm]] = matrix_to_euler(r_arm, "XYZ")
        angles[:, idx[fore]] = matrix_to_euler(r_fore, "XYZ")

    return np.concatenate([root, angles.reshape(n, -1)], axis=1)


# ----------------------------------------------------------------------------------------------
# files


def _write_wav(path: Path, y: np.ndarray, *, sr: int) -> None:
    pcm = np.round(np.clip(y, -1.0, 1.0) * 32767.0).astype(np.int16)
    with atomic_path(path) as tmp:
        sf.write(tmp, pcm, sr, format="WAV", subtype="PCM_16")


def write_demo_take(plan: TakePlan, folder: str | os.PathLike[str]) -> Path:
    """Write one take's ``.bvh``, ``.wav`` and ``.TextGrid`` into ``folder``; return the stem."""
    folder = Path(folder)
    stem = folder / plan.stem
    motion = BvhMotion(
        demo_skeleton(plan.speaker),
        float(FRAME_TIME_TEXT),
        synthesize_motion(plan).astype(np.float32),
        frame_time_text=FRAME_TIME_TEXT,
    )
    write_bvh(stem.with_suffix(".bvh"), motion)
    _write_wav(stem.with_suffix(".wav"), synthesize_speech(plan), sr=SAMPLE_RATE)
    write_textgrid(stem.with_suffix(".TextGrid"), plan.transcript, xmax=plan.seconds)
    return stem


def write_demo_corpus(
    root: str | os.PathLike[str],
    *,
    speakers: int = 2,
    takes: int = 10,
    seconds: float = 60.0,
    seed: int = 0,
    progress: Callable[[Path], None] | None = None,
) -> list[Path]:
    """Write the synthetic demo corpus in the BEAT v0.2 layout.

    Parameters
    ----------
    root : str or PathLike
        Corpus folder (created if missing); takes go to ``root/<speaker id>/``. Existing files of
        the same names are replaced (atomically, file by file).
    speakers : int
        How many of :data:`SPEAKERS` (1 to 10), in table order.
    takes : int
        Takes per speaker (1 to 110), numbered as :func:`demo_takes` says.
    seconds : float
        Length of every take (at least 3 s).
    seed : int
        Corpus seed; the same arguments give byte-identical files.
    progress : callable, optional
        Called with each take's stem after its three files are written.

    Returns
    -------
    list of Path
        The stems written (``root/<id>/<id>_<name>_0_<take>_<take>``, without extension), by
        speaker then take number.
    """
    if not 1 <= speakers <= len(SPEAKERS):
        raise CorpusError(
            f"cannot make {speakers} demo speakers", hint=f"give 1 to {len(SPEAKERS)}"
        )
    numbers = demo_takes(takes)
    _check_length_and_seed(seconds, seed)
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise CorpusError("exists and is not a folder", path=root, hint="choose another folder")
    # every file, before any is written: none may be a folder, a device, a FIFO or a socket
    check_outputs(
        root / str(spk.id) / f"{demo_stem(spk, take)}{ext}"
        for spk in SPEAKERS[:speakers]
        for take, _split in numbers
        for ext in (".bvh", ".wav", ".TextGrid")
    )
    stems: list[Path] = []
    for spk in SPEAKERS[:speakers]:
        folder = root / str(spk.id)
        check_writable(folder / demo_stem(spk, numbers[0][0]))
        for take, _split in numbers:
            stem = write_demo_take(plan_take(spk, take, seconds=seconds, seed=seed), folder)
            stems.append(stem)
            if progress is not None:
                progress(stem)
    return stems
