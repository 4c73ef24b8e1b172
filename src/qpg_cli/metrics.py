"""Objective gesture metrics: FGD (feature and raw), speed-histogram Hellinger distance,
beat alignment with a shuffled-time baseline, L1 diversity, jerk and acceleration, and for the
whole skeleton the hands' rotation speeds, the moving channels and the jerk at transitions.

Pure math on arrays: nothing here reads or writes files. Motion is given as joint positions of
shape ``(T, J, 3)`` in cm at ``fps`` frames per second (hip-centric, the 15 upper-body joints,
as made by :func:`qpg_cli.features.joint_positions`). Everything is computed in float64.

The definitions, defaults and their sources are those of the GENEA numerical evaluations (FGD,
Hellinger, jerk) and of EMAGE's "BC" beat consistency, with the known bugs of those references
fixed (see the notes of each function).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.signal import argrelextrema

from .errors import AudioError, InputError
from .rotations import rotation_angle

__all__ = [
    "audio_onsets",
    "beat_align",
    "beat_align_null",
    "beat_align_z",
    "boundary_jerk",
    "channel_moments",
    "clip_windows",
    "frechet_distance",
    "hellinger_distance",
    "jerk_and_acceleration",
    "jerk_magnitude",
    "joint_mean_speed",
    "l1_diversity",
    "moving_channels",
    "pose_stats",
    "rotation_speed",
    "rotation_speed_histogram",
    "speed_histogram",
]

Positions = ArrayLike
PositionsList = Sequence[ArrayLike] | NDArray[np.floating]


# --------------------------------------------------------------------------------------------
# input checks


def _as_positions(positions: ArrayLike, *, min_frames: int = 1, what: str = "motion") -> NDArray:
    """Return ``positions`` as a float64 ``(T, J, 3)`` array, checked."""
    x = np.asarray(positions, dtype=np.float64)
    if x.ndim != 3 or x.shape[2] != 3 or x.shape[1] < 1:
        raise ValueError(f"{what}: expected joint positions of shape (T, J, 3), got {x.shape}")
    if x.shape[0] < min_frames:
        raise InputError(
            f"{what} has {x.shape[0]} frames, this metric needs at least {min_frames}",
            hint="use a longer recording",
        )
    if not np.isfinite(x).all():
        raise InputError(f"{what} contains non-finite joint positions (NaN or inf)")
    return x


def _as_positions_list(
    positions_list: PositionsList, *, min_frames: int = 1, what: str = "motion"
) -> list[NDArray]:
    """Accept one ``(T, J, 3)`` array or a sequence of them; all must share ``J``."""
    if isinstance(positions_list, np.ndarray) and positions_list.ndim == 3:
        items = [positions_list]
    else:
        items = list(positions_list)
    if not items:
        raise InputError(f"{what}: no sequences given")
    out = [
        _as_positions(p, min_frames=min_frames, what=f"{what} sequence {i}")
        for i, p in enumerate(items)
    ]
    joints = {p.shape[1] for p in out}
    if len(joints) > 1:
        raise ValueError(f"{what}: sequences have different joint counts {sorted(joints)}")
    return out


# --------------------------------------------------------------------------------------------
# FGD


def frechet_distance(a: ArrayLike, b: ArrayLike) -> float:
    """Fréchet distance between Gaussians fitted to two sets of vectors.

    ``FD = ‖μa − μb‖² + tr Σa + tr Σb − 2 tr (Σa Σb)^{1/2}``, the squared 2-Wasserstein distance
    of the two fitted Gaussians (FGD when the vectors are gesture clips or their latents).

    Parameters
    ----------
    a : array_like, shape (N, D)
        First set (e.g. generated clips), one vector per row.
    b : array_like, shape (M, D)
        Second set (e.g. ground-truth clips).

    Returns
    -------
    float
        The distance. It is reported as computed: identical sets give 0 up to rounding, which can
        be a tiny negative number (about −1e-12 relative to the traces); clamp for display.

    Notes
    -----
    Covariances are ``np.cov(·, rowvar=False)`` (normalised by N−1), in float64.
    ``scipy.linalg.sqrtm`` is never used: its result can be complex or non-finite (SciPy
    1.11–1.12) and its ``disp`` argument is gone in SciPy ≥ 1.18. The trace of the square root
    is computed from symmetric eigendecompositions instead, real by construction:

    * ``min(N, M) > D``: ``tr (Σa Σb)^{1/2} = Σ_k sqrt(λ_k)`` with ``λ_k`` the eigenvalues of the
      symmetric PSD matrix ``Σa^{1/2} Σb Σa^{1/2}``; ``Σa^{1/2}`` comes from ``eigh(Σa)``;
      eigenvalues are clipped at 0 in both steps.
    * ``min(N, M) ≤ D`` (raw-space FGD, where a covariance has rank ≤ N−1 < D): the same trace
      equals the sum of singular values of ``Ã B̃ᵀ / sqrt((N−1)(M−1))`` with ``Ã, B̃`` the
      centred data. This costs O(N·M·D) instead of O(D³) and, unlike the D×D route, does not
      square small eigenvalues, so rank deficiency adds no rounding noise.

    Cost is O(D³) in the first case; do it once per system, not per file.

    Raises
    ------
    InputError
        If either set has fewer than 2 vectors (no covariance) or non-finite values.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"expected (N, D) and (M, D) arrays, got {a.shape} and {b.shape}")
    for name, x in (("first", a), ("second", b)):
        if x.shape[0] < 2:
            raise InputError(
                f"the {name} set has {x.shape[0]} clip(s); a Fréchet distance needs at least 2",
                hint="use longer motion or a shorter clip length",
            )
        if not np.isfinite(x).all():
            raise InputError(f"the {name} set contains non-finite values (NaN or inf)")
    n, m, d = a.shape[0], b.shape[0], a.shape[1]
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    ca, cb = a - mu_a, b - mu_b
    tr_a = float(np.einsum("ij,ij->", ca, ca)) / (n - 1)
    tr_b = float(np.einsum("ij,ij->", cb, cb)) / (m - 1)
    if min(n, m) <= d:
        cross = (ca @ cb.T) / math.sqrt((n - 1) * (m - 1))
        tr_sqrt = float(np.linalg.svd(cross, compute_uv=False).sum())
    else:
        tr_sqrt = _trace_sqrt_product(np.cov(a, rowvar=False), np.cov(b, rowvar=False))
    diff = mu_a - mu_b
    return float(diff @ diff) + tr_a + tr_b - 2.0 * tr_sqrt


