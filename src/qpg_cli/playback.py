"""Playback decoding (``qpg match --decode frames|hybrid``): the corpus's own frames at the
positions the search chose, joined by inertialized transitions.

Each search step picks a database position ``p`` whose 4 codes are 32 frames of one take, rows
``8p .. 8p+31`` of ``/motion/frames`` (every moving joint's rotation channels as read, 60 fps).
Played one after another they are real captured motion, but at each step boundary the pose
jumps from the end of one segment to the start of the next. Instead, near each boundary the
switch goes where the two clips differ least (:func:`shift_switches`), and an inertialized
transition (:func:`qpg_cli.inertialize.inertialize_clips`) carries the outgoing pose, velocity
and acceleration into the incoming segment, the offset decaying over a short half-life. A step
that continues its predecessor in the same take (``p`` right after it) is no transition: a
contiguous run of steps gives back the take's frames exactly. Rotations are offset as
quaternions and written as Euler angles in each joint's declared order only at the end,
continuous from frame to frame (docs/method.md §7.3).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .bvh import BvhMotion
from .constants import CODES_PER_STEP, FEATURE_FPS, FRAMES_PER_CODE
from .database import GestureDatabase
from .errors import DatabaseError
from .features import resample_rotations
from .inertialize import (
    VELOCITY_WEIGHT,
    continuous_euler,
    ease_edge_rotations,
    euler_quaternions,
    inertialize_clips,
    pose_difference,
    quat_inv,
    quat_log,
    quat_mul,
    quat_to_matrix,
)
from .rotations import matrix_to_euler

#: Half-life (s) of the decay of a transition's offset (pose, velocity and acceleration), and
#: how far (frames at 60 fps) a transition may move from its step boundary to where the two
#: clips differ least (:func:`~qpg_cli.inertialize.pose_difference`, weighing velocities by
#: ``inertialize.VELOCITY_WEIGHT``): chosen by the output's jerk, overall and at the switches,
#: against the corpus's own (docs/method.md §7.3).
TRANSITION_HALFLIFE = 0.2
SWITCH_WINDOW = 12
#: Output frames per search step at 60 fps.
_STEP_FRAMES = CODES_PER_STEP * FRAMES_PER_CODE


@dataclass(frozen=True)
class PlaybackPlan:
    """Which database frame each output frame plays, and where the transitions are.

    Attributes
    ----------
    rows : np.ndarray, shape (n,)
        Database frame (row of ``/motion/frames``) of every output frame at 60 fps.
    starts : list of int
        Output frames where a clip starts that does not continue the one before (the
        transitions), ascending; frame 0 is not one.
    following : np.ndarray, shape (len(starts), 2)
        The two database frames after each such clip's first one (its incoming velocity and
        acceleration).
    positions : np.ndarray, shape (S,)
        The database position of every step played.
    """

    rows: np.ndarray
    starts: list[int]
    following: np.ndarray
    positions: np.ndarray


def playback_plan(
    *, positions: Sequence[int], code_take: np.ndarray, n_frames: int
) -> PlaybackPlan:
    """The frames that steps at database ``positions`` play, for ``n_frames`` output frames.

    Parameters
    ----------
    positions : sequence of int
        Database position (first code) of every search step, in step order; step ``s`` plays
        output frames ``32s .. 32s + 31`` from database frames ``8p .. 8p + 31``.
    code_take : np.ndarray, shape (P,)
        Take of every database position: a step continues its predecessor when its position
        is 4 codes on in the same take.
    n_frames : int
        Output frames at 60 fps (at most 32 per step).

    Returns
    -------
    PlaybackPlan
    """
    pos = np.asarray(positions, dtype=np.int64)
    if n_frames < 1 or len(pos) * _STEP_FRAMES < n_frames:
        raise ValueError(f"{len(pos)} steps cannot play {n_frames} frames")
    n_steps = -(-n_frames // _STEP_FRAMES)
    pos = pos[:n_steps]
    rows = (FRAMES_PER_CODE * pos[:, None] + np.arange(_STEP_FRAMES)).reshape(-1)[:n_frames]
    continues = (pos[1:] == pos[:-1] + CODES_PER_STEP) & (code_take[pos[1:]] == code_take[pos[:-1]])
    jumps = np.flatnonzero(~continues) + 1
    return PlaybackPlan(
        rows=rows,
        starts=[int(s) * _STEP_FRAMES for s in jumps],
        following=FRAMES_PER_CODE * pos[jumps][:, None] + np.array([1, 2]),
        positions=pos,
    )


def _switch_rows(
    plan: PlaybackPlan, *, window: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every transition's candidate switch frames and the database frames that judge them.

    Returns
    -------
    shifts : np.ndarray, shape (W,)
        ``-window .. window``.
    out_rows : np.ndarray, shape (K, W, 3)
        The outgoing clip's frames before, at and after each candidate switch.
    in_rows : np.ndarray, shape (K, W, 4)
        The incoming clip's frames before, at and the two after each candidate switch.
    origin : np.ndarray, shape (K, 2)
        The outgoing clip's last frame and the incoming one's first, at the step boundary.
    """
    shifts = np.arange(-window, window + 1)
    steps = np.asarray(plan.starts, dtype=np.int64) // _STEP_FRAMES
    out0 = FRAMES_PER_CODE * plan.positions[steps - 1] + _STEP_FRAMES  # its frame at the boundary
    in0 = FRAMES_PER_CODE * plan.positions[steps]
    out_rows = out0[:, None, None] + shifts[:, None] + np.arange(-1, 2)
    in_rows = in0[:, None, None] + shifts[:, None] + np.arange(-1, 3)
    return shifts, out_rows, in_rows, np.stack([out0 - 1, in0], axis=1)


