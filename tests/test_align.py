"""Aligning plain-text transcripts to speech: pocketsphinx and the syllable-spread fallback."""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import sys

import numpy as np
import pytest

from qpg_cli import align
from qpg_cli.align import (
    align_transcript,
    letter_to_sound,
    number_words,
    speech_segments,
    syllable_count,
)
from qpg_cli.audio import load_audio
from qpg_cli.transcript import Transcript, Word, plain_words, read_transcript

SR = 16000
HAVE_POCKETSPHINX = importlib.util.find_spec("pocketsphinx") is not None
# the phone set of pocketsphinx's en-us acoustic model
PHONES = (
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW V"
)
ARPABET = set(PHONES.split()) | {"W", "Y", "Z", "ZH"}


def plain(text: str) -> Transcript:
    return Transcript(
        tuple(Word(math.nan, math.nan, w) for w in plain_words(text)), timed=False, format="plain"
    )


def bursts(spans: list[tuple[float, float]], seconds: float, rng) -> np.ndarray:
    """Voiced-like bursts (harmonics of 120 Hz, 4-Hz syllable modulation) over faint noise."""
    t = np.arange(int(seconds * SR)) / SR
    y = 1e-4 * rng.standard_normal(t.size)
    for start, end in spans:
        m = (t >= start) & (t < end)
        tone = sum(np.sin(2 * np.pi * 120 * k * t[m]) / k for k in range(1, 6))
        y[m] += 0.3 * tone * (0.6 + 0.4 * np.sin(2 * np.pi * 4 * (t[m] - start)))
    return y.astype(np.float32)


@pytest.fixture
def no_pocketsphinx(monkeypatch):
    """Make ``import pocketsphinx`` fail, as on an install without the 'align' extra."""
    monkeypatch.setitem(sys.modules, "pocketsphinx", None)


def test_timed_transcripts_are_returned_unchanged():
    timed = Transcript((Word(0.1, 0.3, "hi"),), timed=True, format="tsv")
    out, method = align_transcript(timed, np.zeros(SR, np.float32))
    assert out is timed and method == "timed"
    empty, _ = align_transcript(plain(""), np.zeros(SR, np.float32))
    assert empty.timed and empty.words == ()


def test_speech_segments_follow_the_energy(rng):
    truth = [(0.5, 1.7), (2.4, 3.0), (3.6, 5.1)]
    segs = speech_segments(bursts(truth, 6.0, rng))
    assert segs.shape == (3, 2)
    np.testing.assert_allclose(segs, truth, atol=0.03)
    assert speech_segments(np.zeros(SR, np.float32)).shape == (0, 2)


def test_fallback_spreads_words_inside_speech_in_order(rng, no_pocketsphinx, caplog):
    truth = [(0.5, 1.7), (2.4, 3.0), (3.6, 5.1)]
    wav = bursts(truth, 6.0, rng)
    text = "hello everybody and welcome to the conversation about gestures today"
    with caplog.at_level(logging.WARNING, logger="qpg_cli.align"):
        out, method = align_transcript(plain(text), wav)
    assert method == "syllable-spread"
    assert "pocketsphinx is not available" in caplog.text  # the log says why
    assert out.timed and [w.text for w in out.words] == plain_words(text)
    starts = np.array([w.start for w in out.words])
    ends = np.array([w.end for w in out.words])
    assert np.all(ends > starts) and np.all(starts[1:] >= ends[:-1] - 1e-9)  # monotone, no overlap
    segs = speech_segments(wav)
    for s, e in zip(starts, ends, strict=True):
        assert any(a - 1e-9 <= s and e <= b + 1e-9 for a, b in segs), (s, e)
    # every segment is used, and within a segment the length per syllable is the same
    owner = np.searchsorted(segs[:, 0], starts, side="right")
    assert set(owner.tolist()) == {1, 2, 3}
    per_syllable = (ends - starts) / [syllable_count(w.text) for w in out.words]
    for k in (1, 2, 3):
        np.testing.assert_allclose(per_syllable[owner == k], per_syllable[owner == k][0])


def test_fallback_on_silence_spreads_over_the_recording(no_pocketsphinx):
    out, method = align_transcript(plain("one two three"), np.zeros(3 * SR, np.float32))
    assert method == "syllable-spread"
    assert [round(w.start, 6) for w in out.words] == [0.0, 1.0, 2.0]
    assert out.words[-1].end == pytest.approx(3.0)