def _trace_sqrt_product(s1: NDArray, s2: NDArray) -> float:
    """``tr (S1 S2)^{1/2}`` for symmetric PSD ``S1, S2`` via ``eigvalsh(S1^{1/2} S2 S1^{1/2})``."""
    s1 = np.atleast_2d(s1)
    s2 = np.atleast_2d(s2)
    w, v = np.linalg.eigh(s1)
    root1 = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
    inner = root1 @ s2 @ root1
    inner = 0.5 * (inner + inner.T)  # exact symmetry so that eigvalsh sees what we mean
    lam = np.linalg.eigvalsh(inner)
    return float(np.sqrt(np.clip(lam, 0.0, None)).sum())


def pose_stats(
    positions_list: PositionsList, *, min_std: float = 1e-8
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-dimension mean and standard deviation of poses, for z-scoring FGD clips.

    Compute these once on the reference (autoencoder training) motion and use them for both the
    ground truth and every system, so both sides see the same normalisation.

    Parameters
    ----------
    positions_list : sequence of array_like, each (T_i, J, 3), or one (T, J, 3) array
        Motion in cm; all frames of all sequences are pooled.
    min_std : float
        Floor for the standard deviation, so that a constant dimension (e.g. a hip-centric
        root) does not divide by zero.

    Returns
    -------
    mean, std : ndarray, shape (3·J,)
        In the flattened pose order ``(j0x, j0y, j0z, j1x, …)`` used by :func:`clip_windows`.
    """
    seqs = _as_positions_list(positions_list, what="pose statistics")
    flat = np.concatenate([p.reshape(p.shape[0], -1) for p in seqs], axis=0)
    mean = flat.mean(axis=0)
    std = np.maximum(flat.std(axis=0), float(min_std))
    return mean, std


def clip_windows(
    positions_list: PositionsList,
    *,
    length: int = 60,
    stride: int = 30,
    mean: ArrayLike | None = None,
    std: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Cut motion into fixed-length clips, the samples of FGD (raw and feature space).

    Both FGD variants take their clips from this one function, so they always use the same
    windows; raw-space FGD is the Fréchet distance of these rows, feature-space FGD that of
    their autoencoder latents (reshape to ``(N, length, 3·J)`` for the encoder).

    Parameters
    ----------
    positions_list : sequence of array_like, each (T_i, J, 3), or one (T, J, 3) array
        Motion in cm. Trim a generated sequence to its ground-truth length first so that both
        get the same window starts.
    length : int
        Clip length L in frames (60 = 1 s at BEAT's 60 fps).
    stride : int
        Frames between window starts (GENEA uses L/2).
    mean, std : array_like, shape (3·J,), optional
        z-score each frame as ``(x − mean) / std`` (from :func:`pose_stats` of the reference
        motion). Both or neither.

    Returns
    -------
    ndarray, shape (N, length·3·J)
        One flattened clip per row, frame-major: ``row.reshape(length, 3·J)`` is the clip.
        Sequences contribute in order, windows in time order.

    Notes
    -----
    Window starts are GENEA's ``range(0, T − L, stride)`` (genea_numerical_evaluations
    ``FGD/train_AE.py``), kept for comparability with published FGD values: the window that
    would end exactly at frame T is *not* used, and a sequence of at most L frames gives no
    clip at all.
    """
    length, stride = int(length), int(stride)
    if length < 1 or stride < 1:
        raise ValueError(f"length and stride must be positive, got {length} and {stride}")
    if (mean is None) != (std is None):
        raise ValueError("give both mean and std, or neither")
    seqs = _as_positions_list(positions_list, what="clip windows")
    dim = seqs[0].shape[1] * 3
    if mean is not None:
        mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        std = np.asarray(std, dtype=np.float64).reshape(-1)
        if mean.shape != (dim,) or std.shape != (dim,):
            raise ValueError(f"mean and std must have shape ({dim},)")
        if not (std > 0).all():
            raise ValueError("std must be positive; floor it (pose_stats(min_std=...))")
    rows = []
    for p in seqs:
        flat = p.reshape(p.shape[0], dim)
        if mean is not None:
            flat = (flat - mean) / std
        for start in range(0, flat.shape[0] - length, stride):
            rows.append(flat[start : start + length].reshape(-1))
    if not rows:
        return np.zeros((0, length * dim), dtype=np.float64)
    return np.stack(rows)


# --------------------------------------------------------------------------------------------
# Hellinger distance of speed histograms


def speed_histogram(
    positions: PositionsList,
    *,
    fps: float,
    bin_width: float = 1.0,
    max_speed: float = 49.0,
    clip_overflow: bool = False,
    per_joint: bool = False,
) -> tuple[NDArray[np.float64], float]:
    """Normalised histogram of joint speeds (GENEA 2022 "velocity histogram").

    Speed is ``‖p[t+1, j] − p[t, j]‖ · fps`` in cm/s, per frame and joint, with differences
    taken inside each sequence only.

    Parameters
    ----------
    positions : array_like (T, J, 3), or a sequence of them
        Motion in cm; several sequences (all files of one system) are pooled.
    fps : float
        Frame rate of the motion. The bin edges are in cm/s, so a wrong fps shifts every speed.
    bin_width : float
        Bin width in cm/s.
    max_speed : float
        Top bin edge in cm/s; edges are ``0, w, 2w, …`` up to the first multiple of ``w`` that
        is ≥ ``max_speed`` (``0…49`` for the defaults).
    clip_overflow : bool
        Speeds above the top edge are dropped, as in GENEA (``np.histogram`` semantics), unless
        this is set, in which case they are counted in the last bin.
    per_joint : bool
        ``False`` (default, GENEA-exact): one histogram with all joints pooled (the same as
        the joint-averaged histogram). ``True``: one normalised histogram per joint.

    Returns
    -------
    hist : ndarray, shape (B,) or (J, B)
        Sums to 1 (each row when ``per_joint``); all zeros where no speed fell in range.
    overflow_fraction : float
        Fraction of all speed samples above the top edge (dropped, or folded into the last bin
        with ``clip_overflow``). At 60 fps fast hands can make it non-negligible: report it.
    """
    if fps <= 0 or bin_width <= 0 or max_speed <= 0:
        raise ValueError("fps, bin_width and max_speed must be positive")
    seqs = _as_positions_list(positions, min_frames=2, what="speed histogram")
    speed = np.concatenate(
        [np.linalg.norm(np.diff(p, axis=0), axis=-1) * float(fps) for p in seqs], axis=0
    )  # (sum T_i − 1, J)
    return _normalised_histogram(
        speed,
        bin_width=bin_width,
        max_speed=max_speed,
        clip_overflow=clip_overflow,
        per_joint=per_joint,
    )


def _normalised_histogram(
    speed: NDArray, *, bin_width: float, max_speed: float, clip_overflow: bool, per_joint: bool
) -> tuple[NDArray[np.float64], float]:
    """Histogram of (N, J) speeds on the edges ``0, w, 2w, …`` (see :func:`speed_histogram`)."""
    n_bins = max(1, math.ceil(max_speed / bin_width - 1e-9))
    edges = np.arange(n_bins + 1, dtype=np.float64) * bin_width
    top = edges[-1]
    over = speed > top
    overflow = float(over.mean())
    if clip_overflow:
        speed = np.minimum(speed, top)
    if per_joint:
        hist = np.stack([np.histogram(speed[:, j], bins=edges)[0] for j in range(speed.shape[1])])
    else:
        hist = np.histogram(speed.reshape(-1), bins=edges)[0]
    hist = hist.astype(np.float64)
    total = hist.sum(axis=-1, keepdims=True)
    hist = np.divide(hist, total, out=np.zeros_like(hist), where=total > 0)
    return hist, overflow


def hellinger_distance(p: ArrayLike, q: ArrayLike) -> float:
    """Hellinger distance ``sqrt(1 − Σ_b sqrt(p_b q_b))`` between histograms.

    Parameters
    ----------
    p, q : array_like, shape (B,) or (J, B)
        Histograms (counts or probabilities; each is normalised to sum 1 here). Two-dimensional
        input gives the per-joint-mean variant: the distance of each row pair, averaged over rows
        (the histograms of ``speed_histogram(per_joint=True)``).

    Returns
    -------
    float
        In [0, 1]: 0 for identical histograms, 1 for disjoint supports.

    Raises
    ------
    InputError
        If a histogram is empty (e.g. every speed was above the top edge).
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if p.shape != q.shape or p.ndim not in (1, 2) or p.shape[-1] < 1:
        raise ValueError(
            f"histograms must have equal shape (B,) or (J, B), got {p.shape}, {q.shape}"
        )
    if (p < 0).any() or (q < 0).any() or not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise ValueError("histograms must be finite and non-negative")
    sp, sq = p.sum(axis=-1, keepdims=True), q.sum(axis=-1, keepdims=True)
    if (sp <= 0).any() or (sq <= 0).any():
        raise InputError(
            "a speed histogram is empty: no speed fell inside its bins",
            hint="raise max_speed or use clip_overflow",
        )
    bc = np.sqrt((p / sp) * (q / sq)).sum(axis=-1)
    # 1 − BC can be −1e-16 for identical histograms; clip so sqrt gives 0, not NaN.
    h = np.sqrt(np.clip(1.0 - bc, 0.0, 1.0))
    return float(np.mean(h))


# --------------------------------------------------------------------------------------------
# the hands: rotation speed, moving channels


def rotation_speed(rotations: ArrayLike, *, fps: float) -> NDArray[np.float64]:
    """Angular speed of each joint's local rotation between consecutive frames, in degrees/s.

    The speed of the hands is measured on their local rotations rather than on positions: a
    finger joint moves a few millimetres, and its position speed would mostly be the arm's.

    Parameters
    ----------
    rotations : array_like, shape (T, J, 3, 3)
        Local rotation matrices, at least 2 frames.
    fps : float
        Frame rate.

    Returns
    -------
    ndarray, shape (T − 1, J)
        Row ``i`` is the angle of the rotation from frame ``i`` to ``i + 1``, times ``fps``.
    """
    if fps <= 0:
        raise ValueError("fps must be positive")
    r = np.asarray(rotations, dtype=np.float64)
    if r.ndim != 4 or r.shape[-2:] != (3, 3) or r.shape[0] < 2:
        raise ValueError(f"expected rotations of shape (T >= 2, J, 3, 3), got {r.shape}")
    return rotation_angle(r[1:], r[:-1]) * float(fps)


def rotation_speed_histogram(
    speeds: Sequence[ArrayLike], *, bin_width: float = 2.0, max_speed: float = 300.0
) -> NDArray[np.float64]:
    """Normalised histogram of rotation speeds (:func:`rotation_speed`), all joints pooled.

    Speeds above ``max_speed`` go to the last bin (a hand's fast flicks are part of its motion,
    unlike GENEA's position histogram, which drops them).

    Parameters
    ----------
    speeds : sequence of array_like, each (T_i − 1, J)
        Degrees per second; the sequences are pooled.
    bin_width, max_speed : float
        Bin edges ``0, w, 2w, …`` up to the first multiple of ``w`` at or above ``max_speed``.

    Returns
    -------
    ndarray, shape (B,)
        Sums to 1 (all zeros when there is no speed).
    """
    if bin_width <= 0 or max_speed <= 0:
        raise ValueError("bin_width and max_speed must be positive")
    flat = [np.asarray(s, dtype=np.float64).reshape(-1, 1) for s in speeds]
    pooled = np.concatenate(flat, axis=0) if flat else np.zeros((0, 1))
    hist, _ = _normalised_histogram(
        pooled, bin_width=bin_width, max_speed=max_speed, clip_overflow=True, per_joint=False
    )
    return hist


def channel_moments(values: ArrayLike) -> NDArray[np.float64]:
    """Per channel: frame count, mean and sum of squared deviations, to pool takes exactly.

    Parameters
    ----------
    values : array_like, shape (T, C)
        Channel values of one take (e.g. BVH rotation channels, degrees).

    Returns
    -------
    ndarray, shape (3, C)
        Rows ``n``, ``mean``, ``m2`` (Chan's pairwise form: no cancellation between takes).
    """
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 2:
        raise ValueError(f"expected values of shape (T, C), got {x.shape}")
    mean = x.mean(axis=0) if len(x) else np.zeros(x.shape[1])
    m2 = ((x - mean) ** 2).sum(axis=0)
    return np.stack([np.full(x.shape[1], float(len(x))), mean, m2])


def moving_channels(moments: Sequence[ArrayLike], *, threshold: float = 0.01) -> NDArray[np.bool_]:
    """Which channels move: pooled standard deviation over takes above ``threshold``.

    Parameters
    ----------
    moments : sequence of array_like, each (3, C)
        :func:`channel_moments` of each take, the same channels in the same order.
    threshold : float
        In the values' unit (0.01° for rotation channels: below it a channel is still).

    Returns
    -------
    ndarray, shape (C,), bool
    """
    if not moments:
        raise ValueError("no take given")
    n, mean, m2 = np.asarray(moments[0], dtype=np.float64)
    for other in moments[1:]:
        n_b, mean_b, m2_b = np.asarray(other, dtype=np.float64)
        total = n + n_b
        delta = mean_b - mean
        safe = np.where(total > 0, total, 1.0)
        m2 = m2 + m2_b + delta**2 * n * n_b / safe
        mean = mean + delta * n_b / safe
        n = total
    std = np.sqrt(np.divide(m2, n, out=np.zeros_like(m2), where=n > 0))
    return std > threshold


# --------------------------------------------------------------------------------------------
# beat alignment


def _central_speed(x: NDArray, fps: float) -> NDArray:
    """Central-difference joint speed in cm/s, shape (T − 2, J); row k is frame k + 1."""
    return np.linalg.norm(x[2:] - x[:-2], axis=-1) * (0.5 * float(fps))


def joint_mean_speed(positions_list: PositionsList, *, fps: float) -> NDArray[np.float64]:
    """Mean central-difference speed of each joint, the normaliser of :func:`beat_align`.

    Compute it on the ground-truth training motion and pass it as ``mean_speed`` so that every
    system is normalised alike (EMAGE's ``mean_vel``).

    Parameters
    ----------
    positions_list : sequence of array_like, each (T_i, J, 3), or one (T, J, 3) array
        Motion in cm, at least 3 frames per sequence.
    fps : float
        Frame rate.

    Returns
    -------
    ndarray, shape (J,)
        Mean speed in cm/s over all frames of all sequences.
    """
    if fps <= 0:
        raise ValueError("fps must be positive")
    seqs = _as_positions_list(positions_list, min_frames=3, what="mean speed")
    speed = np.concatenate([_central_speed(p, fps) for p in seqs], axis=0)
    return speed.mean(axis=0)


def _default_order(fps: float) -> int:
    # EMAGE uses order 7 at 30 fps; keep the same time span (≈ 0.23 s) at any fps, rounded
    # half up (Python's round() would give 2.5 → 2).
    return max(1, math.floor(7.0 * float(fps) / 30.0 + 0.5))


def beat_align(
    audio_onsets_s: ArrayLike,
    positions: Positions,
    *,
    fps: float,
    sigma: float = 0.3,
    order: int | None = None,
    min_speed: float = 0.1,
    mean_speed: ArrayLike | None = None,
    trim: float = 2.0,
) -> float:
    """Beat alignment ("BC", EMAGE-style) between audio onsets and motion beats.

    Motion beats of joint ``j`` are the local minima of its central-difference speed divided by
    ``mean_speed[j]``, found with ``argrelextrema(np.less, order=order)``, keeping those whose
    normalised speed is above ``min_speed`` (real pauses between strokes, not rest). For every
    audio onset ``b`` inside ``[trim, T/fps − trim]`` seconds the score is
    ``exp(−d² / 2σ²)`` with ``d`` the distance in seconds to the joint's nearest motion beat.
    The result is the mean over audio beats, then over joints.

    Parameters
    ----------
    audio_onsets_s : array_like, shape (K,)
        Audio onset times in seconds, with t = 0 at motion frame 0 (:func:`audio_onsets`).
    positions : array_like, shape (T, J, 3)
        Motion in cm, at least 3 frames.
    fps : float
        Frame rate; motion beats are converted to seconds with it (frame ``t`` is ``t/fps``).
    sigma : float
        Tolerance σ in seconds.
    order : int, optional
        Half-width in frames of the local-minimum test; default ``round(7·fps/30)``
        (14 at 60 fps).
    min_speed : float
        Keep only minima whose normalised speed exceeds this (0.1, emage_evaltools).
    mean_speed : array_like, shape (J,), optional
        Per-joint mean speed in cm/s (:func:`joint_mean_speed` of the ground-truth training
        set). Default: the sequence's own per-joint mean.
    trim : float
        Seconds at both ends whose audio onsets are ignored (start/end rest and onset artefacts).
        Motion beats are searched over the whole sequence, so a beat just inside the window can
        still match a stroke just outside it.

    Returns
    -------
    float
        In [0, 1], higher is better. The average is over *audio* beats, which rewards motion
        with many minima: report the ground-truth value and a shuffled baseline
        (:func:`beat_align_null`) next to it. Empty beat sets: a joint without motion beats
        scores 0 (nothing can align); with no audio onsets inside the window the score is
        undefined and ``nan`` is returned (skip it when averaging sequences).

    Notes
    -----
    Compared with EMAGE's ``BC``, the speed-threshold mask is taken on the same frames as the
    minima (EMAGE offsets them by the trim), and the speed sample of frame ``t`` is timed at
    ``t/fps`` (central differences), not one frame early.
    """
    if fps <= 0 or sigma <= 0 or trim < 0:
        raise ValueError("fps and sigma must be positive and trim non-negative")
    x = _as_positions(positions, min_frames=3, what="beat alignment motion")
    onsets = np.asarray(audio_onsets_s, dtype=np.float64).reshape(-1)
    if not np.isfinite(onsets).all():
        raise InputError("audio onset times contain non-finite values")
    order = _default_order(fps) if order is None else int(order)
    if order < 1:
        raise ValueError(f"order must be ≥ 1, got {order}")
    speed = _central_speed(x, fps)
    if mean_speed is None:
        mean_speed = speed.mean(axis=0)
    mean_speed = np.asarray(mean_speed, dtype=np.float64).reshape(-1)
    if mean_speed.shape != (x.shape[1],):
        raise ValueError(f"mean_speed must have shape ({x.shape[1]},), got {mean_speed.shape}")
    # A joint that never moves has mean speed 0: its speed is 0 too and it gets no beats.
    norm = np.divide(speed, mean_speed, out=np.zeros_like(speed), where=mean_speed[None, :] > 1e-12)
    duration = x.shape[0] / float(fps)
    beats = np.sort(onsets[(onsets >= trim) & (onsets <= duration - trim)])
    if beats.size == 0:
        return float("nan")
    rows, cols = argrelextrema(norm, np.less, axis=0, order=order)
    keep = norm[rows, cols] > min_speed
    rows, cols = rows[keep], cols[keep]
    scores = np.zeros(x.shape[1], dtype=np.float64)
    for j in range(x.shape[1]):
        times = np.sort((rows[cols == j] + 1) / float(fps))
        if times.size == 0:
            continue  # no motion beat: this joint scores 0
        idx = np.clip(np.searchsorted(times, beats), 1, max(times.size - 1, 1))
        dist = np.abs(beats - times[idx - 1])
        if times.size > 1:
            dist = np.minimum(dist, np.abs(times[idx] - beats))
        scores[j] = np.exp(-(dist**2) / (2.0 * sigma**2)).mean()
    return float(scores.mean())


def beat_align_null(
    audio_onsets_s: ArrayLike,
    positions: Positions,
    *,
    fps: float,
    shifts: int = 20,
    min_shift: float = 3.0,
    seed: int = 0,
    **kw: object,
) -> tuple[float, float, NDArray[np.float64]]:
    """Beat alignment of the same motion circularly shifted in time: the chance level.

    Beat alignment rewards any motion with many speed minima, so a raw value means little on its
    own. Shifting the motion against the audio keeps its rhythm statistics and destroys its
    timing relation to speech; :func:`beat_align_z` turns the pair into a z-score.

    Parameters
    ----------
    audio_onsets_s : array_like, shape (K,)
        Audio onset times in seconds.
    positions : array_like, shape (T, J, 3)
        Motion in cm.
    fps : float
        Frame rate.
    shifts : int
        Number of random shifts.
    min_shift : float
        Each shift is at least this many seconds in both directions (an integer number of frames
        ``s`` with ``min_shift·fps ≤ s ≤ T − min_shift·fps``).
    seed : int
        Seed of the shift draws (``np.random.default_rng``).
    **kw
        Passed to :func:`beat_align` (``sigma``, ``order``, ``min_speed``, ``mean_speed``,
        ``trim``). When ``mean_speed`` is not given, the unshifted sequence's own mean is used
        for every shift, so the normalisation does not vary with the shift.

    Returns
    -------
    mean, std : float
        Mean and sample standard deviation (ddof 1) of the shifted scores.
    values : ndarray, shape (shifts,)
        The shifted scores, in draw order.

    Raises
    ------
    InputError
        If the motion is shorter than ``2·min_shift`` seconds (no admissible shift).
    """
    if shifts < 1:
        raise ValueError(f"shifts must be ≥ 1, got {shifts}")
    x = _as_positions(positions, min_frames=3, what="beat alignment motion")
    n = x.shape[0]
    lo = max(1, math.ceil(float(min_shift) * float(fps) - 1e-9))
    hi = n - lo
    if hi < lo:
        raise InputError(
            f"motion of {n / fps:.2f} s is too short for shifts of at least {min_shift} s",
            hint="use a longer sequence or a smaller min_shift",
        )
    kw = dict(kw)
    if kw.get("mean_speed") is None:
        kw["mean_speed"] = _central_speed(x, fps).mean(axis=0)
    offsets = np.random.default_rng(seed).integers(lo, hi + 1, size=int(shifts))
    values = np.array(
        [beat_align(audio_onsets_s, np.roll(x, int(s), axis=0), fps=fps, **kw) for s in offsets],
        dtype=np.float64,
    )
    std = float(values.std(ddof=1)) if values.size > 1 else 0.0
    return float(values.mean()), std, values


def beat_align_z(raw: float, mean: float, std: float) -> float:
    """z-score of a beat-alignment value against its shifted baseline, ``(raw − mean) / std``.

    Returns ``nan`` when ``std`` is not a positive finite number (a flat baseline says nothing).
    """
    if not (math.isfinite(std) and std > 0):
        return float("nan")
    return (float(raw) - float(mean)) / float(std)


def audio_onsets(wav: ArrayLike, *, sr: int = 16000, hop_length: int = 512) -> NDArray[np.float64]:
    """Audio onset times in seconds, the audio beats of :func:`beat_align`.

    ``librosa.onset.onset_detect(y=wav, sr=sr, hop_length=hop_length, units='time')`` with
    librosa's other defaults (EMAGE). The sample rate is always passed on: BEAT's own code
    omitted it, so librosa assumed 22050 Hz and every beat time was scaled by 16000/22050.

    Parameters
    ----------
    wav : array_like, shape (S,)
        Mono audio samples, t = 0 at motion frame 0.
    sr : int
        Sample rate of ``wav`` in Hz.
    hop_length : int
        Hop of the onset-strength envelope in samples (512 at 16 kHz = 32 ms resolution).

    Returns
    -------
    ndarray, shape (K,)
        Onset times in seconds, increasing; empty for silence or empty audio.
    """
    import librosa  # slow to import; only this function needs it

    y = np.asarray(wav, dtype=np.float64)
    if y.ndim != 1:
        raise AudioError(f"expected mono audio of shape (S,), got {y.shape}", hint="mix down")
    if not np.isfinite(y).all():
        raise AudioError("audio contains non-finite samples (NaN or inf)")
    if sr <= 0 or hop_length <= 0:
        raise ValueError("sr and hop_length must be positive")
    if y.size < hop_length:
        return np.zeros(0, dtype=np.float64)
    times = librosa.onset.onset_detect(y=y, sr=int(sr), hop_length=int(hop_length), units="time")
    return np.asarray(times, dtype=np.float64)


# --------------------------------------------------------------------------------------------
# diversity, jerk, acceleration


def l1_diversity(positions_list: PositionsList) -> float:
    """L1 diversity (BEAT / EMAGE "L1div") of generated motion.

    For each sequence ``X`` flattened to ``(T, 3·J)``: ``Σ_t Σ_d |X[t, d] − mean_t X[·, d]|``;
    the sums are accumulated over sequences and divided by the total frame count.

    Parameters
    ----------
    positions_list : sequence of array_like, each (T_i, J, 3), or one (T, J, 3) array
        Motion in cm.

    Returns
    -------
    float
        Mean per-frame L1 distance to the sequence's mean pose, in cm; higher means more
        varied motion. Units depend on the representation: report the ground-truth value too.
    """
    seqs = _as_positions_list(positions_list, what="diversity")
    total = 0.0
    frames = 0
    for p in seqs:
        flat = p.reshape(p.shape[0], -1)
        total += float(np.abs(flat - flat.mean(axis=0)).sum())
        frames += flat.shape[0]
    return total / frames


def jerk_magnitude(positions: Positions, *, fps: float) -> NDArray[np.float64]:
    """Jerk magnitude of every joint and frame, ``‖Δ³p[t, j]‖ · fps³`` in cm/s³.

    Parameters
    ----------
    positions : array_like, shape (T, J, 3)
        Motion in cm, at least 4 frames.
    fps : float
        Frame rate.

    Returns
    -------
    ndarray, shape (T − 3, J)
        Row ``i`` spans frames ``i`` to ``i + 3`` (centred on ``i + 1.5``).
    """
    _, jerk = _frame_differences(positions, fps=fps)
    return np.linalg.norm(jerk, axis=-1) * float(fps) ** 3


def _frame_differences(positions: Positions, *, fps: float) -> tuple[NDArray, NDArray]:
    """The second and third frame differences, (T − 2, J, 3) and (T − 3, J, 3), of motion
    checked for the jerk measures (at least 4 frames, a positive ``fps``)."""
    if fps <= 0:
        raise ValueError("fps must be positive")
    acc = np.diff(_as_positions(positions, min_frames=4, what="jerk motion"), n=2, axis=0)
    return acc, np.diff(acc, axis=0)


def boundary_jerk(
    positions: Positions, boundaries: ArrayLike, *, fps: float, radius: int = 2
) -> NDArray[np.float64]:
    """The jerk magnitudes (:func:`jerk_magnitude`) within ``radius`` frames of boundaries.

    A jerk sample counts for a boundary at frame ``b`` when its centre ``i + 1.5`` lies within
    ``radius`` frames of ``b``: the samples that a pop or a velocity step at ``b`` raises.

    Parameters
    ----------
    positions : array_like, shape (T, J, 3)
    boundaries : array_like of float, shape (B,)
        Frames (at ``fps``, fractional allowed) where the motion switches source.
    fps : float
    radius : int
        Half-width of the window in frames.

    Returns
    -------
    ndarray, shape (N,)
        Every joint's jerk at every selected sample (each sample once, however many boundaries
        it is near); empty without boundaries.
    """
    jerk = jerk_magnitude(positions, fps=fps)
    centre = np.arange(len(jerk)) + 1.5
    b = np.asarray(boundaries, dtype=np.float64).reshape(-1)
    if b.size == 0:
        return np.zeros(0)
    near = (np.abs(centre[:, None] - b[None, :]) <= radius).any(axis=1)
    return jerk[near].reshape(-1)


def jerk_and_acceleration(positions: Positions, *, fps: float) -> tuple[float, float]:
    """Average jerk and acceleration magnitudes (GENEA AJ / AA) of one sequence.

    ``AJ_j = mean_t ‖Δ³p[t, j]‖ · fps³`` and ``AA_j = mean_t ‖Δ²p[t, j]‖ · fps²`` with ``Δ`` the
    frame difference, each then averaged over joints. Report the mean ± std over sequences, and
    compare only at equal fps (noise makes jerk grow about as fps³).

    Parameters
    ----------
    positions : array_like, shape (T, J, 3)
        Motion in cm, at least 4 frames.
    fps : float
        Frame rate.

    Returns
    -------
    aj : float
        Average jerk in cm/s³.
    aa : float
        Average acceleration in cm/s².
    """
    acc, jerk = _frame_differences(positions, fps=fps)
    fps = float(fps)
    aa = float(np.linalg.norm(acc, axis=-1).mean(axis=0).mean()) * fps**2
    aj = float(np.linalg.norm(jerk, axis=-1).mean(axis=0).mean()) * fps**3
    return aj, aa