def shift_switches(
    plan: PlaybackPlan,
    *,
    rotations: Callable[[np.ndarray], np.ndarray],
    velocities: Callable[[np.ndarray], np.ndarray],
    frame_take: Callable[[np.ndarray], np.ndarray],
    n_rows: int,
    window: int,
    velocity_weight: float,
) -> PlaybackPlan:
    """Move each transition up to ``window`` frames earlier or later, where the two clips
    differ least, keeping every frame's time in its clip.

    The outgoing clip plays on into its take's next frames, or the incoming one starts early
    with the frames that lead into its segment; either way output frame ``t`` of a clip is
    still its database frame ``8p + t − 32s``, so the gestures keep their timing. The switch
    goes where ``Σ|Δrotation| + velocity_weight · Σ|Δangular velocity|`` over the joints is
    least (rad, rad/s), among the frames where both clips have a frame before and after in
    their takes (else it stays at the boundary; ties: the smaller move).

    Parameters
    ----------
    plan : PlaybackPlan
    rotations : callable
        Database frames (int array of any shape) → their joints' quaternions, (..., J, 4).
    velocities : callable
        Database frames → their joints' angular velocities (rad/s, from the frames before and
        after), (..., J, 3).
    frame_take : callable
        Database frames (in ``0 .. n_rows - 1``) → their take, same shape.
    n_rows : int
        Database frames.
    window : int
        The largest move, in frames: at most 14, so that two switches stay 3 frames apart.
    velocity_weight : float
        Seconds: how much a velocity difference counts against a rotation one.

    Returns
    -------
    PlaybackPlan
    """
    if not plan.starts or window <= 0:
        return plan
    if 2 * window + 3 > _STEP_FRAMES:
        raise ValueError(f"a switch may move by at most {(_STEP_FRAMES - 3) // 2} frames")
    n = len(plan.rows)
    shifts, out_rows, in_rows, origin = _switch_rows(plan, window=window)
    starts = np.asarray(plan.starts, dtype=np.int64)
    ok = (starts[:, None] + shifts <= n - 1) & (starts[:, None] + shifts >= 3)
    ok &= (out_rows.min(-1) >= 0) & (out_rows.max(-1) < n_rows)
    ok &= (in_rows.min(-1) >= 0) & (in_rows.max(-1) < n_rows)
    takes = frame_take(origin)
    out_safe = np.clip(out_rows, 0, n_rows - 1)
    in_safe = np.clip(in_rows, 0, n_rows - 1)
    ok &= (frame_take(out_safe) == takes[:, :1, None]).all(-1)
    ok &= (frame_take(in_safe) == takes[:, 1:, None]).all(-1)
    at_out, at_in = out_safe[..., 1], in_safe[..., 1]  # the two clips' frames at the switch
    cost = pose_difference(
        rotations(at_out),
        velocities(at_out),
        rotations(at_in),
        velocities(at_in),
        velocity_weight=velocity_weight,
    )  # (K, W)
    cost = np.where(ok, cost, np.inf)
    # the least cost, ties to the smaller move (|shift| ascending, then the earlier)
    order = np.argsort(np.abs(shifts), kind="stable")
    best = shifts[order][np.argmin(cost[:, order], axis=1)]
    best = np.where(np.isfinite(cost).any(1), best, 0)
    rows = plan.rows.copy()
    for t0, d, (out_last, in_first) in zip(starts, best, origin, strict=True):
        if d > 0:  # the outgoing clip plays on
            rows[t0 : t0 + d] = out_last + 1 + np.arange(d)
        elif d < 0:  # the incoming clip starts early
            rows[t0 + d : t0] = in_first + np.arange(d, 0)
    return PlaybackPlan(
        rows=rows,
        starts=[int(t) for t in starts + best],
        following=origin[:, 1:] + best[:, None] + np.array([1, 2]),
        positions=plan.positions,
    )


