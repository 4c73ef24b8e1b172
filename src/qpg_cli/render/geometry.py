"""The render's pure math: frame counts, motion sampled at video times, key poses, audio envelope.

Timing: video frame ``i`` shows time ``i / fps``; each motion is sampled at that time by linear
interpolation of its joint positions (:func:`positions_at`), so audio and video never drift
apart, whatever the motion's own frame rate. A motion shorter than the render holds its last pose.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from ..features import point_speed


def frame_count(duration: float, *, fps: float) -> int:
    """Video frames needed to show ``duration`` seconds: one at each ``i / fps < duration``.

    Parameters
    ----------
    duration : float
        Seconds (> 0).
    fps : float
        Video frame rate.

    Returns
    -------
    int
        ``ceil(duration * fps)`` (at least 1); the tolerance absorbs rounding, so 3 s at 30 fps is
        90 frames, not 91.
    """
    if not (duration > 0 and fps > 0):
        raise ValueError(f"duration and fps must be positive, got {duration} and {fps}")
    return max(1, math.ceil(duration * fps - 1e-6))


def positions_at(positions: np.ndarray, *, src_fps: float, times: np.ndarray) -> np.ndarray:
    """Sample motion at given times by linear interpolation between its frames.

    Parameters
    ----------
    positions : np.ndarray, shape (T, P, 3)
        Points per source frame; frame ``k`` is at time ``k / src_fps``.
    src_fps : float
        Source frame rate.
    times : np.ndarray, shape (N,)
        Seconds. Times after the last frame hold the last pose (padding), times before 0 the first.

    Returns
    -------
    np.ndarray, shape (N, P, 3), same dtype as ``positions``
    """
    pos = np.asarray(positions)
    if pos.ndim != 3 or pos.shape[0] == 0:
        raise ValueError(f"positions must have shape (T>0, P, 3), got {pos.shape}")
    last = pos.shape[0] - 1
    # Multiply before dividing so that integer ratios (120 -> 30 fps) land exactly on frames.
    u = np.clip(np.asarray(times, dtype=np.float64) * src_fps, 0.0, float(last))
    i0 = np.floor(u).astype(np.int64)
    i1 = np.minimum(i0 + 1, last)
    w = (u - i0).astype(pos.dtype)[:, None, None]
    return pos[i0] + w * (pos[i1] - pos[i0])


def frame_speed(positions: np.ndarray, *, fps: float) -> np.ndarray:
    """Speed of points at every frame, from :func:`qpg_cli.features.point_speed`.

    Frame ``k`` gets the speed from frame ``k`` to ``k + 1`` (the forward differences that the
    stroke tokens' :func:`~qpg_cli.features.hand_speed` uses); the last frame, which has no next
    one, gets the speed into it.

    Parameters
    ----------
    positions : np.ndarray, shape (T, K, 3)
        e.g. the two wrists, in cm.
    fps : float
        Frame rate of ``positions``.

    Returns
    -------
    np.ndarray, shape (T, K), float64
        Speed in units per second (cm/s); zeros for a single frame.
    """
    pos = np.asarray(positions)
    if pos.shape[0] < 2:
        return np.zeros(pos.shape[:2])
    speed = point_speed(pos, fps=fps)
    return np.concatenate([speed, speed[-1:]])


def key_pose_frames(speed: np.ndarray, *, poses: int) -> np.ndarray:
    """Pick key poses: the stillest moment of each of ``poses`` equal parts of the clip.

    A gesture's key pose is where the hands stop (the end of a stroke, a hold): each part shows
    the frame of its lowest local minimum of the summed hand speed, or its middle frame when the
    hands never slow down in it (a minimum at a part's edge is no pause, only a cut).

    Parameters
    ----------
    speed : np.ndarray, shape (T,) or (T, K)
        Speed per frame (summed over K points when 2-D).
    poses : int
        Number of parts (at most T are returned).

    Returns
    -------
    np.ndarray, shape (min(poses, T),), int64
        Increasing frame indices.
    """
    s = np.asarray(speed, dtype=np.float64)
    if s.ndim == 2:
        s = s.sum(axis=1)
    n = s.shape[0]
    if n == 0 or poses < 1:
        raise ValueError(f"need at least one frame and one pose, got {n} and {poses}")
    k = min(poses, n)
    valley = np.zeros(n, dtype=bool)
    valley[1:-1] = (s[1:-1] <= s[:-2]) & (s[1:-1] < s[2:])
    edges = np.linspace(0, n, k + 1).round().astype(np.int64)
    picks = []
    for a, b in itertools.pairwise(edges):
        cand = a + np.nonzero(valley[a:b])[0]
        picks.append(int(cand[np.argmin(s[cand])]) if cand.size else int((a + b - 1) // 2))
    return np.array(picks, dtype=np.int64)


def audio_envelope(samples: np.ndarray, *, sr: int, duration: float, bins: int) -> np.ndarray:
    """Peak amplitude of a signal in ``bins`` equal time bins over ``[0, duration)``.

    Parameters
    ----------
    samples : np.ndarray, shape (N,)
    sr : int
        Sample rate.
    duration : float
        Seconds covered by the bins (bins after the signal's end are 0).
    bins : int

    Returns
    -------
    np.ndarray, shape (bins,), float64
        Normalised so that the loudest bin is 1 (all zeros for silence).
    """
    y = np.abs(np.asarray(samples, dtype=np.float64))
    edges = np.minimum((np.arange(bins + 1) * (duration * sr / bins)).astype(np.int64), y.size)
    env = np.zeros(bins)
    for b in range(bins):
        if edges[b + 1] > edges[b]:
            env[b] = y[edges[b] : edges[b + 1]].max()
    peak = env.max()
    return env / peak if peak > 0 else env
