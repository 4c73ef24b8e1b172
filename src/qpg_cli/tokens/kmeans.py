"""The k-means audio tokenizer: vq-wav2vec's shape (2 groups × 320 entries, 100 Hz), learnt offline.

QPGesture describes speech by vq-wav2vec tokens: two groups of 320 entries per 10-ms frame, a
frame's symbol being ``g0 · 320 + g1``. Those weights cannot be had offline, so this tokenizer
learns codebooks of the same shape from the corpus audio (``qpg build-db --audio-tokens kmeans``;
the default is :mod:`qpg_cli.tokens.stroke`). It quantises the two views of each frame's
:func:`~qpg_cli.tokens.frames.frame_features`: group 0 the spectral envelope, group 1 the
excitation and prosody. This split, and tokens of single 10-ms frames (as vq-wav2vec's) rather
than features pooled over a code length, were chosen by measurement (docs/history.md §3; the
design is docs/method.md §3.3).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable
from typing import ClassVar

import numpy as np

from ..blas import one_blas_thread
from ..constants import HOP_LENGTH, SAMPLE_RATE, TOKEN_RATE
from ..errors import CorpusError, DatabaseError
from .frames import FEATURE_NAMES, GROUP_COLUMNS, frame_features, reservoir_add
from .stored import stored_tokenizer_tables
from .windows import ENTRIES, GROUPS


def _assign(x: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """Index of the nearest centroid (lowest index among exact ties), (T, F) -> (T,) int32.

    The product runs on one BLAS thread: a near-tie decided in the last bits must not depend on
    the machine's thread count (:mod:`qpg_cli.blas`)."""
    c = centroids.astype(np.float64)
    c2 = np.einsum("ij,ij->i", c, c)
    out = np.empty(x.shape[0], dtype=np.int32)
    with one_blas_thread():
        for lo in range(0, x.shape[0], 8192):
            xb = x[lo : lo + 8192].astype(np.float64)
            out[lo : lo + 8192] = np.argmin(c2[None, :] - 2.0 * xb @ c.T, axis=1)
    return out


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
            seen = reservoir_add(reservoir, seen, x, rng)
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
    # scikit-learn is slow to import: only a k-means build loads it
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
