"""The acoustic features of each 10-ms audio frame, which both audio tokenizers read.

Two complementary views of a frame (docs/method.md §3.1):

- the **spectral envelope** (what is being said): MFCC c1..c12 after per-recording cepstral mean
  removal, and their deltas;
- the **excitation and prosody** (how it is said): frame energy relative to the recording's loud
  level, pitch in semitones relative to the recording's median pitch (held across unvoiced
  stretches), the voicing strength, spectral flatness, and the deltas of energy and pitch.

The per-recording references (cepstral mean, loud level, median pitch) make the features of a
user's microphone and of the corpus comparable. Frame ``t`` describes the audio around
``t · 10 ms`` (analysis windows are centred there), so a recording of ``S`` samples at 16 kHz
gives ``S // 160`` frames: a trailing partial hop is dropped. Also here: the uniform sample of
frames both tokenizers train on (:func:`reservoir_add`).
"""

from __future__ import annotations

import functools

import numpy as np

from ..blas import one_blas_thread
from ..constants import HOP_LENGTH, SAMPLE_RATE
from .dsp import cepstrum, mel_filterbank, power_spectrogram, yin

_N_FFT = 512
_WIN = 400  # 25 ms analysis window
_N_MELS = 40
_N_MFCC = 12  # c1..c12; c0 (level) is replaced by the relative energy feature
_YIN_FRAME = 1024  # 64 ms: yin needs two periods of the lowest pitch per frame
_F0_MIN, _F0_MAX = 60.0, 400.0
_DELTA_WIDTH = 2  # regression over ±2 frames (±20 ms)
_VOICED = 0.5  # normalised autocorrelation above which a frame counts as voiced
#: Energy floor relative to the recording's loud level (dB): the energy column's minimum.
FLOOR_DB = -60.0

#: Names of the feature columns, in order.
FEATURE_NAMES: tuple[str, ...] = (
    *(f"mfcc{i}" for i in range(1, _N_MFCC + 1)),
    *(f"d_mfcc{i}" for i in range(1, _N_MFCC + 1)),
    "energy",
    "d_energy",
    "pitch",
    "d_pitch",
    "voicing",
    "flatness",
)
_ENVELOPE = tuple(range(0, 2 * _N_MFCC))
_PROSODY = tuple(range(2 * _N_MFCC, len(FEATURE_NAMES)))
#: Columns of the two views, envelope then prosody (the k-means tokens' two groups).
GROUP_COLUMNS: tuple[tuple[int, ...], ...] = (_ENVELOPE, _PROSODY)


def _delta(x: np.ndarray, *, width: int = _DELTA_WIDTH) -> np.ndarray:
    """Regression slope over ±width frames with edge repetition, (T, F) -> (T, F)."""
    if x.shape[0] == 0:
        return x.copy()
    padded = np.pad(x, ((width, width), (0, 0)), mode="edge")
    n = x.shape[0]
    out = np.zeros_like(x)
    for k in range(1, width + 1):
        out += k * (padded[width + k : width + k + n] - padded[width - k : width - k + n])
    return out / (2.0 * sum(k * k for k in range(1, width + 1)))


@functools.cache
def _mel_basis() -> np.ndarray:
    """The 40 mel filters of the spectrum, (40, 257) float32 (computed once)."""
    return mel_filterbank(
        sr=SAMPLE_RATE, n_fft=_N_FFT, n_mels=_N_MELS, fmin=20.0, fmax=SAMPLE_RATE / 2
    )


def _voicing(wav: np.ndarray, f0: np.ndarray, n_frames: int) -> np.ndarray:
    """Normalised autocorrelation at the pitch period found by yin, per frame, (T,) in [0, 1].

    YIN returns only the period; this measures how periodic the frame really is,
    which separates voiced speech from noise and silence (where yin still reports some period).
    """
    half = _YIN_FRAME // 2
    padded = np.pad(wav.astype(np.float64), (half, half + _YIN_FRAME))
    frames = np.lib.stride_tricks.sliding_window_view(padded, _YIN_FRAME)[::HOP_LENGTH][:n_frames]
    lag = np.clip(np.rint(SAMPLE_RATE / f0[:n_frames]).astype(np.int64), 1, half)
    out = np.empty(n_frames)
    cols = np.arange(half)
    for lo in range(0, n_frames, 4096):  # bounded memory on long recordings
        fr = frames[lo : lo + 4096]
        a = fr[:, :half]
        b = np.take_along_axis(fr, cols[None, :] + lag[lo : lo + 4096, None], axis=1)
        num = np.einsum("ij,ij->i", a, b)
        den = np.sqrt(np.einsum("ij,ij->i", a, a) * np.einsum("ij,ij->i", b, b))
        out[lo : lo + 4096] = np.where(den > 1e-12, num / np.maximum(den, 1e-12), 0.0)
    return np.clip(out, 0.0, 1.0)


