"""Discrete audio tokens at 100 Hz and the per-code token windows the matcher compares.

QPGesture describes speech by vq-wav2vec tokens: two groups of 320 entries per 10-ms frame, a
frame's symbol being ``g0 · 320 + g1``. Those weights cannot be had offline, so qpg learns its own
tokenizer from the corpus audio, behind the :class:`AudioTokenizer` protocol so that a pretrained
tokenizer can be added later without touching the matcher. Two kinds exist: the default,
:class:`~qpg_cli.models.stroke_tokens.StrokeAudioTokenizer` (2 groups × 3 entries, taught by the
corpus's hand strokes; see that module for why), and the one below, with vq-wav2vec's shape
(2 groups × 320 entries, 100 Hz), built with ``qpg build-db --audio-tokens kmeans``. This module
also holds what both share: the frame features and the per-code windows.

:class:`KMeansAudioTokenizer` quantises two complementary views of each 10-ms frame:

- group 0, the **spectral envelope** (what is being said): MFCC c1..c12 after per-recording
  cepstral mean removal, and their deltas;
- group 1, the **excitation and prosody** (how it is said): frame energy relative to the
  recording's loud level, pitch in semitones relative to the recording's median pitch (held
  across unvoiced stretches), the voicing strength, spectral flatness, and the deltas of energy
  and pitch.

This split, and tokens of single 10-ms frames (as vq-wav2vec's) rather than features pooled over
a code length, were chosen by measurement (docs/history.md §3). The per-recording references
(cepstral mean, loud level, median pitch) make tokens of a user's microphone and of the corpus
comparable.

Token ``t`` describes the audio around ``t · 10 ms`` (analysis windows are centred there), so a
recording of ``S`` samples at 16 kHz gives ``T = S // 160`` tokens: a trailing partial hop is
dropped, and code ``q`` (8 motion frames at 60 fps, 2/15 s) starts at token ``(q · 40) // 3``
(docs/method.md §3.1, §3.3, §3.4).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np

from ..errors import CorpusError, DatabaseError

SAMPLE_RATE = 16000
HOP_LENGTH = 160  # 10 ms: 100 tokens per second
TOKEN_RATE = SAMPLE_RATE // HOP_LENGTH
GROUPS = 2
ENTRIES = 320
#: Tokens per gesture code are 40/3: code q starts at token (q * 40) // 3 (see code_token).
TOKENS_PER_CODE_NUM = 40
TOKENS_PER_CODE_DEN = 3
#: Offset in symbols between a token symbol and its character in :func:`windows_to_strings`;
#: starting at U+10000 keeps every symbol clear of the UTF-16 surrogate range.
CHAR_BASE = 0x10000

_N_FFT = 512
_WIN = 400  # 25 ms analysis window
_N_MELS = 40
_N_MFCC = 12  # c1..c12; c0 (level) is replaced by the relative energy feature
_YIN_FRAME = 1024  # 64 ms: yin needs two periods of the lowest pitch per frame
_F0_MIN, _F0_MAX = 60.0, 400.0
_DELTA_WIDTH = 2  # regression over ±2 frames (±20 ms)
_FLOOR_DB = -60.0  # energy floor relative to the recording's loud level
_VOICED = 0.5  # normalised autocorrelation above which a frame counts as voiced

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
#: Columns quantised by each group (see the module docstring for why this split).
GROUP_COLUMNS: tuple[tuple[int, ...], ...] = (_ENVELOPE, _PROSODY)


@runtime_checkable
class AudioTokenizer(Protocol):
    """What the database and the matcher need from an audio tokenizer.

    Attributes
    ----------
    name : str
        Identifies the kind of tokenizer (and its feature design) in a database's config.
    rate : int
        Tokens per second (100).
    groups : int
        Token groups per frame (2).
    entries : int
        Entries per group (320); a frame's symbol is ``g0 * entries + g1``.
    """

    name: str
    rate: int
    groups: int
    entries: int

    def tokenize(self, wav: np.ndarray) -> np.ndarray:
        """Tokens of a 16-kHz mono recording ``(S,)``, shape ``(S // 160, groups)``, int32."""
        ...

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything needed to rebuild the tokenizer, as plain numeric arrays."""
        ...

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> AudioTokenizer:
        """Rebuild a tokenizer from :meth:`to_arrays` output."""
        ...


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


def _voicing(wav: np.ndarray, f0: np.ndarray, n_frames: int) -> np.ndarray:
    """Normalised autocorrelation at the pitch period found by yin, per frame, (T,) in [0, 1].

    librosa's ``yin`` returns only the period; this measures how periodic the frame really is,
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
    import librosa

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

    spec = librosa.stft(wav, n_fft=_N_FFT, hop_length=HOP_LENGTH, win_length=_WIN, center=True)
    power = (np.abs(spec[:, :n]) ** 2).astype(np.float64)
    mel = librosa.feature.melspectrogram(S=power, sr=sr, n_mels=_N_MELS, fmin=20.0, fmax=sr / 2)
    log_mel = 10.0 * np.log10(mel + 1e-10)
    mfcc = librosa.feature.mfcc(S=log_mel, n_mfcc=_N_MFCC + 1)[1:].T  # (T, 12)

    energy = 10.0 * np.log10(power.sum(axis=0) + 1e-10)
    loud = np.percentile(energy, 99)
    energy = np.maximum(energy - loud, _FLOOR_DB)
    speech = energy > _FLOOR_DB + 10.0
    # cepstral mean over speech frames removes the microphone/room colouring of this recording
    mfcc = mfcc - mfcc[speech if speech.any() else slice(None)].mean(axis=0)

    f0 = librosa.yin(
        wav, fmin=_F0_MIN, fmax=_F0_MAX, sr=sr, frame_length=_YIN_FRAME, hop_length=HOP_LENGTH
    )[:n].astype(np.float64)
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


def _assign(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Index of the nearest centroid (lowest index among exact ties), (T, F) -> (T,) int32."""
    c = centroids.astype(np.float64)
    c2 = np.einsum("ij,ij->i", c, c)
    out = np.empty(x.shape[0], dtype=np.int32)
    for lo in range(0, x.shape[0], 8192):
        xb = x[lo : lo + 8192].astype(np.float64)
        out[lo : lo + 8192] = np.argmin(c2[None, :] - 2.0 * xb @ c.T, axis=1)
    return out


@contextmanager
def stored_tokenizer_tables() -> Iterator[None]:
    """Around a tokenizer's ``from_arrays``: a missing array (KeyError) or arrays that do not fit
    together (ValueError) become one :class:`~qpg_cli.errors.DatabaseError`."""
    try:
        yield
    except KeyError as exc:
        raise DatabaseError(
            f"audio tokenizer table {exc.args[0]!r} is missing",
            hint="rebuild the database with qpg build-db",
        ) from None
    except ValueError as exc:
        raise DatabaseError(f"audio tokenizer tables are inconsistent: {exc}") from None


class KMeansAudioTokenizer:
    """Audio tokenizer learnt from corpus audio: per-group k-means over standardised features.

    Build it with :meth:`fit`; persist it with :meth:`to_arrays` / :meth:`from_arrays`.

    Parameters
    ----------
    mean, std : np.ndarray, shape (F,)
        Feature standardisation over the training audio.
    centroids : sequence of np.ndarray, shapes (entries, F_g)
        One codebook per group, in standardised feature units.
    columns : sequence of sequence of int
        Feature columns quantised by each group.
    """

    name: ClassVar[str] = "kmeans-envelope-prosody-v1"
    rate: ClassVar[int] = TOKEN_RATE

    def __init__(
        self,
        *,
        mean: np.ndarray,
        std: np.ndarray,
        centroids: Iterable[np.ndarray],
        columns: Iterable[Iterable[int]] = GROUP_COLUMNS,
    ) -> None:
        self.mean = np.asarray(mean, dtype=np.float32)
        self.std = np.asarray(std, dtype=np.float32)
        self.centroids = [np.asarray(c, dtype=np.float32) for c in centroids]
        self.columns = [np.asarray(list(c), dtype=np.int64) for c in columns]
        if len(self.centroids) != len(self.columns) or not self.centroids:
            raise ValueError("need one codebook per group")
        entries = {c.shape[0] for c in self.centroids}
        if len(entries) != 1:
            raise ValueError(f"groups have different codebook sizes {sorted(entries)}")
        for c, cols in zip(self.centroids, self.columns, strict=True):
            if c.ndim != 2 or c.shape[1] != cols.shape[0]:
                raise ValueError("codebook width does not match its feature columns")
        if self.mean.shape != (len(FEATURE_NAMES),) or self.std.shape != self.mean.shape:
            raise ValueError(f"mean/std must have shape ({len(FEATURE_NAMES)},)")
        self.groups = len(self.centroids)
        self.entries = entries.pop()

    def standardised_features(self, wav: np.ndarray) -> np.ndarray:
        """Standardised frame features of a recording, shape (S // 160, F), float32."""
        return self._standardise(frame_features(wav))

    def _standardise(self, features: np.ndarray) -> np.ndarray:
        return ((np.asarray(features) - self.mean) / self.std).astype(np.float32)

    def tokenize_features(self, features: np.ndarray) -> np.ndarray:
        """Tokens from a recording's :func:`frame_features` (T, F): what :meth:`tokenize` gives.

        For callers that already hold the features (the database build fits and tokenizes the
        same recordings, and computes their features once).
        """
        x = self._standardise(features)
        out = np.empty((x.shape[0], self.groups), dtype=np.int32)
        for g, (cols, cents) in enumerate(zip(self.columns, self.centroids, strict=True)):
            out[:, g] = _assign(x[:, cols], cents)
        return out

    def tokenize(self, wav: np.ndarray) -> np.ndarray:
        """Tokens of a 16-kHz mono recording.

        Parameters
        ----------
        wav : np.ndarray, shape (S,)
            Float audio at 16 kHz.

        Returns
        -------
        np.ndarray, shape (S // 160, groups), int32
            Entry of each group for each 10-ms frame, in ``0 .. entries-1``.
        """
        return self.tokenize_features(frame_features(wav))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays that rebuild this tokenizer exactly (for HDF5; never pickled)."""
        arrays: dict[str, np.ndarray] = {
            "format": np.array(1, dtype=np.int64),
            "sample_rate": np.array(SAMPLE_RATE, dtype=np.int64),
            "hop_length": np.array(HOP_LENGTH, dtype=np.int64),
            "groups": np.array(self.groups, dtype=np.int64),
            "mean": self.mean.copy(),
            "std": self.std.copy(),
        }
        for g in range(self.groups):
            arrays[f"centroids_{g}"] = self.centroids[g].copy()
            arrays[f"columns_{g}"] = self.columns[g].copy()
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> KMeansAudioTokenizer:
        """Rebuild a tokenizer from :meth:`to_arrays` output.

        Raises
        ------
        DatabaseError
            If arrays are missing or describe another feature design.
        """
        with stored_tokenizer_tables():
            fmt = int(np.asarray(arrays["format"]))
            groups = int(np.asarray(arrays["groups"]))
            rate = int(np.asarray(arrays["sample_rate"])), int(np.asarray(arrays["hop_length"]))
            if fmt != 1 or rate != (SAMPLE_RATE, HOP_LENGTH):
                raise DatabaseError(
                    f"audio tokenizer format {fmt} at {rate[0]} Hz / hop {rate[1]} is not "
                    f"readable by this version (format 1, {SAMPLE_RATE} Hz / hop {HOP_LENGTH})",
                    hint="rebuild the database with this version's qpg build-db",
                )
            return cls(
                mean=np.asarray(arrays["mean"]),
                std=np.asarray(arrays["std"]),
                centroids=[np.asarray(arrays[f"centroids_{g}"]) for g in range(groups)],
                columns=[np.asarray(arrays[f"columns_{g}"]) for g in range(groups)],
            )

    @classmethod
    def fit(cls, wavs: Iterable[np.ndarray], **options: int) -> KMeansAudioTokenizer:
        """Learn the tokenizer from recordings, streaming: :meth:`fit_features` of their
        :func:`frame_features`.

        Parameters
        ----------
        wavs : iterable of np.ndarray, shapes (S_i,)
            16-kHz mono recordings (e.g. a generator reading one take at a time).
        **options
            ``entries``, ``groups``, ``seed``, ``max_frames``: see :meth:`fit_features`.
        """
        return cls.fit_features((frame_features(wav) for wav in wavs), **options)

    @classmethod
    def fit_features(
        cls,
        features: Iterable[np.ndarray],
        *,
        entries: int = ENTRIES,
        groups: int = GROUPS,
        seed: int = 0,
        max_frames: int = 200_000,
    ) -> KMeansAudioTokenizer:
        """Learn the tokenizer from the recordings' :func:`frame_features`, streaming.

        Each recording's features are used and dropped: the standardisation uses exact running
        sums over every frame, and k-means runs on a uniform reservoir sample of at most
        ``max_frames`` frames, so memory does not grow with the corpus.

        Parameters
        ----------
        features : iterable of np.ndarray, shapes (T_i, F)
            Frame features of each recording (e.g. a generator computing one take at a time).
        entries : int
            Codebook size per group (320, as vq-wav2vec).
        groups : int
            Number of groups; the feature design defines 2 (envelope, prosody).
        seed : int
            Seeds the reservoir sample and k-means: the same audio and seed give the same tokenizer.
        max_frames : int
            Reservoir size (frames of 10 ms) for k-means.

        Raises
        ------
        CorpusError
            If the recordings hold fewer frames than ``entries``.
        """
        if groups != len(GROUP_COLUMNS):
            raise ValueError(f"this feature design has {len(GROUP_COLUMNS)} groups, not {groups}")
        if entries < 2:
            raise ValueError("entries must be at least 2")
        if max_frames < entries:
            raise ValueError("max_frames must be at least entries")
        rng = np.random.default_rng(seed)
        n_feat = len(FEATURE_NAMES)
        reservoir = np.empty((max_frames, n_feat), dtype=np.float32)
        seen = 0
        total = np.zeros(n_feat)
        total_sq = np.zeros(n_feat)
        for x in features:
            x = np.asarray(x, dtype=np.float32)
            if x.shape[0] == 0:
                continue
            total += x.sum(axis=0, dtype=np.float64)
            total_sq += np.square(x, dtype=np.float64).sum(axis=0)
            seen = _reservoir_add(reservoir, seen, x, rng)
        if seen < entries:
            raise CorpusError(
                f"only {seen} audio frames to learn {entries} audio tokens from",
                hint=f"the corpus needs at least {entries / TOKEN_RATE:.1f} s of audio",
            )
        mean = total / seen
        std = np.sqrt(np.maximum(total_sq / seen - mean**2, 0.0))
        std = np.where(std > 1e-6, std, 1.0)  # constant columns carry no information
        sample = (reservoir[: min(seen, max_frames)] - mean) / std
        centroids = [
            _kmeans(sample[:, list(cols)], entries=entries, seed=seed + g)
            for g, cols in enumerate(GROUP_COLUMNS)
        ]
        return cls(mean=mean, std=std, centroids=centroids, columns=GROUP_COLUMNS)


def _reservoir_add(
    reservoir: np.ndarray, seen: int, x: np.ndarray, rng: np.random.Generator
) -> int:
    """Algorithm R over a batch of frames; returns the new count of frames seen."""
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


def _kmeans(x: np.ndarray, *, entries: int, seed: int) -> np.ndarray:
    """k-means codebook of ``x`` (N, F) -> (entries, F) float32, deterministic for a seed.

    Mini-batch k-means rather than Lloyd's: its updates run in parallel over clusters, each
    cluster summed by one thread in sample order, so the codebook is a pure function of the data
    and ``random_state``; scikit-learn's Lloyd iterations add per-thread partial sums in the
    order the threads finish, which can change the last bits between runs. On one thread it
    fits 200 000 frames × 320 entries with 3 restarts in ≈3 s; OpenMP threads made the same fit
    several times slower on a busy 2-core machine (many small steps, each a synchronisation)
    and give identical centroids, so it runs on one.
    """
    import warnings

    from sklearn.cluster import MiniBatchKMeans
    from sklearn.exceptions import ConvergenceWarning
    from threadpoolctl import threadpool_limits

    km = MiniBatchKMeans(
        n_clusters=entries,
        random_state=seed,
        batch_size=4096,
        n_init=3,
        max_iter=100,
        max_no_improvement=20,
    )
    with warnings.catch_warnings(), threadpool_limits(limits=1):
        # few distinct frames (e.g. long digital silence) leave duplicate centroids: harmless,
        # the nearest-centroid rule then always picks the lowest index
        warnings.simplefilter("ignore", ConvergenceWarning)
        km.fit(x.astype(np.float64))
    return km.cluster_centers_.astype(np.float32)


def tokenizer_kinds() -> dict[str, type]:
    """Every tokenizer kind this version reads, by its ``name`` (a database's config)."""
    from .stroke_tokens import StrokeAudioTokenizer  # it builds on this module's features

    return {cls.name: cls for cls in (KMeansAudioTokenizer, StrokeAudioTokenizer)}


def tokenizer_from_arrays(name: str, arrays: dict[str, np.ndarray]) -> AudioTokenizer:
    """Rebuild a stored tokenizer of kind ``name`` (a database's config) from its arrays.

    Raises
    ------
    DatabaseError
        For an unknown tokenizer kind.
    """
    kinds = tokenizer_kinds()
    try:
        kind = kinds[name]
    except KeyError:
        raise DatabaseError(
            f"audio tokenizer {name!r} is unknown to this version (knows {sorted(kinds)})",
            hint="rebuild the database with this version's qpg build-db",
        ) from None
    return kind.from_arrays(arrays)


# Per-code windows ------------------------------------------------------------------------------


def pad_symbol(entries: int = ENTRIES) -> int:
    """The padding symbol ``entries²``, one past the largest real symbol ``entries² - 1``."""
    return entries * entries


PAD_SYMBOL = pad_symbol(ENTRIES)


def code_token(q: np.ndarray | int) -> np.ndarray | int:
    """First token frame of code ``q``: ``(q · 40) // 3`` (integer arithmetic, no drift)."""
    if isinstance(q, int | np.integer):
        return (int(q) * TOKENS_PER_CODE_NUM) // TOKENS_PER_CODE_DEN
    return (np.asarray(q, dtype=np.int64) * TOKENS_PER_CODE_NUM) // TOKENS_PER_CODE_DEN


def window_offsets(span: int = 5) -> np.ndarray:
    """Token offsets of a window: ``±(i · 40) // 3`` for ``i = 0..span``, shape (2·span+1,)."""
    half = (np.arange(1, span + 1) * TOKENS_PER_CODE_NUM) // TOKENS_PER_CODE_DEN
    return np.concatenate([-half[::-1], [0], half]).astype(np.int64)


def audio_windows(
    tokens: np.ndarray, *, n_codes: int, entries: int = ENTRIES, span: int = 5
) -> np.ndarray:
    """Sparse token windows around the start of every code of a recording.

    The window of code ``q`` holds the symbols ``g0 · entries + g1`` at token frames
    ``(q·40)//3 + o`` for the offsets of :func:`window_offsets` (one per code length, ±span codes),
    read from the continuous recording. Frames outside the recording (before its start, after its
    end) get :func:`pad_symbol`, which no real token pair produces. The database and the query
    side both use this function.

    Parameters
    ----------
    tokens : np.ndarray, shape (T, 2)
        Tokens of one whole recording, values in ``0 .. entries-1``.
    n_codes : int
        Number of codes of the recording (windows returned); may reach past the audio's end.
    entries : int
        Entries per group.
    span : int
        Window half-width in codes (5 gives 11 symbols).

    Returns
    -------
    np.ndarray, shape (n_codes, 2·span + 1), int32
    """
    tokens = np.asarray(tokens)
    if tokens.ndim != 2 or tokens.shape[1] != 2:
        raise ValueError(f"tokens must have shape (T, 2), got {tokens.shape}")
    if n_codes < 0:
        raise ValueError("n_codes must be non-negative")
    if tokens.size and (tokens.min() < 0 or tokens.max() >= entries):
        raise ValueError(f"token values must lie in 0..{entries - 1}")
    symbols = tokens[:, 0].astype(np.int64) * entries + tokens[:, 1].astype(np.int64)
    frames = code_token(np.arange(n_codes, dtype=np.int64))[:, None] + window_offsets(span)[None]
    inside = (frames >= 0) & (frames < symbols.shape[0])
    out = np.full(frames.shape, pad_symbol(entries), dtype=np.int64)
    out[inside] = symbols[frames[inside]]
    return out.astype(np.int32)


def windows_to_strings(windows: np.ndarray) -> list[str]:
    """One string per window for rapidfuzz: symbol ``s`` becomes ``chr(s + 0x10000)``.

    Edit distances between the strings equal those between the integer sequences (one character
    per symbol); the offset keeps every character outside the UTF-16 surrogate range.

    Parameters
    ----------
    windows : np.ndarray, shape (N, W)
        Non-negative symbols up to ``0x10FFFF - 0x10000``.

    Returns
    -------
    list of str, length N
    """
    windows = np.asarray(windows)
    if windows.ndim != 2:
        raise ValueError(f"windows must have shape (N, W), got {windows.shape}")
    if windows.size and (windows.min() < 0 or windows.max() > 0x10FFFF - CHAR_BASE):
        raise ValueError("window symbols must lie in 0..0xFFFFF")
    codes = (windows.astype(np.uint32) + CHAR_BASE).astype("<u4")
    # one UTF-32 decode of the whole table is far faster than chr() per symbol
    width = windows.shape[1]
    text = codes.tobytes().decode("utf-32-le")
    return [text[i * width : (i + 1) * width] for i in range(windows.shape[0])]


def windows_pack(windows: np.ndarray) -> bool:
    """Whether every window of ``windows`` (N, W) packs into one int64: ``base ** W < 2 ** 63``
    with ``base`` one past the largest symbol (at most 52 symbols for 11-symbol windows).

    Then the search compares each distinct window once
    (:attr:`qpg_cli.search.SearchTables.distinct_windows`) and needs no symbol index.
    """
    windows = np.asarray(windows)
    return (int(windows.max(initial=0)) + 1) ** windows.shape[1] < 2**63
