"""The signal processing of the audio tokens, in numpy: the analyses of the frame features
(STFT, mel filterbank, DCT, YIN pitch) and the running filters of the stroke tokenizer's context.

They compute what librosa 0.11's ``stft``, ``filters.mel``, ``feature.mfcc`` and ``yin`` compute
for the calls of :func:`qpg_cli.tokens.frames.frame_features`, step for step in the same
floating-point operations and with SciPy's FFT where librosa calls it, so that the features are
librosa's bit for bit (tests/test_dsp.py). Why not librosa itself: its first use imports SciPy's
signal processing and statistics packages and numba, about 2.5 s of CPU, most of a ``qpg
match``'s start-up (measured, docs/history.md); ``scipy.fft`` alone costs about 0.3 s of that.
The running maximum, mean and percentile over a window with the edge values repeated are
SciPy's ``maximum_filter1d``, ``uniform_filter1d`` and ``percentile_filter`` with
``mode="nearest"``, bit for bit (``scipy.ndimage`` takes another 0.3 s to import). Pure
arithmetic: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "cepstrum",
    "hann_periodic",
    "mel_filterbank",
    "power_spectrogram",
    "running_max",
    "running_mean",
    "running_percentile",
    "yin",
]

_BLOCK = 4096  # frames per pass (bounded memory on long recordings; frames are independent)


def hann_periodic(length: int) -> np.ndarray:
    """The periodic ("FFT bins") Hann window of ``length`` samples, as SciPy computes it.

    Returns
    -------
    np.ndarray, shape (length,), float64
    """
    if length <= 1:
        return np.ones(length)
    fac = np.linspace(-np.pi, np.pi, length + 1, dtype=np.float64)
    w = np.zeros(length + 1, dtype=np.float64)
    for k, a in enumerate((0.5, 0.5)):
        w += a * np.cos(k * fac)
    return w[:-1]


def _frames(y: np.ndarray, length: int, hop: int) -> np.ndarray:
    """Frames ``(n, length)`` of ``y`` zero-padded by ``length // 2`` at both ends (a view into
    a padded copy): frame ``t`` is centred on sample ``hop · t``, ``n = 1 + len(y) // hop``."""
    padded = np.pad(y, (length // 2, length // 2))
    return np.lib.stride_tricks.sliding_window_view(padded, length)[::hop]


def power_spectrogram(
    y: np.ndarray, *, n_fft: int, hop_length: int, win_length: int, n_frames: int
) -> np.ndarray:
    """Squared magnitude of the centred STFT with a periodic Hann window, of ``n_frames`` frames.

    The window (``win_length``, centred in ``n_fft``) is float64, the transform float64, the
    spectrum kept as complex64 and its magnitude squared in float32: what
    ``abs(librosa.stft(y, n_fft, hop_length, win_length)) ** 2`` gives for float32 ``y``.

    Parameters
    ----------
    y : np.ndarray, shape (S,), float32
    n_fft, hop_length, win_length : int
    n_frames : int
        Frames kept, at most ``1 + S // hop_length``.

    Returns
    -------
    np.ndarray, shape (1 + n_fft // 2, n_frames), float64
        In Fortran order, as librosa lays out its spectra: a reduction over frequencies then
        sums in the same order (and gives the same bytes).
    """
    lpad = (n_fft - win_length) // 2
    window = np.pad(hann_periodic(win_length), (lpad, n_fft - win_length - lpad))
    frames = _frames(y, n_fft, hop_length)[:n_frames]
    out = np.empty((n_fft // 2 + 1, len(frames)), dtype=np.float64, order="F")
    for lo in range(0, len(frames), _BLOCK):
        spec = np.fft.rfft(window * frames[lo : lo + _BLOCK], axis=-1).astype(np.complex64)
        out[:, lo : lo + _BLOCK] = (np.abs(spec) ** 2).T
    return out


def _hz_to_mel(hz: float) -> float:
    """Slaney's mel scale: linear below 1 kHz, logarithmic above."""
    f_sp = 200.0 / 3
    if hz >= 1000.0:
        return 1000.0 / f_sp + np.log(hz / 1000.0) / (np.log(6.4) / 27.0)
    return (hz - 0.0) / f_sp


def _mel_to_hz(mels: np.ndarray) -> np.ndarray:
    f_sp = 200.0 / 3
    min_log_mel = 1000.0 / f_sp
    freqs = 0.0 + f_sp * mels
    log_t = mels >= min_log_mel
    freqs[log_t] = 1000.0 * np.exp(np.log(6.4) / 27.0 * (mels[log_t] - min_log_mel))
    return freqs


def mel_filterbank(*, sr: int, n_fft: int, n_mels: int, fmin: float, fmax: float) -> np.ndarray:
    """Triangular mel filters on Slaney's scale with Slaney's area normalisation.

    Returns
    -------
    np.ndarray, shape (n_mels, 1 + n_fft // 2), float32
        ``librosa.filters.mel(sr=sr, n_fft=n_fft, n_mels=n_mels, fmin=fmin, fmax=fmax)``.
    """
    weights = np.zeros((n_mels, 1 + n_fft // 2), dtype=np.float32)
    fft_hz = np.fft.rfftfreq(n=n_fft, d=1.0 / sr)
    mel_hz = _mel_to_hz(np.linspace(_hz_to_mel(fmin), _hz_to_mel(fmax), n_mels + 2))
    fdiff = np.diff(mel_hz)
    ramps = np.subtract.outer(mel_hz, fft_hz)
    for i in range(n_mels):
        lower = -ramps[i] / fdiff[i]
        upper = ramps[i + 2] / fdiff[i + 1]
        weights[i] = np.maximum(0, np.minimum(lower, upper))
    weights *= (2.0 / (mel_hz[2 : n_mels + 2] - mel_hz[:n_mels]))[:, np.newaxis]
    return weights


def cepstrum(log_mel: np.ndarray, n_out: int) -> np.ndarray:
    """The first ``n_out`` coefficients of the orthonormal DCT-II over the bands (axis 0).

    SciPy's FFT-based DCT, which librosa's ``feature.mfcc`` calls (a product with the DCT
    matrix differs by 1e-13, enough to change float32 deltas of a steady tone).

    Parameters
    ----------
    log_mel : np.ndarray, shape (n_mels, T)

    Returns
    -------
    np.ndarray, shape (n_out, T), float64
    """
    from scipy import fft  # see yin: imported where features are computed

    return fft.dct(log_mel, axis=0, type=2, norm="ortho")[:n_out]


def _parabolic_shifts(x: np.ndarray) -> np.ndarray:
    """Per frame (rows of ``x``, lags along axis 1): the offset of the parabola's vertex through
    each lag and its neighbours, 0 where it would move by a lag or more and at both ends."""
    a = x[:, 2:] + x[:, :-2] - 2 * x[:, 1:-1]
    b = (x[:, 2:] - x[:, :-2]) / 2
    shifts = np.zeros_like(x)
    inner = np.abs(b) < np.abs(a)
    np.divide(-b, a, out=shifts[:, 1:-1], where=inner)
    return shifts


def yin(
    y: np.ndarray,
    *,
    fmin: float,
    fmax: float,
    sr: int,
    frame_length: int,
    hop_length: int,
    n_frames: int,
    trough_threshold: float = 0.1,
) -> np.ndarray:
    """Fundamental frequency per centred frame by YIN (de Cheveigné and Kawahara, 2002).

    The cumulative mean normalised difference of each frame (from its FFT autocorrelation) is
    searched for the first trough under ``trough_threshold``, else its global minimum, refined by
    parabolic interpolation: ``librosa.yin(y, fmin=fmin, fmax=fmax, sr=sr,
    frame_length=frame_length, hop_length=hop_length)[:n_frames]``.

    Parameters
    ----------
    y : np.ndarray, shape (S,), float32
    fmin, fmax : float
        Pitch range in Hz.
    sr, frame_length, hop_length : int
    n_frames : int
        Frames kept, at most ``1 + S // hop_length``.

    Returns
    -------
    np.ndarray, shape (n_frames,), float64
        Hz.
    """
    # SciPy's FFT, which librosa's yin calls: numpy's float32 transform rounds differently (the
    # last bits of the pitch of 61 % of the demo corpus's frames differed). Imported here, where
    # features are computed, out of the path of every command that computes none.
    from scipy import fft

    min_period = int(np.floor(sr / fmax))
    max_period = min(int(np.ceil(sr / fmin)), frame_length - 1)
    frames = _frames(y, frame_length, hop_length)[:n_frames]
    n_fft = fft.next_fast_len(2 * frame_length - 1, real=True)
    lags = np.arange(1, max_period + 1)
    f0 = np.empty(len(frames), dtype=np.float64)
    for lo in range(0, len(frames), _BLOCK):
        fr = frames[lo : lo + _BLOCK]  # (n, frame_length), float32
        spec = fft.rfft(fr, n=n_fft, axis=-1)
        acf = fft.irfft(spec.real**2 + spec.imag**2, n=n_fft, axis=-1)[:, : max_period + 1]
        # d(k) = 2 (r(0) - r(k)) - sum of y(m)² for m < k, with librosa's d(1) = 2 (r(0) - r(1))
        # (its energy table's first entry is zeroed before the difference is taken)
        energy = np.cumsum(np.square(fr), axis=-1)
        energy[:, 0] = 0
        diff = np.zeros((len(fr), max_period + 1), dtype=energy.dtype)
        diff[:, 1:] = 2 * (acf[:, 0:1] - acf[:, 1:]) - energy[:, :max_period]
        mean = np.cumsum(diff[:, 1:], axis=-1) / lags
        cmnd = diff[:, min_period:] / (mean[:, min_period - 1 :] + np.finfo(mean.dtype).tiny)
        shifts = _parabolic_shifts(cmnd)
        trough = np.zeros(cmnd.shape, dtype=bool)
        trough[:, 1:-1] = (cmnd[:, 1:-1] < cmnd[:, :-2]) & (cmnd[:, 1:-1] <= cmnd[:, 2:])
        trough[:, -1] = cmnd[:, -1] < cmnd[:, -2]
        trough[:, 0] = cmnd[:, 0] < cmnd[:, 1]
        below = trough & (cmnd < trough_threshold)
        period = np.where(below.any(axis=1), np.argmax(below, axis=1), np.argmin(cmnd, axis=1))
        rows = np.arange(len(fr))
        f0[lo : lo + len(fr)] = sr / (min_period + period + shifts[rows, period])
    return f0


def _edge_padded(x: np.ndarray, size: int) -> np.ndarray:
    """``x`` as float64 with ``size // 2`` samples before and the rest of ``size - 1`` after, the
    first and last values repeated: what a centred window of ``size`` reads at the edges."""
    before = size // 2
    return np.pad(np.asarray(x, dtype=np.float64), (before, size - before - 1), mode="edge")


def _edge_windows(x: np.ndarray, size: int) -> np.ndarray:
    """Windows ``(n, size)`` of ``x`` centred on each sample (``size // 2`` before), the first and
    last values repeated past the ends: a view into a padded copy."""
    return np.lib.stride_tricks.sliding_window_view(_edge_padded(x, size), size)


def running_max(x: np.ndarray, size: int) -> np.ndarray:
    """Maximum over a window of ``size`` samples centred on each one, edges repeated.

    Parameters
    ----------
    x : np.ndarray, shape (n,)
    size : int

    Returns
    -------
    np.ndarray, shape (n,), float64
        ``scipy.ndimage.maximum_filter1d(x, size, mode="nearest")``.
    """
    return _edge_windows(x, size).max(axis=1)


def running_mean(x: np.ndarray, size: int) -> np.ndarray:
    """Mean over a window of ``size`` samples centred on each one, edges repeated.

    A running sum (the first window's sum, then plus the sample entering and minus the one
    leaving) divided by ``size``: the order of SciPy's additions, so the same bytes.

    Returns
    -------
    np.ndarray, shape (n,), float64
        ``scipy.ndimage.uniform_filter1d(x, size, mode="nearest")``.
    """
    padded = _edge_padded(x, size)
    steps = np.concatenate([padded[:size], padded[size:] - padded[:-size]])
    return np.cumsum(steps)[size - 1 :] / size


def running_percentile(x: np.ndarray, percentile: float, size: int) -> np.ndarray:
    """The ``percentile`` of a window of ``size`` samples centred on each one, edges repeated.

    The value of rank ``int(size · percentile / 100)`` among the window's sorted values (no
    interpolation), as SciPy's rank filters pick it.

    Returns
    -------
    np.ndarray, shape (n,), float64
        ``scipy.ndimage.percentile_filter(x, percentile, size=size, mode="nearest")``.
    """
    rank = size - 1 if percentile == 100.0 else int(float(size) * percentile / 100.0)
    windows = _edge_windows(x, size)
    out = np.empty(len(windows))
    for lo in range(0, len(windows), _BLOCK):  # the partition copies: bounded memory
        out[lo : lo + _BLOCK] = np.partition(windows[lo : lo + _BLOCK], rank, axis=1)[:, rank]
    return out
