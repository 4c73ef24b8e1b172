"""Audio tokens that hear where gesture strokes fall: a prosody classifier taught by the motion.

The matcher compares audio only through symbol *equality* (an edit distance over 11 sparse
tokens, docs/method.md §3.5), so a token helps gesture timing only if equal tokens mean "a stroke
is likely here" on both sides. This tokenizer learns that from the database's own takes, where
audio and motion are aligned: a classifier with one hidden layer of 64 ReLU units classifies
each 10-ms frame's prosody in a ±200 ms context (:func:`prosody_context`) as pause, word, or word
within 100 ms of a hand-speed peak (:func:`stroke_labels`, :func:`hand_speed_peaks`). Group 0 of a
token is 1 in speech and 0 in pauses; group 1 grades the stroke probability in speech into 3
levels (below 0.3, below 0.6, above). So ``entries = 3`` and a window symbol is one of 4 values
(plus padding). It is the default because the unsupervised
:class:`~qpg_cli.tokens.kmeans.KMeansAudioTokenizer` did not improve stroke timing on the
demo corpus and this one did: the design is docs/method.md §3.2, the measurements behind it are
in docs/history.md §1–§2.

On a corpus where gestures follow no audible cue, the classifier can only learn speech against
pauses, and the tokens degrade to that; the build reports how many frames each level got.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from ..blas import one_blas_thread
from ..constants import SAMPLE_RATE, TOKEN_RATE
from ..errors import CorpusError, DatabaseError
from .dsp import running_max, running_mean, running_percentile
from .frames import FEATURE_NAMES, FLOOR_DB, GROUP_COLUMNS, frame_features, reservoir_add
from .stored import stored_tokenizer_tables

if TYPE_CHECKING:
    from ..models.training import ProgressFn

__all__ = [
    "CONTEXT_OFFSETS",
    "StrokeAudioTokenizer",
    "energy_speech",
    "hand_speed_peaks",
    "prosody_context",
    "stroke_labels",
    "stroke_targets",
    "words_speech",
]

_PROSODY = list(GROUP_COLUMNS[1])  # energy, pitch, their deltas, voicing, flatness
_ENERGY = FEATURE_NAMES.index("energy")
_PITCH = FEATURE_NAMES.index("pitch")
#: Frame offsets (10 ms each) at which the per-frame prosody is stacked: ±200 ms every 50 ms.
CONTEXT_OFFSETS: tuple[int, ...] = tuple(range(-20, 21, 5))
#: Width of a :func:`prosody_context` row: 6 prosody columns and 4 local contrasts per offset.
CONTEXT_WIDTH = 10 * len(CONTEXT_OFFSETS)
_ENERGY_REACH = 101  # frames: ±0.5 s
_PITCH_REACH = 201  # frames: ±1 s
#: Stroke-probability levels that separate group 1's entries (below 0.3, below 0.6, above).
LEVELS: tuple[float, ...] = (0.3, 0.6)
PEAK_PERCENTILE = 75.0
PEAK_REACH_S = 0.1
CLASSES = 3  # pause, word, word near a stroke
WEIGHT_NAMES = ("hidden_weight", "hidden_bias", "out_weight", "out_bias")


def prosody_context(features: np.ndarray) -> np.ndarray:
    """The classifier's input: per-frame prosody and local contrasts, stacked over ±200 ms.

    Parameters
    ----------
    features : np.ndarray, shape (T, len(FEATURE_NAMES))
        A recording's :func:`~qpg_cli.tokens.frames.frame_features`.

    Returns
    -------
    np.ndarray, shape (T, 10 · len(CONTEXT_OFFSETS)), float32
        Offsets past either end repeat the first or last frame.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != len(FEATURE_NAMES):
        raise ValueError(f"features must have shape (T, {len(FEATURE_NAMES)}), got {f.shape}")
    n = f.shape[0]
    if n == 0:
        return np.zeros((0, CONTEXT_WIDTH), dtype=np.float32)
    energy, pitch = f[:, _ENERGY], f[:, _PITCH]
    local = np.column_stack(
        [
            energy - running_max(energy, _ENERGY_REACH),
            energy - running_mean(energy, _ENERGY_REACH),
            pitch - running_percentile(pitch, 10, _PITCH_REACH),
            pitch - running_mean(pitch, _PITCH_REACH),
        ]
    )
    x = np.column_stack([f[:, _PROSODY], local])
    rows = np.arange(n)
    return np.column_stack([x[np.clip(rows + o, 0, n - 1)] for o in CONTEXT_OFFSETS]).astype(
        np.float32
    )


