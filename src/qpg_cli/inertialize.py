"""Inertialized transitions between clips of joint rotations, and Euler angles written continuously.

Pure math on arrays, float64 inside, vectorised over any leading axes; no files.

When playback switches from one clip to another, the pose and its velocity jump. Inertialization
removes the jump without blending two clips: at the switch the offset between where the outgoing
motion would be and where the incoming one is (a rotation per joint, as a rotation vector, and
its angular velocity) is added to the incoming motion and decays to zero with a critically
damped spring of a given half-life. The output then starts exactly where the outgoing motion
was, with its velocity, and becomes the incoming clip's own motion (docs/method.md §7.3).

Quaternions are ``(w, x, y, z)`` arrays of shape (..., 4), unit length, for column-vector
rotation matrices as in :mod:`qpg_cli.rotations`; rotation vectors are ``angle · axis`` in
radians. An offset ``O`` acts on a joint's local rotation ``X`` from the left (``Y = O · X``),
i.e. in the parent's frame, where angular velocities are also expressed.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

# Below this rotation angle (radians) log/exp use their Taylor series.
_SMALL_ANGLE = 1e-8


def quat_from_matrix(matrices: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation matrices, with ``w >= 0``.

    Parameters
    ----------
    matrices : np.ndarray, shape (..., 3, 3)
        Rotation matrices (project noisy ones first, :func:`~qpg_cli.rotations.rotation_project`).

    Returns
    -------
    np.ndarray, shape (..., 4), float64
    """
    m = np.asarray(matrices, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ValueError(f"matrices must have shape (..., 3, 3), got {m.shape}")
    # K = 4·q·qᵀ from the matrix entries; its row with the largest diagonal entry, divided by
    # twice that entry's root, is q (Shepperd's method: no division by a small number)
    k = np.empty((*m.shape[:-2], 4, 4), dtype=np.float64)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    k[..., 0, 0] = 1 + m00 + m11 + m22
    k[..., 1, 1] = 1 + m00 - m11 - m22
    k[..., 2, 2] = 1 - m00 + m11 - m22
    k[..., 3, 3] = 1 - m00 - m11 + m22
    for (r, c), value in {
        (0, 1): m[..., 2, 1] - m[..., 1, 2],
        (0, 2): m[..., 0, 2] - m[..., 2, 0],
        (0, 3): m[..., 1, 0] - m[..., 0, 1],
        (1, 2): m[..., 0, 1] + m[..., 1, 0],
        (1, 3): m[..., 0, 2] + m[..., 2, 0],
        (2, 3): m[..., 1, 2] + m[..., 2, 1],
    }.items():
        k[..., r, c] = k[..., c, r] = value
    diagonal = np.diagonal(k, axis1=-2, axis2=-1)
    best = np.argmax(diagonal, axis=-1)[..., None]
    root = np.sqrt(np.maximum(np.take_along_axis(diagonal, best, -1), 1e-300))
    q = np.take_along_axis(k, best[..., None], -2)[..., 0, :] / (2.0 * root)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


_AXES = {"X": 1, "Y": 2, "Z": 3}


def quat_from_euler(angles: np.ndarray, order: str) -> np.ndarray:
    """Unit quaternions of intrinsic Euler angles (BVH convention, as
    :func:`~qpg_cli.rotations.euler_to_matrix`): the product of the three axis rotations,
    without building matrices (several times faster for many frames).

    Parameters
    ----------
    angles : np.ndarray, shape (..., 3)
        Degrees; ``angles[..., k]`` is about axis ``order[k]``.
    order : str
        Three axes, e.g. ``"XYZ"``.

    Returns
    -------
    np.ndarray, shape (..., 4), float64
    """
    half = np.deg2rad(np.asarray(angles, dtype=np.float64)) / 2.0
    out = None
    for k, axis in enumerate(order):
        q = np.zeros((*half.shape[:-1], 4))
        q[..., 0] = np.cos(half[..., k])
        q[..., _AXES[axis]] = np.sin(half[..., k])
        out = q if out is None else quat_mul(out, q)
    assert out is not None
    return out


def euler_quaternions(angles: np.ndarray, groups: dict[str, list[int]]) -> np.ndarray:
    """Quaternions of joints' Euler angles, each joint in its own rotation order.

    Parameters
    ----------
    angles : np.ndarray, shape (..., J, 3)
        Degrees, in each joint's declared channel order.
    groups : dict
        The joints (indices along J) of each rotation order
        (:meth:`~qpg_cli.bvh.Skeleton.joints_by_order`).

    Returns
    -------
    np.ndarray, shape (..., J, 4)
    """
    angles = np.asarray(angles, dtype=np.float64)
    out = np.empty((*angles.shape[:-1], 4))
    for order, idx in groups.items():
        out[..., idx, :] = quat_from_euler(angles[..., idx, :], order)
    return out


def quat_to_matrix(quaternions: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions.

    Parameters
    ----------
    quaternions : np.ndarray, shape (..., 4)

    Returns
    -------
    np.ndarray, shape (..., 3, 3), float64
    """
    q = np.asarray(quaternions, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a · b`` (the rotation ``b`` first, then ``a``), shape (..., 4)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_inv(q: np.ndarray) -> np.ndarray:
    """Inverses (conjugates) of unit quaternions, shape (..., 4)."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (``angle · axis``, radians, angle in [0, π]) of unit quaternions.

    Parameters
    ----------
    q : np.ndarray, shape (..., 4)
        ``q`` and ``-q`` give the same vector (the shorter way round).

    Returns
    -------
    np.ndarray, shape (..., 3), float64
    """
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    half = np.arctan2(s, q[..., 0])
    # 2·half/s, with its limit 2/w for tiny s
    scale = np.where(s > _SMALL_ANGLE, 2.0 * half / np.maximum(s, _SMALL_ANGLE), 2.0 / q[..., 0])
    return v * scale[..., None]


def quat_exp(v: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation vectors, the inverse of :func:`quat_log`.

    Parameters
    ----------
    v : np.ndarray, shape (..., 3)

    Returns
    -------
    np.ndarray, shape (..., 4), float64
    """
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)
    half = 0.5 * angle
    # sin(half)/angle, with its limit 1/2 for tiny angles
    scale = np.where(angle > _SMALL_ANGLE, np.sin(half) / np.maximum(angle, _SMALL_ANGLE), 0.5)
    out = np.empty((*v.shape[:-1], 4))
    out[..., 0] = np.cos(half)
    out[..., 1:] = v * scale[..., None]
    return out


#: Seconds: how much an angular-velocity difference (rad/s) counts against a rotation one (rad)
#: wherever two poses are compared to be joined, where a transition switches clips and which of
#: equally good search positions joins on best (docs/method.md §6.8, §7.3).
VELOCITY_WEIGHT = 0.2


def pose_difference(
    rotations_a: np.ndarray,
    velocities_a: np.ndarray,
    rotations_b: np.ndarray,
    velocities_b: np.ndarray,
    *,
    velocity_weight: float = VELOCITY_WEIGHT,
) -> np.ndarray:
    """How far apart two poses in motion are, for joining one onto the other.

    ``Σ_j |log(a_j b_j⁻¹)| + velocity_weight · Σ_j |ω_a,j − ω_b,j|`` over the joint axis: the
    rotation each joint would have to make (rad) and its angular-velocity difference (rad/s).

    Parameters
    ----------
    rotations_a, rotations_b : np.ndarray, shape (..., J, 4)
        Unit quaternions (broadcast against each other).
    velocities_a, velocities_b : np.ndarray, shape (..., J, 3)
        Angular velocities in the parents' frames, rad/s.
    velocity_weight : float
        Seconds.

    Returns
    -------
    np.ndarray, shape (...), float64
    """
    turn = quat_mul(rotations_a, quat_inv(rotations_b))
    pose = np.linalg.norm(quat_log(turn), axis=-1).sum(-1)
    speed = np.linalg.norm(
        np.asarray(velocities_a, dtype=np.float64) - np.asarray(velocities_b, dtype=np.float64),
        axis=-1,
    ).sum(-1)
    return pose + velocity_weight * speed


def pose_keys(
    rotations: np.ndarray, *, frames: np.ndarray, first: np.ndarray, last: np.ndarray, fps: float
) -> np.ndarray:
    """Each joint's rotation and angular velocity at some frames of a clip, as one array.

    The velocity is the central difference of the frames before and after, one-sided where
    the frame is the first or last of its take (``first``, ``last``), as playback's switch
    measures it.

    Parameters
    ----------
    rotations : np.ndarray, shape (T, J, 4)
        Unit quaternions of every frame.
    frames : np.ndarray of int, shape (n,)
        The frames wanted.
    first, last : int or np.ndarray of int, shape (n,)
        The first and last frame of each one's take.
    fps : float
        Frame rate.

    Returns
    -------
    np.ndarray, shape (n, J, 7), float64
        ``[w, x, y, z, ωx, ωy, ωz]``.
    """
    frames = np.asarray(frames, dtype=np.int64)
    before = np.maximum(frames - 1, np.asarray(first, dtype=np.int64))
    after = np.minimum(frames + 1, np.asarray(last, dtype=np.int64))
    q = np.asarray(rotations, dtype=np.float64)
    span = np.maximum(after - before, 1).astype(np.float64)
    omega = quat_log(quat_mul(q[after], quat_inv(q[before]))) * (fps / span)[:, None, None]
    return np.concatenate([q[frames], omega], axis=-1)


def halflife_to_damping(halflife: float) -> float:
    """The decay rate ``y = 2·ln 2 / halflife`` (1/s) of a critically damped spring whose offset
    envelope halves every ``halflife`` seconds."""
    if not halflife > 0:
        raise ValueError(f"halflife must be positive, got {halflife}")
    return 2.0 * math.log(2.0) / halflife


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of (..., 3) vectors (``np.cross`` is slow on small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _inverse_left_jacobian(phi: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``J⁻¹(φ) v`` for the left Jacobian ``J`` of the rotation-vector exponential, the map from
    a rotation vector's rate to the angular velocity it gives (``d exp(φ)/dt · exp(φ)⁻¹ = J φ'``):
    ``J⁻¹ v = v − ½ φ×v + (1/θ² − (1 + cos θ) / (2θ sin θ)) φ×(φ×v)``, θ = |φ|."""
    theta = np.linalg.norm(phi, axis=-1, keepdims=True)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    coef = np.where(
        small, 1.0 / 12.0, 1.0 / safe**2 - (1 + np.cos(safe)) / (2 * safe * np.sin(safe))
    )
    cross = _cross(phi, v)
    return v - 0.5 * cross + coef * _cross(phi, cross)


def inertialize_pose_transition(
    *,
    src_rotation: np.ndarray,
    src_velocity: np.ndarray,
    dst_rotation: np.ndarray,
    dst_velocity: np.ndarray,
    src_acceleration: np.ndarray | None = None,
    dst_acceleration: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The offset that carries the outgoing motion into the incoming one at a switch.

    The output after the switch is ``exp(o(t)) · dst(t)``; its angular velocity is
    ``J(o) o' + R(o) ω_dst`` (``R(o)`` the offset's rotation, ``J`` the left Jacobian of the
    exponential), so the offset's rate and second rate at the switch are solved for the output
    to have the outgoing motion's velocity (and acceleration) there exactly, also for large
    offsets (the acceleration to first order in the offset's rate).

    Parameters
    ----------
    src_rotation : np.ndarray, shape (..., 4)
        Where the outgoing motion is at the switch (quaternions).
    src_velocity : np.ndarray, shape (..., 3)
        Its angular velocity there (rad/s, parent frame).
    dst_rotation : np.ndarray, shape (..., 4)
        The incoming motion's rotation at the switch.
    dst_velocity : np.ndarray, shape (..., 3)
        Its angular velocity there.
    src_acceleration, dst_acceleration : np.ndarray, shape (..., 3), optional
        Their angular accelerations (rad/s²), to carry the acceleration across too.

    Returns
    -------
    offset : np.ndarray, shape (..., 3)
        ``x₀ = log(src · dst⁻¹)``: the rotation vector that, applied from the left to the
        incoming rotation, gives the outgoing one. Zero when they are equal.
    offset_velocity : np.ndarray, shape (..., 3)
        ``v₀ = J(x₀)⁻¹ (ω_src − R ω_dst)`` (``ω_src − ω_dst`` for a small offset).
    offset_acceleration : np.ndarray, shape (..., 3), or None
        ``a₀ = J(x₀)⁻¹ (α_src − R α_dst − (ω_src − R ω_dst) × R ω_dst)``, when both
        accelerations are given.
    """
    offset = quat_log(quat_mul(src_rotation, quat_inv(dst_rotation)))
    turn = quat_to_matrix(quat_exp(offset))
    src_velocity = np.asarray(src_velocity, np.float64)
    carried = np.einsum("...ij,...j->...i", turn, np.asarray(dst_velocity, np.float64))
    rate = src_velocity - carried  # the offset's own angular velocity at the switch
    velocity = _inverse_left_jacobian(offset, rate)
    acceleration = None
    if src_acceleration is not None and dst_acceleration is not None:
        dst_acc = np.einsum("...ij,...j->...i", turn, np.asarray(dst_acceleration, np.float64))
        wanted = np.asarray(src_acceleration, np.float64) - dst_acc - _cross(rate, carried)
        acceleration = _inverse_left_jacobian(offset, wanted)
    return offset, velocity, acceleration


def decay_offset(
    *,
    offset: np.ndarray,
    offset_velocity: np.ndarray,
    times: np.ndarray,
    halflife: float,
    offset_acceleration: np.ndarray | None = None,
) -> np.ndarray:
    """A transition offset decaying by a critically damped spring.

    ``x(t) = (x₀ + (v₀ + x₀·y)·t + c·t²)·e^(−y·t)`` with ``y`` from
    :func:`halflife_to_damping`. With ``c = 0`` (no acceleration given) this is the critically
    damped spring: it starts at the offset ``x₀`` with the velocity ``v₀``, so the pose and its
    velocity are continuous across the switch, and vanishes smoothly. With an acceleration
    offset ``a₀``, ``c = (a₀ + 2y·v₀ + y²·x₀) / 2`` makes ``x''(0) = a₀`` as well, so the
    acceleration is continuous too and the switch adds no jerk spike.

    Parameters
    ----------
    offset, offset_velocity : np.ndarray, shape (..., 3)
        ``x₀`` and ``v₀`` (:func:`inertialize_pose_transition`).
    times : np.ndarray, shape (T,)
        Seconds since the switch (0 is the switch itself).
    halflife : float
        Seconds.
    offset_acceleration : np.ndarray, shape (..., 3), optional
        ``a₀``.

    Returns
    -------
    np.ndarray, shape (T, ..., 3), float64
    """
    y = halflife_to_damping(halflife)
    t = np.asarray(times, dtype=np.float64).reshape((-1,) + (1,) * np.ndim(offset))
    x0 = np.asarray(offset, dtype=np.float64)
    v0 = np.asarray(offset_velocity, dtype=np.float64)
    c = 0.0 if offset_acceleration is None else (offset_acceleration + 2 * y * v0 + y * y * x0) / 2
    return (x0 + (v0 + x0 * y) * t + c * t * t) * np.exp(-y * t)


# Euler angles, written continuously --------------------------------------------------------------


def _wrapped(d: np.ndarray) -> np.ndarray:
    """Angle differences (degrees) brought into [-180, 180)."""
    return (d + 180.0) % 360.0 - 180.0


def euler_alternate(angles: np.ndarray) -> np.ndarray:
    """The other Euler triple of the same rotations: ``(a + 180, 180 − b, c + 180)``, degrees.

    For every Tait-Bryan order ``R_i(a) R_j(b) R_k(c) = R_i(a + π) R_j(π − b) R_k(c + π)``.

    Parameters
    ----------
    angles : np.ndarray, shape (..., 3)

    Returns
    -------
    np.ndarray, shape (..., 3), float64
    """
    a = np.asarray(angles, dtype=np.float64)
    return np.stack([a[..., 0] + 180.0, 180.0 - a[..., 1], a[..., 2] + 180.0], axis=-1)


def continuous_euler(angles: np.ndarray, *, start: np.ndarray | None = None) -> np.ndarray:
    """Euler angles of a rotation sequence made continuous in time, degrees.

    Each frame keeps its rotation but takes, of its two Euler triples (:func:`euler_alternate`)
    and their 360° turns, the one nearest the previous frame's, so that the channels of a BVH
    show no ±180° or 360° jumps where the rotation itself moves smoothly.

    Parameters
    ----------
    angles : np.ndarray, shape (T, ..., 3)
        Any Euler triples of one order (e.g. :func:`~qpg_cli.rotations.matrix_to_euler`'s).
    start : np.ndarray, shape (..., 3), optional
        The triples of the frame before the first: the first frame is then written nearest to
        it. Without it the first frame is kept as given.

    Returns
    -------
    np.ndarray, shape (T, ..., 3), float64
    """
    a = np.asarray(angles, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] != 3:
        raise ValueError(f"angles must have shape (T, ..., 3), got {a.shape}")
    if start is not None:
        a = np.concatenate([np.asarray(start, dtype=np.float64)[None], a])
    if len(a) > 1:
        alt = euler_alternate(a)
        same = np.abs(_wrapped(a[1:] - a[:-1])).sum(axis=-1)
        other = np.abs(_wrapped(a[1:] - alt[:-1])).sum(axis=-1)
        # parity of the family changes so far: odd frames take their other triple
        flips = np.concatenate([np.zeros((1, *same.shape[1:]), bool), other < same])
        odd = (np.cumsum(flips, axis=0) % 2).astype(bool)
        a = np.where(odd[..., None], alt, a)
        a = np.unwrap(a, period=360.0, axis=0)
    return a[1:] if start is not None else a


def _outgoing(out: np.ndarray, t0: int, dt: float) -> tuple[np.ndarray, ...]:
    """Where the output before frame ``t0`` would be at ``t0``, with its angular velocity and
    acceleration there: the parabola through its last three frames (fewer: lower order), in the
    tangent space at its last frame."""
    last = out[t0 - 1]
    back = [quat_log(quat_mul(out[t0 - k], quat_inv(last))) for k in (2, 3) if t0 - k >= 0]
    zero = np.zeros((*last.shape[:-1], 3))
    if len(back) == 2:  # frames -1, -2, -3 at 0, r2, r3: the parabola at 0 (frame t0)
        r2, r3 = back
        return (
            quat_mul(quat_exp(r3 - 3 * r2), last),
            (3 * r3 - 8 * r2) / (2 * dt),
            (r3 - 2 * r2) / dt**2,
        )
    if back:
        return quat_mul(quat_exp(-back[0]), last), -back[0] / dt, zero
    return last, zero, zero


def _incoming(q0: np.ndarray, q1: np.ndarray, q2: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    """Angular velocity and acceleration of a clip at its first frame ``q0``, from it and its
    next two frames (the parabola through them)."""
    d1 = quat_log(quat_mul(q1, quat_inv(q0)))
    d2 = quat_log(quat_mul(q2, quat_inv(q0)))
    return (4 * d1 - d2) / (2 * dt), (d2 - 2 * d1) / dt**2


def inertialize_clips(
    *,
    rotations: np.ndarray,
    starts: list[int],
    following: np.ndarray,
    dt: float,
    halflife: float,
    match_acceleration: bool = True,
) -> np.ndarray:
    """Join clips of joint rotations played one after another by inertialized transitions.

    At each clip start ``t0`` the outgoing output is carried on (the parabola through its last
    three frames) to where it would be at ``t0``; the offset from there to the incoming clip's
    first frame, and the differences of their angular velocities (and accelerations), decay
    over the new clip (:func:`decay_offset`) until the next start. Frames before the first
    start are returned unchanged, bit for bit.

    Parameters
    ----------
    rotations : np.ndarray, shape (T, J, 4)
        The clips' own rotations, concatenated (quaternions).
    starts : list of int
        Frames where a new clip starts, ascending, each in ``1 .. T - 1``.
    following : np.ndarray, shape (len(starts), 2, J, 4)
        Each incoming clip's two source frames after its first (also where the clip is shorter):
        its velocity and acceleration there.
    dt : float
        Seconds per frame.
    halflife : float
        Half-life of the offsets' decay (s).
    match_acceleration : bool
        Carry the acceleration across each switch too (else only pose and velocity).

    Returns
    -------
    np.ndarray, shape (T, J, 4), float64
    """
    q = np.asarray(rotations, dtype=np.float64)
    if not starts:
        return q.copy()
    ends = [*starts[1:], len(q)]
    y = halflife_to_damping(halflife)
    # each clip's offset polynomial (x0 + p1·t + c·t²) e^(−y·t), from the output's last three
    # frames before its start, which only the previous clip's offset shapes
    coefficients = np.zeros((len(starts), 3, *q.shape[1:-1], 3))

    def output(frames: np.ndarray, known: int) -> np.ndarray:
        """The output at ``frames``, each in one of the first ``known`` clips or before them."""
        clip = np.searchsorted(np.asarray(starts[:known]), frames, side="right") - 1
        t = ((frames - np.asarray(starts)[np.maximum(clip, 0)]) * dt)[:, None, None]
        x0, p1, c = (
            np.where((clip >= 0)[:, None, None], coefficients[clip, i], 0.0) for i in range(3)
        )
        offset = (x0 + p1 * t + c * t * t) * np.exp(-y * t)
        return quat_mul(quat_exp(offset), q[frames])

    for t0, t1 in zip(starts, ends, strict=True):
        if not 0 < t0 < t1 <= len(q):
            raise ValueError(f"clip starts must ascend inside 1 .. {len(q) - 1}, got {starts}")
    # the incoming clips' velocities and accelerations, all at once
    first = q[np.asarray(starts)]
    dst_velocities, dst_accelerations = _incoming(first, following[:, 0], following[:, 1], dt)
    for k, t0 in enumerate(starts):
        last = output(np.arange(max(t0 - 3, 0), t0), k)
        src, src_velocity, src_acceleration = _outgoing(last, len(last), dt)
        x0, v0, a0 = inertialize_pose_transition(
            src_rotation=src,
            src_velocity=src_velocity,
            dst_rotation=first[k],
            dst_velocity=dst_velocities[k],
            src_acceleration=src_acceleration if match_acceleration else None,
            dst_acceleration=dst_accelerations[k] if match_acceleration else None,
        )
        c = np.zeros_like(x0) if a0 is None else (a0 + 2 * y * v0 + y * y * x0) / 2
        coefficients[k] = (x0, v0 + y * x0, c)
    # every clip's offset at once (decay_offset's formula, vectorised over the clips)
    out = q.copy()
    frames = np.arange(starts[0], len(q))
    out[frames] = output(frames, len(starts))
    return out


# Clip edges ---------------------------------------------------------------------------------------


def ease_times(n_frames: int, *, window: float) -> np.ndarray:
    """Source times (in frames) that ease a clip in from rest and out to rest.

    Inside, frame ``t`` plays source time ``t``. Over the first ``W = window`` frames the clip
    plays ``s(t) = t + W·(1 − t/W)³/3`` and over the last ``W`` frames ``s(t) = t − W·u³/3``
    with ``u`` the share of the last window gone by: the speed of playback rises from 0 to 1
    and falls from 1 to 0 (``s' = 1 − (1 − t/W)²`` and ``1 − u²``), with a continuous
    acceleration where a window meets the inside. A clip of at most ``2W`` frames shares its
    length between the two windows.

    Parameters
    ----------
    n_frames : int
    window : float
        Frames of each window (e.g. 24 at 60 fps: 0.4 s).

    Returns
    -------
    np.ndarray, shape (n_frames,), float64
        Within ``[0, n_frames - 1]``; exactly ``t`` (integers) outside the windows.
    """
    t = np.arange(n_frames, dtype=np.float64)
    w = min(float(window), (n_frames - 1) / 2.0)
    if w <= 0:
        return t
    head = t < w
    t[head] += w * (1.0 - t[head] / w) ** 3 / 3.0
    start = (n_frames - 1) - w
    tail = t > start
    u = (np.arange(n_frames, dtype=np.float64)[tail] - start) / w
    t[tail] = np.arange(n_frames, dtype=np.float64)[tail] - w * u**3 / 3.0
    return t


def ease_edge_rotations(
    n_frames: int, *, window: float, matrices_at: Callable[[np.ndarray], np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """The frames of a clip eased in and out (:func:`ease_times`) that play another time than
    their own, and their rotations at that time.

    Only the frames the eased times lie between are asked for, so a caller converts (projects,
    decodes) just those.

    Parameters
    ----------
    n_frames : int
    window : float
        Frames of each window.
    matrices_at : callable
        ``matrices_at(rows)``: the clip's rotation matrices at frames ``rows`` (ascending),
        shape (len(rows), J, 3, 3).

    Returns
    -------
    moved : np.ndarray, shape (N,), int64
        The frames eased (none when the clip is too short or ``window`` is 0).
    matrices : np.ndarray, shape (N, J, 3, 3), float64
        Their rotations, spherically interpolated between the neighbouring frames.
    """
    times = ease_times(n_frames, window=window)
    moved = np.flatnonzero(times != np.arange(n_frames))
    if not len(moved):
        return moved, np.empty((0, 0, 3, 3))
    below = np.floor(times[moved]).astype(np.int64)  # within [0, n - 1], as the times
    near = np.unique(np.concatenate([below, np.minimum(below + 1, n_frames - 1)]))
    at = matrices_at(near)
    q = np.zeros((n_frames, *at.shape[1:-2], 4))
    q[near] = quat_from_matrix(at)
    return moved, quat_to_matrix(sample_rotations(q, times[moved]))


def sample_rotations(rotations: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Rotations at fractional frame times, spherically interpolated between neighbours.

    Parameters
    ----------
    rotations : np.ndarray, shape (T, ..., 4)
        Quaternions per frame.
    times : np.ndarray, shape (N,)
        Frame times in ``[0, T - 1]``; an integer time gives that frame exactly.

    Returns
    -------
    np.ndarray, shape (N, ..., 4), float64
    """
    q = np.asarray(rotations, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    i0 = np.clip(np.floor(times).astype(np.int64), 0, len(q) - 1)
    i1 = np.minimum(i0 + 1, len(q) - 1)
    w = (times - i0).reshape((-1,) + (1,) * (q.ndim - 1))
    step = quat_log(quat_mul(quat_inv(q[i0]), q[i1]))  # the shorter way from frame i0 to i1
    out = quat_mul(q[i0], quat_exp(w * step))
    exact = w.reshape(-1) == 0
    out[exact] = q[i0[exact]]
    return out