class _FrameCache:
    """The rows of ``/motion/frames`` a playback needs, read once (each contiguous run in one
    read), as Euler angles and quaternions of the chosen joints."""

    def __init__(
        self,
        db: GestureDatabase,
        rows: np.ndarray,
        *,
        columns: np.ndarray,
        groups: dict[str, list[int]],
    ) -> None:
        self.rows = np.unique(rows)
        runs = np.split(self.rows, np.flatnonzero(np.diff(self.rows) != 1) + 1)
        data = np.concatenate([db.motion_frames(int(r[0]), int(r[-1]) + 1) for r in runs])
        self.angles = data[:, columns].reshape(len(self.rows), -1, 3).astype(np.float64)
        self.quaternions = euler_quaternions(self.angles, groups)

    def velocities(self, rows: np.ndarray) -> np.ndarray:
        """Angular velocities (rad/s) at ``rows`` from the frames before and after them, shape
        (*rows.shape, J, 3); meaningful where those are cached too (clipped at the cache's
        ends, where they are not)."""
        at = self.index(rows)
        after, before = np.minimum(at + 1, len(self.rows) - 1), np.maximum(at - 1, 0)
        step = quat_mul(self.quaternions[after], quat_inv(self.quaternions[before]))
        return quat_log(step) * (FEATURE_FPS / 2)

    def index(self, rows: np.ndarray) -> np.ndarray:
        """Where ``rows`` (each one of the cached rows) are in the cache."""
        return np.searchsorted(self.rows, rows)