def hand_speed_peaks(
    speed: np.ndarray, *, fps: float, percentile: float = PEAK_PERCENTILE
) -> np.ndarray:
    """Times of a take's strokes: local maxima of the hand speed above its ``percentile``.

    Parameters
    ----------
    speed : np.ndarray, shape (N,)
        Speed of the faster wrist per motion frame (any unit).
    fps : float
        Frame rate of ``speed``; sample ``i`` is taken at ``(i + 0.5) / fps`` (a difference of
        frames ``i`` and ``i + 1``).

    Returns
    -------
    np.ndarray, shape (P,), float64
        Peak times in seconds, ascending.
    """
    speed = np.asarray(speed, dtype=np.float64)
    if speed.size < 3:
        return np.zeros(0)
    inner = speed[1:-1]
    level = np.percentile(speed, percentile)
    peak = (inner > speed[:-2]) & (inner >= speed[2:]) & (inner > level)
    return (np.flatnonzero(peak) + 1.5) / fps


def stroke_labels(
    n_tokens: int, *, speech: np.ndarray, peaks: np.ndarray, reach: float = PEAK_REACH_S
) -> np.ndarray:
    """Training targets per token frame: 0 pause, 1 speech, 2 speech within ``reach`` of a stroke.

    Parameters
    ----------
    n_tokens : int
        Frames of 10 ms; frame ``t`` is at ``t / 100`` s.
    speech : np.ndarray, shape (n_tokens,), bool
        Whether each frame lies inside a word.
    peaks : np.ndarray, shape (P,)
        Stroke times in seconds (:func:`hand_speed_peaks`).

    Returns
    -------
    np.ndarray, shape (n_tokens,), int64
    """
    speech = np.asarray(speech, dtype=bool)
    if speech.shape != (n_tokens,):
        raise ValueError(f"speech must have shape ({n_tokens},), got {speech.shape}")
    labels = speech.astype(np.int64)
    near = np.zeros(n_tokens, dtype=bool)
    t = np.arange(n_tokens) / TOKEN_RATE
    for lo, hi in zip(
        np.searchsorted(t, np.asarray(peaks) - reach, side="left"),
        np.searchsorted(t, np.asarray(peaks) + reach, side="right"),
        strict=True,
    ):
        near[lo:hi] = True
    labels[near & speech] = 2
    return labels


def words_speech(words: Iterable, n_tokens: int) -> np.ndarray:
    """Token frames inside any of the timed ``words`` (objects with ``start`` and ``end``)."""
    t = np.arange(n_tokens) / TOKEN_RATE
    inside = np.zeros(n_tokens, dtype=bool)
    for w in words:
        lo, hi = np.searchsorted(t, [w.start, w.end], side="left")
        inside[lo:hi] = True
    return inside


def energy_speech(features: np.ndarray, *, above_floor_db: float = 20.0) -> np.ndarray:
    """Speech frames of a recording without a timed transcript: energy over the floor by 20 dB.

    The energy column is relative to the recording's loud level and floored at −60 dB, so this
    is "within 40 dB of the loud level"; used only to label takes that have no word times.
    """
    return np.asarray(features)[:, _ENERGY] > FLOOR_DB + above_floor_db


