"""The audio tokens' signal processing in numpy gives the numbers of librosa and SciPy.

``qpg match`` computes its frame features without librosa or ``scipy.ndimage`` (their imports
were most of its start-up); these tests hold the replacements to the libraries they replace,
which stay installed (librosa for plain-text alignment and the metrics).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import maximum_filter1d, percentile_filter, uniform_filter1d

from qpg_cli.blas import one_blas_thread
from qpg_cli.constants import SAMPLE_RATE
from qpg_cli.demo_corpus import SPEAKERS, plan_take, synthesize_speech
from qpg_cli.tokens import dsp
from qpg_cli.tokens.frames import FEATURE_NAMES, FLOOR_DB, _delta, _voicing, frame_features

librosa = pytest.importorskip("librosa")


@pytest.fixture(scope="module")
def signals() -> dict[str, np.ndarray]:
    """Synthetic speech (a demo take's voice), noise, a pure tone, silence and short pieces."""
    rng = np.random.default_rng(7)
    speech = synthesize_speech(plan_take(SPEAKERS[0], 3, seconds=8.0, seed=5)).astype(np.float32)
    t = np.arange(2 * SAMPLE_RATE) / SAMPLE_RATE
    return {
        "speech": speech,
        "noise": (0.1 * rng.standard_normal(3 * SAMPLE_RATE)).astype(np.float32),
        "tone": (0.5 * np.sin(2 * np.pi * 150.0 * t)).astype(np.float32),
        "silence": np.zeros(SAMPLE_RATE, dtype=np.float32),
        "1024 samples": speech[:1024].copy(),
        "1700 samples": speech[5000:6700].copy(),
    }


def librosa_frame_features(wav: np.ndarray) -> np.ndarray:
    """frame_features as written with librosa (the code before it was replaced)."""
    sr = SAMPLE_RATE
    n = len(wav) // 160
    spec = librosa.stft(wav, n_fft=512, hop_length=160, win_length=400, center=True)
    power = (np.abs(spec[:, :n]) ** 2).astype(np.float64)
    mel = librosa.feature.melspectrogram(S=power, sr=sr, n_mels=40, fmin=20.0, fmax=sr / 2)
    mfcc = librosa.feature.mfcc(S=10.0 * np.log10(mel + 1e-10), n_mfcc=13)[1:].T
    energy = 10.0 * np.log10(power.sum(axis=0) + 1e-10)
    energy = np.maximum(energy - np.percentile(energy, 99), FLOOR_DB)
    speech = energy > FLOOR_DB + 10.0
    mfcc = mfcc - mfcc[speech if speech.any() else slice(None)].mean(axis=0)
    f0 = librosa.yin(wav, fmin=60.0, fmax=400.0, sr=sr, frame_length=1024, hop_length=160)[:n]
    voicing = _voicing(wav, f0, n)
    semitones = 12.0 * np.log2(f0 / 100.0)
    idx = np.flatnonzero(voicing > 0.5)
    if len(idx):
        pitch = np.interp(np.arange(n), idx, semitones[idx]) - np.median(semitones[idx])
    else:
        pitch = np.zeros(n)
    mag = np.sqrt(power) + 1e-10
    flatness = np.log10(np.clip(np.exp(np.log(mag).mean(axis=0)) / mag.mean(axis=0), 1e-6, 1))
    columns = [mfcc, _delta(mfcc), energy, _delta(energy[:, None])[:, 0], pitch]
    columns += [_delta(pitch[:, None])[:, 0], voicing, flatness]
    return np.column_stack(columns).astype(np.float32)


def test_frame_features_are_librosa_s_bit_for_bit(signals):
    for name, wav in signals.items():
        with one_blas_thread():  # librosa's filterbank product, on the thread count ours uses
            expected = librosa_frame_features(wav)
        got = frame_features(wav)
        assert got.shape == (len(wav) // 160, len(FEATURE_NAMES)), name
        assert got.tobytes() == expected.tobytes(), name


def test_stft_mel_cepstrum_and_pitch_are_librosa_s(signals):
    basis = dsp.mel_filterbank(sr=SAMPLE_RATE, n_fft=512, n_mels=40, fmin=20.0, fmax=8000.0)
    reference = librosa.filters.mel(sr=SAMPLE_RATE, n_fft=512, n_mels=40, fmin=20.0, fmax=8000.0)
    assert basis.dtype == np.float32 and basis.tobytes() == reference.tobytes()
    for name, wav in signals.items():
        n = len(wav) // 160
        spec = librosa.stft(wav, n_fft=512, hop_length=160, win_length=400)
        power = dsp.power_spectrogram(wav, n_fft=512, hop_length=160, win_length=400, n_frames=n)
        assert power.flags.f_contiguous, name  # librosa's layout: sums run in its order
        np.testing.assert_array_equal(power, np.abs(spec[:, :n]) ** 2, err_msg=name)
        f0 = dsp.yin(
            wav,
            fmin=60.0,
            fmax=400.0,
            sr=SAMPLE_RATE,
            frame_length=1024,
            hop_length=160,
            n_frames=n,
        )
        ref = librosa.yin(
            wav, fmin=60.0, fmax=400.0, sr=SAMPLE_RATE, frame_length=1024, hop_length=160
        )
        np.testing.assert_array_equal(f0, ref[:n], err_msg=name)
        log_mel = 10.0 * np.log10(np.einsum("ft,mf->mt", power, basis) + 1e-10)
        expected = librosa.feature.mfcc(S=log_mel, n_mfcc=13)
        np.testing.assert_array_equal(dsp.cepstrum(log_mel, 13), expected, err_msg=name)
    tone = signals["tone"]
    f0 = dsp.yin(
        tone, fmin=60, fmax=400, sr=SAMPLE_RATE, frame_length=1024, hop_length=160, n_frames=50
    )
    np.testing.assert_allclose(f0[10:40], 150.0, rtol=1e-2)  # and it is a pitch tracker


@pytest.mark.parametrize("size", [1, 2, 5, 101, 201])
def test_running_filters_are_scipy_s_bit_for_bit(rng, size):
    for n in (1, 2, 7, 150, 5000):
        x = np.cumsum(rng.standard_normal(n)) * 3.0 - 40.0
        np.testing.assert_array_equal(
            dsp.running_max(x, size), maximum_filter1d(x, size, mode="nearest")
        )
        np.testing.assert_array_equal(
            dsp.running_mean(x, size), uniform_filter1d(x, size, mode="nearest")
        )
        for percentile in (10, 50, 100):
            np.testing.assert_array_equal(
                dsp.running_percentile(x, percentile, size),
                percentile_filter(x, percentile, size=size, mode="nearest"),
            )
