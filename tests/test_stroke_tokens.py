"""The default audio tokenizer: a prosody classifier taught where the corpus's strokes fall."""

from __future__ import annotations

import numpy as np
import pytest

from qpg_cli.errors import CorpusError, DatabaseError
from qpg_cli.tokens import tokenizer_from_arrays
from qpg_cli.tokens.frames import FEATURE_NAMES
from qpg_cli.tokens.stroke import (
    CONTEXT_OFFSETS,
    StrokeAudioTokenizer,
    hand_speed_peaks,
    prosody_context,
    stroke_labels,
    words_speech,
)
from qpg_cli.tokens.windows import audio_windows

ENERGY, PITCH = FEATURE_NAMES.index("energy"), FEATURE_NAMES.index("pitch")


def synthetic_take(rng: np.random.Generator, seconds: float = 30.0):
    """Frame features of a made-up recording: speech in 1-s runs with 0.5-s pauses, and in the
    speech some 150-ms pitch-and-energy bumps (the "accents"), with the truth of each frame."""
    n = int(seconds * 100)
    f = rng.normal(0.0, 0.3, size=(n, len(FEATURE_NAMES)))
    speech = (np.arange(n) % 150) < 100
    accent = np.zeros(n, dtype=bool)
    f[:, ENERGY] = np.where(speech, -12.0, -60.0) + rng.normal(0, 1.0, n)
    f[:, PITCH] = np.cumsum(rng.normal(0, 0.05, n))
    for start in np.flatnonzero(np.arange(n) % 150 == 0):
        for k in rng.choice(6, size=2, replace=False):  # two of six syllable slots
            lo = start + 10 + 15 * k
            accent[lo : lo + 15] = True
    f[accent, PITCH] += 3.0
    f[accent, ENERGY] += 4.0
    return f.astype(np.float32), speech, accent


def test_stroke_labels_mark_speech_within_reach_of_a_peak():
    speech = np.zeros(100, dtype=bool)
    speech[20:60] = True
    labels = stroke_labels(100, speech=speech, peaks=np.array([0.30, 0.75]), reach=0.05)
    assert labels.tolist()[:20] == [0] * 20
    assert set(np.flatnonzero(labels == 2)) == set(range(25, 36))  # 0.25-0.35 s, in speech
    assert (labels[60:] == 0).all()  # a peak in a pause labels nothing
    assert (labels[20:25] == 1).all() and (labels[36:60] == 1).all()


def test_hand_speed_peaks_are_local_maxima_above_the_percentile():
    speed = np.array([0, 1, 0, 5, 0, 2, 0, 6, 6, 0], dtype=float)
    peaks = hand_speed_peaks(speed, fps=10.0, percentile=70.0)
    # maxima at 1, 3, 5 and the plateau 7-8 (first sample of it); only 3 and 7 clear the 70th
    assert peaks.tolist() == pytest.approx([0.35, 0.75])
    assert hand_speed_peaks(np.zeros(2), fps=10.0).size == 0


def test_prosody_context_stacks_frames_and_lifts_a_local_pitch_bump(rng):
    f, _, accent = synthetic_take(rng, seconds=6.0)
    ctx = prosody_context(f)
    assert ctx.shape == (len(f), 10 * len(CONTEXT_OFFSETS)) and ctx.dtype == np.float32
    centre = CONTEXT_OFFSETS.index(0) * 10
    over_percentile = ctx[:, centre + 8]  # pitch over its local 10th percentile
    assert over_percentile[accent].mean() > over_percentile[~accent].mean() + 2.0
    # offsets past the ends repeat the edge frame
    first = ctx[0, :10]
    np.testing.assert_array_equal(ctx[0, 10:20], first)
    assert prosody_context(np.zeros((0, len(FEATURE_NAMES)))).shape == (0, ctx.shape[1])
    with pytest.raises(ValueError, match="shape"):
        prosody_context(np.zeros((5, 3)))


@pytest.fixture(scope="module")
def fitted() -> StrokeAudioTokenizer:
    rng = np.random.default_rng(5)
    takes = []
    for _ in range(4):
        f, speech, accent = synthetic_take(rng)
        takes.append((f, np.where(accent, 2, speech.astype(int))))
    return StrokeAudioTokenizer.fit(takes, epochs=6, seed=0)


def test_tokens_single_out_what_strokes_followed_on_new_audio(fitted, rng):
    f, speech, accent = synthetic_take(rng)
    tokens = fitted.tokenize_features(f)
    assert tokens.shape == (len(f), 2) and tokens.dtype == np.int32
    assert (tokens[:, 0] == speech).mean() > 0.97  # group 0: speech or pause
    assert (tokens[~speech, 1] == 0).all()  # no stroke level in pauses
    top = tokens[:, 1] == fitted.entries - 1
    assert top[accent].mean() > 0.8 and top[speech & ~accent].mean() < 0.1
    windows = audio_windows(tokens, n_codes=10, entries=fitted.entries)
    assert windows.max() <= fitted.entries**2  # real symbols and the padding symbol only


def test_fit_is_deterministic_and_round_trips_through_plain_arrays(fitted, rng):
    rng5 = np.random.default_rng(5)
    takes = []
    for _ in range(4):
        f, speech, accent = synthetic_take(rng5)
        takes.append((f, np.where(accent, 2, speech.astype(int))))
    again = StrokeAudioTokenizer.fit(takes, epochs=6, seed=0)
    arrays = fitted.to_arrays()
    for name, arr in again.to_arrays().items():
        np.testing.assert_array_equal(arr, arrays[name], err_msg=name)
    assert all(isinstance(a, np.ndarray) and a.dtype != object for a in arrays.values())
    rebuilt = tokenizer_from_arrays(fitted.name, arrays)
    f, _, _ = synthetic_take(rng, seconds=5.0)
    np.testing.assert_array_equal(rebuilt.tokenize_features(f), fitted.tokenize_features(f))


def test_damaged_tables_are_refused_as_a_database_problem(fitted):
    arrays = fitted.to_arrays()
    del arrays["out_bias"]
    with pytest.raises(DatabaseError, match="out_bias"):
        StrokeAudioTokenizer.from_arrays(arrays)
    arrays = fitted.to_arrays()
    arrays["context_offsets"] = np.arange(3)
    with pytest.raises(DatabaseError, match="not readable"):
        StrokeAudioTokenizer.from_arrays(arrays)
    arrays = fitted.to_arrays()
    arrays["hidden_weight"] = arrays["hidden_weight"][:, :5]
    with pytest.raises(DatabaseError, match="inconsistent"):
        StrokeAudioTokenizer.from_arrays(arrays)


def test_audio_without_pauses_is_refused_with_the_way_out(rng):
    f, _, _ = synthetic_take(rng, seconds=3.0)
    with pytest.raises(CorpusError, match="kmeans"):
        StrokeAudioTokenizer.fit([(f, np.ones(len(f), dtype=int))], epochs=1)


def test_words_speech_covers_each_word_span():
    class W:
        def __init__(self, start: float, end: float) -> None:
            self.start, self.end = start, end

    inside = words_speech([W(0.1, 0.2), W(0.5, 0.55)], 100)
    assert np.flatnonzero(inside).tolist() == [*range(10, 20), *range(50, 55)]
