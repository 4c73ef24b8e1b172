"""The speech synthesizer of the demo corpus: a source-filter model driven by a take's plan.

A glottal pulse train (speaker pitch, 1 % jitter, 5 % shimmer, phrase declination, accents)
and aspiration go through time-varying formant resonances, fricatives and bursts through their
noise colours, filtered frame by frame in the STFT domain.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
from scipy import signal
from scipy.ndimage import gaussian_filter1d

from ..constants import SAMPLE_RATE
from .lexicon import word_sound
from .phones import NOISE_BANDS, NOISE_TYPES
from .plan import TakePlan
from .randomness import AUDIO_STREAM, smooth_white, take_rng

_ACCENT_GAIN = 1.4  # +3 dB on an accented word's stressed syllable
_NEUTRAL = (500.0, 1500.0, 2500.0)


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
        ws = word_sound(w.text)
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
            noise.append(NOISE_TYPES.index(s.noise) if s.noise else -1)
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
        ws = word_sound(w.text)
        centre = w.start + ws.stress_vowel * (w.end - w.start) / ws.duration
        i = min(round(centre / step), grid.size - 1)
        accents[i] += _PITCH_ACCENT if w.accented else _PITCH_STRESS
    # Unit-peak Gaussian bumps of 60 ms around each stressed vowel.
    accents = gaussian_filter1d(accents, 0.06 / step, mode="constant") * (
        math.sqrt(2 * math.pi) * 0.06 / step
    )
    drift = 0.02 * smooth_white(rng.standard_normal(grid.size), 0.3 / step)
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
    for lo, hi in NOISE_BANDS.values():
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
    rng = take_rng(plan.speaker, plan.take, plan.seed, AUDIO_STREAM)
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
            for k in range(len(NOISE_TYPES))
        ],
        axis=1,
    )
    total = weights.sum(axis=1, keepdims=True)
    shape = (weights / np.maximum(total, 1e-9)) @ _noise_shapes(sr)
    spec += spec_n * shape

    out = _istft(spec, n) * _GAIN + 3e-4 * _white(rng, n)  # faint room noise
    return np.clip(out, -1.0, 1.0).astype(np.float32)
