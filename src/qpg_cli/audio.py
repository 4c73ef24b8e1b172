"""Speech audio: decode by content, downmix to mono, resample to 16 kHz.

BEAT ships 16 kHz mono WAV, but copies in the wild are PCM16, PCM24, IEEE float32 or even MP3 data
under a ``.wav`` name, so the file extension is never trusted: :mod:`soundfile` (libsndfile)
recognises the container from the file's first bytes. Resampling uses :mod:`soxr` at its "HQ"
quality, which is what ``librosa.resample`` does by default (``res_type="soxr_hq"``); soxr is a
dependency of librosa, so nothing extra is installed.

Only one file is decoded per call, so a corpus can be streamed take by take. The speech may come
through a pipe (``<(sox in.flac -t wav -)``, see :mod:`qpg_cli.inputs`); the header's length is
checked against :data:`MAX_AUDIO_SECONDS` and the file's size before any sample is allocated.
"""

from __future__ import annotations

import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .constants import SAMPLE_RATE
from .errors import AudioError
from .inputs import check_input, open_input

_FORMATS_HINT = "give a WAV, FLAC, OGG or MP3 file"

MAX_AUDIO_SECONDS = 3 * 3600.0
"""Longer audio is refused from its header, before it is decoded: three hours hold a whole lecture
(BEAT's longest take lasts 10 minutes), and decoding allocates 4 bytes per sample and channel, so
a damaged or sparse file that declares days would otherwise ask for many GiB."""

MAX_FRAMES_PER_BYTE = 2**14
"""A header that declares more samples per channel than this per byte of the file lies (a FLAC
whose sample count was damaged): no codec packs samples that densely (FLAC's constant frames of
digital silence, the densest, hold under 6000 per byte)."""


@dataclass(frozen=True)
class AudioInfo:
    """What an audio file holds, read from its header without decoding the samples.

    Attributes
    ----------
    format : str
        Container as recognised from the content, e.g. ``"WAV"`` or ``"MP3"`` (soundfile's names).
    subtype : str
        Sample encoding, e.g. ``"PCM_16"``, ``"PCM_24"``, ``"FLOAT"``, ``"MPEG_LAYER_III"``.
    sample_rate : int
        Samples per second per channel.
    channels : int
    frames : int
        Samples per channel.
    duration : float
        ``frames / sample_rate``, in seconds.
    """

    format: str
    subtype: str
    sample_rate: int
    channels: int
    frames: int
    duration: float


def _check_file(path: Path, *, pipes: bool) -> None:
    if not path.exists():
        raise AudioError("does not exist", path=path, hint="check the audio file name")
    check_input(path, expected="an audio file", error=AudioError, pipes=pipes)
    if not os.access(path, os.R_OK):
        raise AudioError("cannot be read: permission denied", path=path)


def _check_length(path: Path, *, frames: int, rate: int, size: int | None) -> None:
    """Refuse a declared length qpg would not decode, before the samples are allocated.

    ``size`` is the file's size in bytes (None for a pipe, whose size is unknown).
    """
    if rate > 0 and frames / rate > MAX_AUDIO_SECONDS:
        raise AudioError(
            f"declares {frames / rate / 3600:.1f} h of audio ({frames} samples at {rate} Hz), "
            f"more than the {MAX_AUDIO_SECONDS / 3600:g} h qpg reads",
            path=path,
            hint="cut the recording into shorter parts; a file that is not that long has a "
            "damaged header: re-export it",
        )
    if size is not None and frames > size * MAX_FRAMES_PER_BYTE:
        raise AudioError(
            f"declares {frames} samples per channel, more than its {size} bytes can hold "
            "(a damaged header)",
            path=path,
            hint="re-export the recording",
        )


def _open_error(path: Path, exc: Exception) -> AudioError:
    # libsndfile says "Format not recognised" for text, images, truncated headers and so on.
    reason = str(exc).rsplit(":", 1)[-1].strip() or type(exc).__name__
    return AudioError(
        f"cannot be decoded as audio (libsndfile: {reason})", path=path, hint=_FORMATS_HINT
    )


