"""The phones of the demo speech synthesizer: vowel formants, consonant segments, noise colours.

Each phone is a short list of :class:`Segment` (source levels and formant targets over a
duration) for an adult male voice at tempo 1; the speaker's vocal tract and tempo scale them.
"""

from __future__ import annotations

from dataclasses import dataclass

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
NOISE_BANDS: dict[str, tuple[float, float]] = {
    "s": (4000, 7600),
    "sh": (2000, 5000),
    "f": (1200, 7000),
    "th": (1500, 7600),
    "lab": (300, 2500),
    "alv": (3000, 6500),
    "vel": (1500, 3500),
}
NOISE_TYPES = tuple(NOISE_BANDS)

_LOCI = {
    "lab": (300, 900, 2200),
    "alv": (300, 1700, 2700),
    "vel": (300, 1900, 2300),
    "pal": (300, 2000, 2600),
}


@dataclass(frozen=True)
class Segment:
    """One piece of a phone: constant source levels over ``dur`` seconds."""

    dur: float
    av: float = 0.0  # voicing level
    asp: float = 0.0  # aspiration (noise through the formants)
    noise: str | None = None  # frication / burst colour
    level: float = 0.0  # its level
    f_start: tuple[float, float, float] | None = None
    f_end: tuple[float, float, float] | None = None
    nasal: bool = False


def _stop(place: str, voiced: bool, burst: str) -> list[Segment]:
    locus = _LOCI[place]
    if voiced:
        return [
            Segment(0.05, av=0.08, f_start=locus, f_end=locus),
            Segment(0.010, av=0.25, noise=burst, level=0.25, f_start=locus, f_end=locus),
        ]
    return [
        Segment(0.06, f_start=locus, f_end=locus),
        Segment(0.012, noise=burst, level=0.5, f_start=locus, f_end=locus),
        Segment(0.035, asp=0.35),
    ]


def _fricative(colour: str, level: float, dur: float, voiced: bool, place: str) -> list[Segment]:
    locus = _LOCI[place]
    av = 0.3 if voiced else 0.0
    lev = level * (0.6 if voiced else 1.0)
    return [Segment(dur, av=av, noise=colour, level=lev, f_start=locus, f_end=locus)]


def _voiced(
    dur: float, av: float, formants: tuple[float, ...], nasal: bool = False
) -> list[Segment]:
    f = (float(formants[0]), float(formants[1]), float(formants[2]))
    return [Segment(dur, av=av, f_start=f, f_end=f, nasal=nasal)]


CONSONANTS: dict[str, list[Segment]] = {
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
    "h": [Segment(0.06, asp=0.5)],
    "m": _voiced(0.07, 0.4, (250, 1000, 2200), nasal=True),
    "n": _voiced(0.06, 0.4, (250, 1700, 2600), nasal=True),
    "ng": _voiced(0.07, 0.4, (250, 2000, 2400), nasal=True),
    "l": _voiced(0.06, 0.6, (360, 1300, 2700)),
    "r": _voiced(0.06, 0.6, (420, 1300, 1600)),
    "w": _voiced(0.05, 0.6, (300, 700, 2200)),
    "y": _voiced(0.05, 0.6, (280, 2200, 3000)),
}


def vowel_segments(phone: str) -> list[Segment]:
    """The segment of a vowel, or of a diphthong (gliding between its two vowels)."""
    if phone in _DIPHTHONGS:
        a, b = _DIPHTHONGS[phone]
        return [Segment(_DIPHTHONG_DURATION, av=1.0, f_start=_VOWELS[a][1], f_end=_VOWELS[b][1])]
    dur, f = _VOWELS[phone]
    return [Segment(dur, av=1.0, f_start=f, f_end=f)]


def is_vowel(phone: str) -> bool:
    """Whether a phone is a vowel or a diphthong."""
    return phone in _VOWELS or phone in _DIPHTHONGS