def test_syllables_numbers_and_letter_to_sound():
    assert [syllable_count(w) for w in ("cat", "make", "table", "banana", "2023")] == [
        1,
        1,
        2,
        3,
        5,
    ]
    assert number_words(2023, year=True) == ["twenty", "twenty", "three"]
    assert number_words(1905, year=True) == ["nineteen", "oh", "five"]
    assert number_words(2005, year=True) == ["two", "thousand", "five"]
    assert number_words(2023) == ["two", "thousand", "twenty", "three"]
    assert number_words(1_000_115) == ["one", "million", "one", "hundred", "fifteen"]
    assert letter_to_sound("knight") == "N AY T"
    assert letter_to_sound("sheep") == "SH IY P"
    for word in ("blorfing", "qpgesture", "xylophone", "genea", "y'all"):
        phones = letter_to_sound(word).split()
        assert phones and set(phones) <= ARPABET, (word, phones)


def gentle_reference(samples) -> list[tuple[str, float]]:
    """Word starts from gentle, for words it aligned with real phones (not its 'oov' guesses).

    ``dsgplus_tts_align_process.tsv`` holds the same times, but from "TTS" on (a word gentle
    did not find) its labels are shifted by one word, so the JSON is the reference used here.
    """
    data = json.loads((samples / "other" / "dsgplus_tts_align.gentle.json").read_text())
    return [
        (plain_words(w["word"])[0], w["start"])
        for w in data["words"]
        if w["case"] == "success" and not any(p["phone"].startswith("oov") for p in w["phones"])
    ]


def start_errors(words, reference: list[tuple[str, float]]) -> np.ndarray:
    """|start - reference start| for each reference word, matched in order by its text."""
    errors, j = [], 0
    for text, start in reference:
        while words[j].text != text:
            j += 1
        errors.append(abs(words[j].start - start))
        j += 1
    return np.array(errors)


@pytest.mark.skipif(not HAVE_POCKETSPHINX, reason="pocketsphinx is not installed (extra 'align')")
def test_pocketsphinx_aligns_synthetic_speech_within_tens_of_ms(samples):
    import soundfile as sf

    wav24, sr = sf.read(samples / "other" / "dsgplus_tts_24k.wav", dtype="float32")
    assert sr == 24000  # align_transcript resamples to 16 kHz itself
    transcript = read_transcript(samples / "other" / "dsgplus_tts.txt")
    out, method = align_transcript(transcript, wav24, sr=sr)
    # out-of-dictionary words (tts, diffusestylegesture, genea, 2023) did not force a fallback
    assert method == "pocketsphinx"
    assert [w.text for w in out.words] == [w.text for w in transcript.words]
    starts = np.array([w.start for w in out.words])
    ends = np.array([w.end for w in out.words])
    assert np.all(ends >= starts) and np.all(starts[1:] >= ends[:-1] - 1e-9)
    assert ends[-1] <= len(wav24) / sr
    errors = start_errors(out.words, gentle_reference(samples))
    print(
        f"pocketsphinx word-start error vs gentle: median {np.median(errors) * 1000:.0f} ms, "
        f"90th percentile {np.percentile(errors, 90) * 1000:.0f} ms over {errors.size} words"
    )
    assert errors.size >= 15
    assert np.median(errors) < 0.05 and np.percentile(errors, 90) < 0.1
    # the fallback on the same file is far coarser, which is why pocketsphinx comes first
    spread = align.syllable_spread(
        [w.text for w in transcript.words], load_audio(samples / "other" / "dsgplus_tts_24k.wav")
    )
    spread_words = [Word(a, b, w.text) for (a, b), w in zip(spread, transcript.words, strict=True)]
    assert np.median(start_errors(spread_words, gentle_reference(samples))) > 2 * np.median(errors)


@pytest.mark.skipif(not HAVE_POCKETSPHINX, reason="pocketsphinx is not installed (extra 'align')")
def test_pocketsphinx_handles_words_missing_from_its_dictionary(rng):
    from pocketsphinx import Decoder

    pron = align._Pronouncer(Decoder(samprate=SR, loglevel="FATAL"))
    assert pron.lookup("blorfing") is None
    assert pron.add("blorfing") and pron.lookup("blorfing")
    assert pron.guesses("tts")[0] == "T IY T IY EH S"  # no vowel letter: spelt out
    assert pron.guesses("diffusestylegesture")[0].startswith("D IH F Y UW S S T AY L")
    assert len(pron.guesses("2023")) == 2  # year and cardinal readings, both tried
    # a whole alignment with an invented word and an unpronounceable token still works
    wav = bursts([(0.3, 0.9), (1.2, 1.9)], 2.2, rng)
    words = (*plain("hello blorfing").words, Word(math.nan, math.nan, "世界"))
    out, _ = align_transcript(Transcript(words, timed=False, format="plain"), wav)
    assert out.timed and len(out.words) == 3
    assert all(0 <= w.start <= w.end <= 2.2 for w in out.words)