def _plan(
    db: GestureDatabase,
    positions: Sequence[int],
    *,
    n_frames: int,
    columns: np.ndarray,
    groups: dict[str, list[int]],
    switch_window: int,
    velocity_weight: float,
) -> tuple[PlaybackPlan, _FrameCache]:
    """The plan with its switches moved (:func:`shift_switches`), and the frames it reads."""
    plan = playback_plan(positions=positions, code_take=db.code_take, n_frames=n_frames)
    n_rows = FRAMES_PER_CODE * len(db.code_take)
    needed = [plan.rows, plan.following.ravel()]
    if plan.starts and switch_window > 0:
        _, out_rows, in_rows, _ = _switch_rows(plan, window=switch_window)
        needed += [np.clip(rows, 0, n_rows - 1).ravel() for rows in (out_rows, in_rows)]
    cache = _FrameCache(db, np.concatenate(needed), columns=columns, groups=groups)
    plan = shift_switches(
        plan,
        rotations=lambda rows: cache.quaternions[cache.index(rows)],
        velocities=cache.velocities,
        frame_take=lambda rows: db.code_take[rows // FRAMES_PER_CODE],
        n_rows=n_rows,
        window=switch_window,
        velocity_weight=velocity_weight,
    )
    return plan, cache


def played_joints(db: GestureDatabase, mode: str) -> list[str]:
    """The stored joints playback plays in a ``--decode`` mode: all of them with ``frames``,
    those the VQ-VAE does not decode with ``hybrid`` (the wrists' children, the fingers)."""
    if mode == "hybrid":
        return [name for name in db.motion_joints if name not in db.upper_body_joints]
    return list(db.motion_joints)


def playback_switches(
    db: GestureDatabase,
    positions: Sequence[int],
    *,
    n_frames: int,
    joints: Sequence[str] | None = None,
    switch_window: int = SWITCH_WINDOW,
    velocity_weight: float = VELOCITY_WEIGHT,
) -> list[int]:
    """The 60-fps output frames where :func:`play_motion` switches clips (inertialized
    transitions), for the trace and the tests; arguments as for :func:`play_motion`."""
    chosen = list(db.motion_joints) if joints is None else list(joints)
    if not chosen:
        return []
    stored = db.motion_joints
    index = np.array([stored.index(name) for name in chosen])
    skeleton = db.template.skeleton
    groups = skeleton.joints_by_order(chosen)
    plan, _ = _plan(
        db,
        positions,
        n_frames=n_frames,
        columns=(3 * index[:, None] + np.arange(3)).reshape(-1),
        groups=groups,
        switch_window=switch_window,
        velocity_weight=velocity_weight,
    )
    return plan.starts


def _angles(matrices: np.ndarray, groups: dict[str, list[int]]) -> np.ndarray:
    """(T, J, 3, 3) rotation matrices → (T, J, 3) Euler degrees, each joint in its order."""
    out = np.empty(matrices.shape[:-1])
    for order, idx in groups.items():
        out[:, idx] = matrix_to_euler(matrices[:, idx], order)
    return out


def ease_edges(
    matrices: np.ndarray, angles: np.ndarray, groups: dict[str, list[int]], *, frames: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ease a clip in from rest and out to rest (:func:`~qpg_cli.inertialize.ease_times`).

    Parameters
    ----------
    matrices : np.ndarray, shape (T, J, 3, 3)
        The clip's rotations.
    angles : np.ndarray, shape (T, J, 3)
        The same as continuous Euler angles (degrees), each joint in its order of ``groups``.
    groups : dict
        Joint indices by Euler order.
    frames : float
        Frames of each window.

    Returns
    -------
    matrices, angles : np.ndarray
        Eased; the frames between the windows are the input's, unchanged, and the eased ones'
        angles continue theirs continuously.
    """
    n = len(matrices)
    moved, eased = ease_edge_rotations(n, window=frames, matrices_at=lambda rows: matrices[rows])
    if not len(moved):
        return matrices, angles
    matrices, angles = matrices.copy(), angles.copy()
    matrices[moved] = eased
    fresh = _angles(eased, groups)
    kept = np.setdiff1d(np.arange(n), moved)
    if not len(kept):
        angles[:] = continuous_euler(fresh, start=angles[0])
        return matrices, angles
    head, tail = moved < kept[0], moved > kept[-1]
    if head.any():  # backwards from the first frame kept
        angles[moved[head]] = continuous_euler(fresh[head][::-1], start=angles[kept[0]])[::-1]
    if tail.any():
        angles[moved[tail]] = continuous_euler(fresh[tail], start=angles[kept[-1]])
    return matrices, angles


def play_motion(
    db: GestureDatabase,
    positions: Sequence[int],
    *,
    duration: float,
    fps: float = FEATURE_FPS,
    template: BvhMotion | None = None,
    base: BvhMotion | None = None,
    joints: Sequence[str] | None = None,
    halflife: float = TRANSITION_HALFLIFE,
    edge_seconds: float = 0.0,
    match_acceleration: bool = True,
    switch_window: int = SWITCH_WINDOW,
    velocity_weight: float = VELOCITY_WEIGHT,
) -> BvhMotion:
    """Play back the stored motion at the steps' database positions, as BVH motion.

    Parameters
    ----------
    db : GestureDatabase
    positions : sequence of int
        Database position of every search step (:attr:`qpg_cli.search.Step.position`).
    duration : float
        Seconds of output: ``round(duration · fps)`` frames.
    fps : float
        Output frame rate; other rates than 60 are resampled in rotation space, as
        :func:`qpg_cli.decode.decode_motion` does.
    template : BvhMotion, optional
        The output skeleton with its rest values (default: the database's); joints that are
        not played stay at rest, the root's channels are 0 (hip-centric, as the features).
    base : BvhMotion, optional
        Motion of ``round(duration · fps)`` frames to write the played joints into instead
        (``--decode hybrid``: the VQ-VAE's decode); its other channels are kept.
    joints : sequence of str, optional
        The stored joints to play (default: every one of :attr:`GestureDatabase.motion_joints`).
    halflife : float
        Half-life of a transition's offset (s).
    edge_seconds : float
        Ease the output in from rest and out to rest over this long at either end
        (:func:`~qpg_cli.inertialize.ease_times`); 0: the stored frames up to the edges.
    match_acceleration : bool
        Carry the angular acceleration across each transition too, not only pose and velocity.
    switch_window, velocity_weight
        Where transitions may move (:func:`shift_switches`); 0: at the step boundaries.

    Returns
    -------
    BvhMotion
    """
    n_out = max(1, int(round(duration * fps)))
    n60 = max(1, int(round(duration * FEATURE_FPS)))
    stored = db.motion_joints
    chosen = list(stored) if joints is None else list(joints)
    unknown = [name for name in chosen if name not in stored]
    if unknown:
        raise DatabaseError(
            f"has no stored motion of joint(s) {', '.join(unknown)}",
            path=db.path,
            hint="rebuild it with qpg build-db",
        )
    template = template if template is not None else db.template
    skeleton = template.skeleton
    if base is None:
        values = np.tile(np.asarray(template.values[0], dtype=np.float32), (n_out, 1))
        root = next(j for j in skeleton.joints if j.parent < 0)
        values[:, skeleton.channel_columns(root.name)] = 0.0
    else:
        values = np.array(base.values, dtype=np.float32)
        if len(values) != n_out:
            raise ValueError(f"base motion has {len(values)} frames, {n_out} wanted")
    if not chosen:
        return template.with_values(values, frame_time=1.0 / fps)
    index = [stored.index(name) for name in chosen]
    columns = (3 * np.asarray(index)[:, None] + np.arange(3)).reshape(-1)
    groups = skeleton.joints_by_order(chosen)
    plan, cache = _plan(
        db,
        positions,
        n_frames=n60,
        columns=columns,
        groups=groups,
        switch_window=switch_window,
        velocity_weight=velocity_weight,
    )
    at = cache.index(plan.rows)
    angles = cache.angles[at]  # the stored channels: the first clip's are written as they are
    if not plan.starts:
        matrices = quat_to_matrix(cache.quaternions[at])
    else:
        played = inertialize_clips(
            rotations=cache.quaternions[at],
            starts=plan.starts,
            following=cache.quaternions[cache.index(plan.following)],
            dt=1.0 / FEATURE_FPS,
            halflife=halflife,
            match_acceleration=match_acceleration,
        )
        matrices = quat_to_matrix(played)
        t0 = plan.starts[0]  # the first clip is the stored frames as they are
        angles[t0:] = continuous_euler(_angles(matrices[t0:], groups), start=angles[t0 - 1])
    if edge_seconds > 0:
        matrices, angles = ease_edges(matrices, angles, groups, frames=edge_seconds * FEATURE_FPS)
    if fps != FEATURE_FPS:
        resampled = resample_rotations(matrices, src_fps=FEATURE_FPS, dst_fps=fps)
        angles = continuous_euler(_angles(resampled, groups), start=angles[0])
        if len(angles) < n_out:  # resampling rounding: hold the last pose
            angles = np.concatenate([angles, np.repeat(angles[-1:], n_out - len(angles), 0)])
    channels = db.motion_channels[columns]
    values[:, channels] = angles[:n_out].reshape(n_out, -1).astype(np.float32)
    return template.with_values(values, frame_time=1.0 / fps)
