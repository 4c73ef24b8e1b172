"""The words of the demo corpus: vocabulary, pronunciations, stress, phrase templates, durations.

Every word has fixed phones (:mod:`.phones`) and one stressed syllable, so it always sounds the
same and its stressed-syllable onset (where gestures lock) can be recomputed from any transcript.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache

import numpy as np

from ..transcript import Transcript, Word
from .phones import CONSONANTS, Segment, is_vowel, vowel_segments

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


def phrase_words(rng: np.random.Generator, forced: str | None) -> list[str]:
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


@dataclass(frozen=True)
class WordSound:
    """A word's segments at tempo 1, and where its stressed syllable lies (seconds)."""

    segs: tuple[Segment, ...]
    duration: float
    stress_start: float
    stress_end: float
    stress_vowel: float  # centre of the stressed vowel


@cache
def word_sound(word: str) -> WordSound:
    """A vocabulary word's segments and stressed syllable at tempo 1 (computed once a word)."""
    pron = VOCABULARY[word]
    syllables = [s.strip() for s in pron.split(".")]
    polysyllabic = len(syllables) > 1
    function = word in FUNCTION_WORDS
    segs: list[Segment] = []
    t = 0.0
    stress = (0.0, 0.0, 0.0)
    for syl in syllables:
        stressed = syl.startswith("'")
        s0 = t
        vowel_centre = t
        for phone in syl.lstrip("'").split():
            vowel = is_vowel(phone)
            parts = vowel_segments(phone) if vowel else CONSONANTS[phone]
            if stressed:
                dur_k, amp_k = (1.4, 1.6) if vowel else (1.1, 1.3)
            elif polysyllabic:
                dur_k, amp_k = (0.8, 0.8) if vowel else (1.0, 0.9)
            else:
                dur_k, amp_k = 1.0, 1.0
            if function:
                dur_k, amp_k = dur_k * 0.85, amp_k * 0.8
            for p in parts:
                seg = Segment(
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
    return WordSound(tuple(segs), t, *stress)


def word_duration(word: str, *, tempo: float = 1.0) -> float:
    """Spoken duration of a vocabulary word in seconds, rounded to 1 ms."""
    return round(word_sound(word).duration / tempo, 3)


def stress_fraction(word: str) -> float:
    """Where a vocabulary word's stressed syllable starts, as a fraction of the word's duration.

    It does not depend on the speaker: tempo scales all of a word's phones alike.
    """
    ws = word_sound(word)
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
