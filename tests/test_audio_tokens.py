"""Audio tokenizer, per-code token windows and their string form for rapidfuzz."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from rapidfuzz.distance import Levenshtein
from rapidfuzz.process import cdist
from scipy.signal import lfilter

from qpg_cli.errors import CorpusError, DatabaseError
from qpg_cli.tokens import AudioTokenizer, tokenizer_from_arrays
from qpg_cli.tokens.frames import frame_features, reservoir_add
from qpg_cli.tokens.kmeans import KMeansAudioTokenizer
from qpg_cli.tokens.windows import (
    PAD_SYMBOL,
    audio_windows,
    code_token,
    pad_symbol,
    window_offsets,
    windows_to_strings,
)

SR = 16000
ENTRIES = 16  # small codebooks: a few seconds of synthetic audio fill them

# Synthetic "words": three segments each, vowels (pulse train through three formant resonators)
# or fricatives (resonant noise), ~0.3 s per segment, surrounded by ~0.6 s of near-silence.
WORDS = {
    "A": [("v", (700, 1200, 2600)), ("f", (4500,)), ("v", (300, 2300, 3000))],
    "B": [("v", (300, 800, 2400)), ("v", (500, 1700, 2500)), ("f", (2500,))],
    "C": [("f", (6000,)), ("v", (600, 1000, 2400)), ("v", (400, 2000, 2800))],
}


def _resonator(x: np.ndarray, freq: float, bandwidth: float) -> np.ndarray:
    r = np.exp(-np.pi * bandwidth / SR)
    theta = 2 * np.pi * freq / SR
    return lfilter([1 - r], [1, -2 * r * np.cos(theta), r * r], x)


def _segment(kind: str, seconds: float, f0: float, formants, rng) -> np.ndarray:
    n = int(seconds * SR)
    if kind == "v":
        t = np.arange(n) / SR
        phase = np.cumsum(f0 * (1 + 0.05 * np.sin(2 * np.pi * 2 * t))) / SR
        pulses = (np.diff(np.floor(phase), prepend=0) > 0).astype(float)
        y = sum(_resonator(pulses, f, 80 + 0.05 * f) for f in formants)
    else:
        y = 0.3 * _resonator(rng.standard_normal(n), formants[0], 1500)
    ramp = np.minimum(1, np.minimum(np.arange(n), n - np.arange(n)) / (0.01 * SR))
    return y * ramp


def render_word(word: str, rng: np.random.Generator) -> np.ndarray:
    """One rendition: durations ±10 %, formants ±3 %, pitch and level vary between renditions."""
    parts = [np.zeros(int(SR * rng.uniform(0.55, 0.65)))]
    f0 = rng.uniform(110, 130)
    for kind, formants in WORDS[word]:
        jittered = tuple(f * rng.uniform(0.97, 1.03) for f in formants)
        parts.append(_segment(kind, 0.3 * rng.uniform(0.9, 1.1), f0, jittered, rng))
    parts.append(np.zeros(int(SR * rng.uniform(0.55, 0.65))))
    y = np.concatenate(parts)
    y = y / np.abs(y).max() * rng.uniform(0.3, 0.6) + 1e-3 * rng.standard_normal(len(y))
    return y.astype(np.float32)


@pytest.fixture(scope="module")
def corpus() -> list[tuple[str, np.ndarray]]:
    rng = np.random.default_rng(20230617)
    return [(w, render_word(w, rng)) for w in "ABC" for _ in range(4)]


@pytest.fixture(scope="module")
def tokenizer(corpus) -> KMeansAudioTokenizer:
    # a generator: fit must consume its input once, as it does over a corpus read take by take
    return KMeansAudioTokenizer.fit(
        (wav for _, wav in corpus), entries=ENTRIES, seed=0, max_frames=2000
    )


def test_tokens_have_shape_s_over_160_and_valid_values(tokenizer, rng):
    assert isinstance(tokenizer, AudioTokenizer)
    assert (tokenizer.rate, tokenizer.groups, tokenizer.entries) == (100, 2, ENTRIES)
    for n in (0, 159, 160, 1000, SR + 37):
        tokens = tokenizer.tokenize((0.1 * rng.standard_normal(n)).astype(np.float32))
        assert tokens.shape == (n // 160, 2)
        assert tokens.dtype == np.int32
        if n >= 160:
            assert tokens.min() >= 0 and tokens.max() < ENTRIES


def test_features_are_finite_on_silence_and_clipping():
    for wav in (np.zeros(SR, np.float32), np.sign(np.sin(np.arange(SR) / 5)).astype(np.float32)):
        feats = frame_features(wav)
        assert feats.shape == (100, 30)
        assert np.isfinite(feats).all()
    with pytest.raises(ValueError, match="16000"):
        frame_features(np.zeros(SR, np.float32), sr=22050)


def test_same_word_renditions_are_closer_than_different_words(corpus, tokenizer):
    # windows of the three codes around the middle of each isolated rendition
    strings, labels = [], []
    for word, wav in corpus:
        tokens = tokenizer.tokenize(wav)
        n_codes = len(wav) * 60 // SR // 8
        windows = audio_windows(tokens, n_codes=n_codes, entries=ENTRIES)
        mid = n_codes // 2
        strings.append(windows_to_strings(windows[mid - 1 : mid + 2]))
        labels.append(word)
    n = len(corpus)
    dist = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            dist[i, j] = (
                cdist(strings[i], strings[j], scorer=Levenshtein.distance).diagonal().mean()
            )
    same = np.equal.outer(labels, labels) & ~np.eye(n, dtype=bool)
    different = ~np.equal.outer(labels, labels)
    assert dist[same].mean() < dist[different].mean() - 1.5
    # every rendition is on average nearer to the other renditions of its word than to any other
    for i in range(n):
        for other in set(labels) - {labels[i]}:
            mask = np.array(labels) == other
            assert dist[i, same[i]].mean() < dist[i, mask].mean(), (i, other)


def test_round_trip_through_arrays_and_hdf5_gives_identical_tokens(tokenizer, corpus, tmp_path):
    wav = corpus[0][1]
    expected = tokenizer.tokenize(wav)
    arrays = tokenizer.to_arrays()
    assert all(isinstance(a, np.ndarray) and a.dtype.kind in "iuf" for a in arrays.values())
    again = KMeansAudioTokenizer.from_arrays(arrays)
    np.testing.assert_array_equal(again.tokenize(wav), expected)
    # as the database stores them: one HDF5 dataset per array, read back with [()]
    with h5py.File(tmp_path / "t.h5", "w") as h5:
        g = h5.create_group("tokenizer")
        g.attrs["name"] = tokenizer.name
        for key, arr in arrays.items():
            g.create_dataset(key, data=arr)
    with h5py.File(tmp_path / "t.h5", "r") as h5:
        g = h5["tokenizer"]
        loaded = tokenizer_from_arrays(str(g.attrs["name"]), {k: g[k][()] for k in g})
    np.testing.assert_array_equal(loaded.tokenize(wav), expected)


def test_from_arrays_reports_missing_or_foreign_tables(tokenizer):
    arrays = tokenizer.to_arrays()
    del arrays["centroids_1"]
    with pytest.raises(DatabaseError, match="centroids_1"):
        KMeansAudioTokenizer.from_arrays(arrays)
    with pytest.raises(DatabaseError, match="unknown"):
        tokenizer_from_arrays("vq-wav2vec-someday", tokenizer.to_arrays())


def test_fit_is_deterministic_and_uses_the_seed(corpus, tokenizer):
    wavs = [wav for _, wav in corpus]
    again = KMeansAudioTokenizer.fit(iter(wavs), entries=ENTRIES, seed=0, max_frames=2000)
    for key, arr in tokenizer.to_arrays().items():
        np.testing.assert_array_equal(again.to_arrays()[key], arr, err_msg=key)
    other = KMeansAudioTokenizer.fit(iter(wavs), entries=ENTRIES, seed=1, max_frames=2000)
    assert not np.array_equal(other.centroids[0], tokenizer.centroids[0])
    # from precomputed features (as the database build does): the same tokenizer and tokens
    feats = [frame_features(w) for w in wavs]
    same = KMeansAudioTokenizer.fit_features(iter(feats), entries=ENTRIES, seed=0, max_frames=2000)
    for key, arr in tokenizer.to_arrays().items():
        np.testing.assert_array_equal(same.to_arrays()[key], arr, err_msg=key)
    np.testing.assert_array_equal(same.tokenize_features(feats[0]), tokenizer.tokenize(wavs[0]))


def test_fit_needs_enough_audio():
    with pytest.raises(CorpusError, match="audio frames"):
        KMeansAudioTokenizer.fit([np.zeros(1600, np.float32)], entries=ENTRIES)


def test_reservoir_is_a_uniform_sample_of_a_stream(rng):
    # frames carry their index; batches of uneven size, as takes of different lengths
    reservoir = np.empty((1000, 1), dtype=np.float32)
    seen = 0
    ids = np.arange(20000, dtype=np.float32)[:, None]
    for batch in np.split(ids, [7, 500, 999, 4000, 4001, 12000]):
        seen = reservoir_add(reservoir, seen, batch, rng)
    assert seen == 20000
    kept = reservoir[:, 0].astype(int)
    assert len(np.unique(kept)) == 1000  # every slot holds a different frame
    # each frame kept with probability 1000/20000: about a quarter from each quarter
    quarters = np.bincount(kept // 5000, minlength=4)
    assert np.all(np.abs(quarters - 250) < 60), quarters


def test_window_offsets_and_code_starts_use_integer_arithmetic():
    np.testing.assert_array_equal(
        window_offsets(5), [-66, -53, -40, -26, -13, 0, 13, 26, 40, 53, 66]
    )
    assert [code_token(q) for q in (0, 1, 2, 3, 30, 300)] == [0, 13, 26, 40, 400, 4000]
    np.testing.assert_array_equal(code_token(np.arange(4)), [0, 13, 26, 40])


def test_windows_read_the_continuous_recording_and_pad_only_outside(rng):
    t = 200
    tokens = rng.integers(0, 320, size=(t, 2)).astype(np.int32)
    tokens[93] = (0, 0)  # the real symbol 0 must stay 0, not look like padding
    symbols = tokens[:, 0] * 320 + tokens[:, 1]
    n_codes = 18  # the last codes reach past the end of the 2-s recording
    windows = audio_windows(tokens, n_codes=n_codes)
    assert windows.shape == (n_codes, 11) and windows.dtype == np.int32
    offsets = window_offsets(5)
    for q in range(n_codes):
        for k, frame in enumerate((q * 40) // 3 + offsets):
            expected = symbols[frame] if 0 <= frame < t else PAD_SYMBOL
            assert windows[q, k] == expected
    assert PAD_SYMBOL == pad_symbol(320) == 320 * 320 > symbols.max()
    assert windows[7, 5] == 0  # code 7 starts at frame 93: the real symbol 0
    # a code in the middle of a long recording has no padding at all
    assert PAD_SYMBOL not in windows[5:10]
    # entries decide the pad symbol; tokens must fit
    assert audio_windows(tokens % 16, n_codes=1, entries=16)[0, 0] == 16 * 16
    with pytest.raises(ValueError, match=r"0\.\.15"):
        audio_windows(tokens, n_codes=1, entries=16)


def test_windows_of_a_short_recording_are_mostly_padding():
    windows = audio_windows(np.zeros((5, 2), np.int32), n_codes=3)
    assert (windows[:, 5] == [0, PAD_SYMBOL, PAD_SYMBOL]).all()
    assert audio_windows(np.zeros((0, 2), np.int32), n_codes=2).tolist() == [[PAD_SYMBOL] * 11] * 2


def test_string_distances_equal_integer_list_distances(rng):
    # symbols drawn across the whole range, including those whose plain chr() would fall in
    # the UTF-16 surrogate range (55296..57343), and the pad symbol
    pool = np.array([0, 1, 55296, 56000, 57343, PAD_SYMBOL - 1, PAD_SYMBOL])
    a = rng.choice(pool, size=(12, 11))
    b = rng.choice(pool, size=(15, 11))
    sa, sb = windows_to_strings(a), windows_to_strings(b)
    assert [[ord(c) - 0x10000 for c in s] for s in sa] == a.tolist()
    matrix = cdist(sa, sb, scorer=Levenshtein.distance, dtype=np.uint8, workers=1)
    for i in range(len(a)):
        for j in range(len(b)):
            assert matrix[i, j] == Levenshtein.distance(a[i].tolist(), b[j].tolist())
    assert windows_to_strings(np.zeros((0, 11), np.int32)) == []