def frame_features(wav: np.ndarray, *, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Acoustic features of each 10-ms frame before standardisation.

    Parameters
    ----------
    wav : np.ndarray, shape (S,)
        Mono float audio at 16 kHz.
    sr : int
        Must be 16000 (resample first).

    Returns
    -------
    np.ndarray, shape (S // 160, len(FEATURE_NAMES)), float32
        Columns as in :data:`FEATURE_NAMES`. Frame ``t`` is analysed around sample ``160 t``.
    """
    if sr != SAMPLE_RATE:
        raise ValueError(f"audio must be at {SAMPLE_RATE} Hz, got {sr} (resample first)")
    wav = np.asarray(wav, dtype=np.float32)
    if wav.ndim != 1:
        raise ValueError(f"expected mono audio of shape (S,), got shape {wav.shape}")
    if not np.all(np.isfinite(wav)):
        raise ValueError("audio contains NaN or infinite samples")
    n = wav.shape[0] // HOP_LENGTH
    if n == 0:
        return np.zeros((0, len(FEATURE_NAMES)), dtype=np.float32)
    if wav.shape[0] < _YIN_FRAME:
        # the analyses pad with zeros anyway: trailing zeros change none of the first n frames
        wav = np.pad(wav, (0, _YIN_FRAME - wav.shape[0]))

    with one_blas_thread():  # the filterbank product: the same bytes on any machine
        return _frame_features(wav, n)


def _frame_features(wav: np.ndarray, n: int) -> np.ndarray:
    power = power_spectrogram(
        wav, n_fft=_N_FFT, hop_length=HOP_LENGTH, win_length=_WIN, n_frames=n
    )  # (257, T)
    # the product as librosa.feature.melspectrogram writes it (the same bytes)
    mel = np.einsum("...ft,mf->...mt", power, _mel_basis(), optimize=True)
    log_mel = 10.0 * np.log10(mel + 1e-10)
    mfcc = cepstrum(log_mel, _N_MFCC + 1)[1:].T  # (T, 12)

    energy = 10.0 * np.log10(power.sum(axis=0) + 1e-10)
    loud = np.percentile(energy, 99)
    energy = np.maximum(energy - loud, FLOOR_DB)
    speech = energy > FLOOR_DB + 10.0
    # cepstral mean over speech frames removes the microphone/room colouring of this recording
    mfcc = mfcc - mfcc[speech if speech.any() else slice(None)].mean(axis=0)

    f0 = yin(
        wav,
        fmin=_F0_MIN,
        fmax=_F0_MAX,
        sr=SAMPLE_RATE,
        frame_length=_YIN_FRAME,
        hop_length=HOP_LENGTH,
        n_frames=n,
    )
    voicing = _voicing(wav, f0, n)
    voiced = voicing > _VOICED
    semitones = 12.0 * np.log2(f0 / 100.0)
    if voiced.any():
        # relative to the speaker's median, held across unvoiced gaps (a continuous contour)
        idx = np.flatnonzero(voiced)
        pitch = np.interp(np.arange(n), idx, semitones[idx]) - np.median(semitones[idx])
    else:
        pitch = np.zeros(n)

    mag = np.sqrt(power) + 1e-10
    flatness = np.exp(np.log(mag).mean(axis=0)) / mag.mean(axis=0)
    flatness = np.log10(np.clip(flatness, 1e-6, 1.0))

    feats = np.column_stack(
        [
            mfcc,
            _delta(mfcc),
            energy,
            _delta(energy[:, None])[:, 0],
            pitch,
            _delta(pitch[:, None])[:, 0],
            voicing,
            flatness,
        ]
    )
    return feats.astype(np.float32)


def reservoir_add(reservoir: np.ndarray, seen: int, x: np.ndarray, rng: np.random.Generator) -> int:
    """Add a batch of frames ``x`` to a uniform sample of every frame seen (Algorithm R).

    ``reservoir`` (size, F) holds the sample, its first ``min(seen, size)`` rows filled; returns
    the new count of frames seen. Both tokenizers train on such a sample, so their memory does
    not grow with the corpus.
    """
    size = reservoir.shape[0]
    n = x.shape[0]
    fill = max(0, min(n, size - seen))
    reservoir[seen : seen + fill] = x[:fill]
    rest = n - fill
    if rest > 0:
        # frame with global index i (0-based) replaces a uniform slot in 0..i with prob. size/(i+1)
        i = np.arange(seen + fill, seen + n, dtype=np.int64)
        slot = (rng.random(rest) * (i + 1)).astype(np.int64)
        keep = slot < size
        src = np.flatnonzero(keep) + fill
        dst = slot[keep]
        # a slot hit twice keeps the later frame, as the sequential algorithm would
        last = len(dst) - 1 - np.unique(dst[::-1], return_index=True)[1]
        reservoir[dst[last]] = x[src[last]]
    return seen + n