def stroke_targets(
    features: np.ndarray,
    *,
    hand_speed: np.ndarray,
    fps: float,
    words: Iterable | None = None,
) -> np.ndarray:
    """A take's training targets, shape (T,): :func:`stroke_labels` of its frame features.

    Speech is inside its timed ``words`` (:func:`words_speech`), or without them the audio
    level's rule (:func:`energy_speech`); strokes are the :func:`hand_speed_peaks` of its
    ``hand_speed`` (N,) at ``fps`` (see :func:`qpg_cli.features.hand_speed`).
    """
    n = len(features)
    speech = energy_speech(features) if words is None else words_speech(words, n)
    return stroke_labels(n, speech=speech, peaks=hand_speed_peaks(hand_speed, fps=fps))


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=1, keepdims=True)


class StrokeAudioTokenizer:
    """Audio tokenizer from a stroke classifier (see the module docstring).

    Build it with :meth:`fit` (torch, :mod:`.stroke_training`); persist it with
    :meth:`to_arrays` / :meth:`from_arrays`. Inference is plain numpy in float64 on one BLAS
    thread, so tokens do not depend on the machine's core count, and matching never imports
    torch.

    Parameters
    ----------
    mean, std : np.ndarray, shape (I,)
        Standardisation of :func:`prosody_context` over the training frames.
    weights : sequence of 4 np.ndarray
        Hidden weight (H, I), hidden bias (H,), output weight (3, H), output bias (3,).
    levels : sequence of float
        Increasing stroke-probability thresholds between group 1's entries.
    """

    name: ClassVar[str] = "stroke-prosody-v1"
    rate: ClassVar[int] = TOKEN_RATE
    groups: ClassVar[int] = 2

    def __init__(
        self,
        *,
        mean: np.ndarray,
        std: np.ndarray,
        weights: Sequence[np.ndarray],
        levels: Sequence[float] = LEVELS,
    ) -> None:
        self.mean = np.asarray(mean, dtype=np.float64)
        self.std = np.asarray(std, dtype=np.float64)
        if len(weights) != 4:
            raise ValueError("need 4 weight arrays: hidden weight and bias, output weight and bias")
        self.weights = [np.asarray(w, dtype=np.float64) for w in weights]
        w1, b1, w2, b2 = self.weights
        if self.mean.shape != (CONTEXT_WIDTH,) or self.std.shape != (CONTEXT_WIDTH,):
            raise ValueError(f"mean/std must have shape ({CONTEXT_WIDTH},)")
        if w1.ndim != 2 or w1.shape[1] != CONTEXT_WIDTH or b1.shape != (w1.shape[0],):
            raise ValueError("hidden layer weights do not match the context width")
        if w2.shape != (CLASSES, w1.shape[0]) or b2.shape != (CLASSES,):
            raise ValueError("output layer weights do not match the hidden layer")
        self.levels = np.asarray(levels, dtype=np.float64)
        if self.levels.ndim != 1 or np.any(np.diff(self.levels) <= 0):
            raise ValueError("levels must be increasing")
        self.entries = max(2, len(self.levels) + 1)

    def probabilities(self, features: np.ndarray) -> np.ndarray:
        """P(pause), P(word), P(word near a stroke) per frame, shape (T, 3), from frame features."""
        x = (prosody_context(features).astype(np.float64) - self.mean) / self.std
        w1, b1, w2, b2 = self.weights
        with one_blas_thread():
            return _softmax(np.maximum(x @ w1.T + b1, 0.0) @ w2.T + b2)

    def tokenize_features(self, features: np.ndarray) -> np.ndarray:
        """Tokens from a recording's :func:`frame_features` (T, F): what :meth:`tokenize` gives."""
        p = self.probabilities(features)
        speech = p[:, 0] < 0.5
        level = np.searchsorted(self.levels, p[:, 2], side="right")
        return np.column_stack([speech, np.where(speech, level, 0)]).astype(np.int32)

    def tokenize(self, wav: np.ndarray) -> np.ndarray:
        """Tokens of a 16-kHz mono recording ``(S,)``, shape ``(S // 160, 2)``, int32.

        Group 0 is 1 in speech, 0 in pauses; group 1 is the stroke level in speech (0 in pauses).
        """
        return self.tokenize_features(frame_features(wav, sr=SAMPLE_RATE))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays that rebuild this tokenizer exactly (for HDF5; never pickled)."""
        arrays = {
            "format": np.array(1, dtype=np.int64),
            "context_offsets": np.asarray(CONTEXT_OFFSETS, dtype=np.int64),
            "mean": self.mean.copy(),
            "std": self.std.copy(),
            "levels": self.levels.copy(),
        }
        for name, w in zip(WEIGHT_NAMES, self.weights, strict=True):
            arrays[name] = w.copy()
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> StrokeAudioTokenizer:
        """Rebuild a tokenizer from :meth:`to_arrays` output.

        Raises
        ------
        DatabaseError
            If arrays are missing or describe another design.
        """
        with stored_tokenizer_tables():
            fmt = int(np.asarray(arrays["format"]))
            offsets = tuple(int(o) for o in np.asarray(arrays["context_offsets"]))
            if fmt != 1 or offsets != CONTEXT_OFFSETS:
                raise DatabaseError(
                    f"stroke tokenizer format {fmt} with context {offsets} is not readable by "
                    "this version",
                    hint="rebuild the database with this version's qpg build-db",
                )
            return cls(
                mean=arrays["mean"],
                std=arrays["std"],
                weights=[np.asarray(arrays[k]) for k in WEIGHT_NAMES],
                levels=np.asarray(arrays["levels"]),
            )

    @classmethod
    def fit(
        cls,
        takes: Iterable[tuple[np.ndarray, np.ndarray]],
        *,
        hidden: int = 64,
        epochs: int = 40,
        batch_size: int = 256,
        lr: float = 1e-3,
        weight_decay: float = 1e-4,
        max_frames: int = 400_000,
        seed: int = 0,
        progress: ProgressFn | None = None,
        log: Callable[[str], None] | None = None,
    ) -> StrokeAudioTokenizer:
        """Learn the classifier from training takes.

        Parameters
        ----------
        takes : iterable of (features, labels)
            Per take, its :func:`frame_features` ``(T, F)`` and :func:`stroke_targets` ``(T,)``.
        max_frames : int
            Frames kept for training, a uniform sample of every take's frames beyond that (the
            contexts of 400 000 frames take 144 MB).
        seed : int
            Seeds the frame sample, the initial weights and the batch order.

        Raises
        ------
        CorpusError
            If the takes hold no speech frame, or no pause frame.
        """
        rng = np.random.default_rng(seed)
        # one row per frame: its context, then its label
        reservoir = np.empty((max_frames, CONTEXT_WIDTH + 1), dtype=np.float32)
        seen = 0
        for features, labels in takes:
            ctx = prosody_context(features)
            labels = np.asarray(labels)
            if labels.shape != (ctx.shape[0],):
                raise ValueError("labels must have one entry per feature frame")
            seen = reservoir_add(reservoir, seen, np.column_stack([ctx, labels]), rng)
        data = reservoir[: min(seen, max_frames)]
        x, y = data[:, :-1].astype(np.float64), data[:, -1].astype(np.int64)
        counts = np.bincount(y, minlength=CLASSES)
        if counts[0] == 0 or counts[1:].sum() == 0:
            raise CorpusError(
                f"the training audio has {counts[0]} pause and {counts[1:].sum()} speech frames: "
                "the stroke tokenizer needs both",
                hint="check the transcripts' word times, or build with --audio-tokens kmeans",
            )
        mean = x.mean(axis=0)
        std = x.std(axis=0)
        std = np.where(std > 1e-6, std, 1.0)
        # torch only here, for training: tokenizing never imports it
        from .stroke_training import train_stroke_net

        weights = train_stroke_net(
            (x - mean) / std,
            y,
            classes=CLASSES,
            hidden=hidden,
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            weight_decay=weight_decay,
            seed=seed,
            progress=progress,
            log=log,
        )
        return cls(mean=mean, std=std, weights=weights)