def audio_info(path: str | os.PathLike[str]) -> AudioInfo:
    """Describe an audio file by its content (an MP3 named ``.wav`` is reported as MP3).

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    AudioInfo

    Raises
    ------
    AudioError
        When the file is missing, unreadable, not a regular file (a folder, a device, a pipe: the
        callers read it again) or not audio, and when its header declares more than
        :data:`MAX_AUDIO_SECONDS` or more samples than its size can hold.
    """
    import soundfile as sf

    path = Path(path)
    _check_file(path, pipes=False)
    try:
        info = sf.info(str(path))
    except (sf.SoundFileError, RuntimeError) as exc:
        raise _open_error(path, exc) from None
    frames = int(info.frames)
    rate = int(info.samplerate)
    _check_length(path, frames=frames, rate=rate, size=path.stat().st_size)
    return AudioInfo(
        format=str(info.format),
        subtype=str(info.subtype),
        sample_rate=rate,
        channels=int(info.channels),
        frames=frames,
        duration=frames / rate if rate > 0 else 0.0,
    )


def resample_audio(y: np.ndarray, *, orig_sr: int, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Resample a mono signal with soxr ("HQ", librosa's default quality).

    Parameters
    ----------
    y : np.ndarray, shape (N,)
        Mono signal.
    orig_sr, sr : int
        Source and target sample rates (Hz).

    Returns
    -------
    np.ndarray, shape (round(N * sr / orig_sr),), float32
    """
    if orig_sr <= 0 or sr <= 0:
        raise ValueError(f"sample rates must be positive, got {orig_sr} and {sr}")
    y = np.asarray(y, dtype=np.float32)
    if orig_sr == sr:
        return y
    import soxr

    return np.asarray(soxr.resample(y, orig_sr, sr, quality="HQ"), dtype=np.float32)


def load_audio(path: str | os.PathLike[str], *, sr: int = SAMPLE_RATE) -> np.ndarray:
    """Decode an audio file to mono float32 at ``sr`` Hz.

    The container is recognised from the content, never from the extension. Channels are
    averaged; other sample rates are resampled with soxr "HQ" (see :func:`resample_audio`).
    Values beyond full scale (float files, resampling overshoot on full-scale speech) are clipped,
    so the result always lies in [-1, 1].

    Parameters
    ----------
    path : str or PathLike
        A regular file, or a pipe (a FIFO) that a program writes to (:mod:`qpg_cli.inputs`).
    sr : int
        Target sample rate in Hz (default 16000).

    Returns
    -------
    np.ndarray, shape (N,), float32
        N ≈ duration · sr samples in [-1, 1].

    Raises
    ------
    AudioError
        When the file is missing, unreadable, a folder, a device or a socket, a FIFO nothing is
        written to, not audio, longer than :data:`MAX_AUDIO_SECONDS` or claiming more samples
        than its size can hold (both from the header, before decoding), holds no samples, or
        holds non-finite samples (NaN or infinity in a float file).
    """
    import soundfile as sf

    if int(sr) != sr or sr <= 0:
        raise ValueError(f"sr must be a positive integer, got {sr!r}")
    path = Path(path)
    _check_file(path, pipes=True)
    with open_input(path, expected="an audio file", error=AudioError) as file:
        st = os.fstat(file.fileno())
        size = st.st_size if stat.S_ISREG(st.st_mode) else None  # a pipe's size is unknown
        # a regular file is opened by its name, as it always was here (libsndfile may guess a
        # headerless format from the extension); a pipe by the descriptor that has its writer
        source = str(path) if size is not None else file.fileno()
        try:
            with sf.SoundFile(source, closefd=False) as sound:
                frames, orig_sr = int(sound.frames), int(sound.samplerate)
                _check_length(path, frames=frames, rate=orig_sr, size=size)
                data = sound.read(frames, dtype="float32", always_2d=True)
        except (sf.SoundFileError, RuntimeError) as exc:
            raise _open_error(path, exc) from None
    if data.shape[0] == 0:
        raise AudioError(
            "holds no audio samples (0 frames)", path=path, hint="re-export the recording"
        )
    if not np.all(np.isfinite(data)):
        first = int(np.nonzero(~np.isfinite(data).all(axis=1))[0][0])
        raise AudioError(
            f"holds a non-finite sample (NaN or infinity) at {first / orig_sr:.3f} s",
            path=path,
            hint="re-export the recording as PCM16 WAV",
        )
    # Averaging keeps the level of a duplicated-mono stereo file unchanged.
    y = data[:, 0] if data.shape[1] == 1 else data.mean(axis=1, dtype=np.float32)
    y = resample_audio(y, orig_sr=int(orig_sr), sr=int(sr))
    return np.clip(y, -1.0, 1.0, out=np.ascontiguousarray(y, dtype=np.float32))
