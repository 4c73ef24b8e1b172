"""The motion synthesizer of the demo corpus: BEAT-skeleton gestures driven by a take's plan.

Beats and semantic gestures are wrist targets (two-bone IK on each arm) over a body that sways,
breathes and nods with the beats; the arms sway a little and the elbows swivel between strokes,
the hands and shoulders move as :mod:`.hands` says, and the legs are still.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.special import ndtr

from ..beat_skeleton import beat_skeleton
from ..bvh import Skeleton
from ..kinematics import forward_kinematics, forward_kinematics_rotations
from ..rotations import euler_to_matrix, matrix_to_euler
from .hands import hand_motion, shoulder_motion, stroke_pulse
from .plan import FPS, TakePlan
from .randomness import HAND_STREAM, MOTION_STREAM, smooth_noise, take_rng
from .speakers import DemoSpeaker, demo_speaker

# Wrist targets relative to the shoulder joint, in arm lengths (upper arm + forearm), world axes
# (x to the character's left, y up, z forward), written for the right arm; x is mirrored for
# the left arm.
_REST = np.array([-0.08, -0.965, 0.05])  # arm hanging beside the hips
_HOLD = np.array([-0.02, -0.50, 0.55])  # gesture space in front of the belly
_SEMANTIC_TARGETS = {
    "big": np.array([-0.75, -0.28, 0.45]),
    "small": np.array([0.28, -0.42, 0.55]),
    "me": np.array([0.30, -0.16, 0.24]),
    "you": np.array([0.08, -0.05, 0.95]),
    "up": np.array([-0.20, 0.70, 0.25]),
}
_PREPARATION = 1.0  # seconds for the hands to rise into gesture space (or return to rest)
_REST_GAP = 0.6  # pauses at least this long (s) let the hands return to rest
_SWAY = (0.015, 0.035, 0.25)  # idle sway at rest and in gesture space (arm lengths), time scale (s)
_POLE = np.array([-0.45, -0.55, -0.7])  # elbows point back, down and out
_SWIVEL = (20.0, 0.25)  # elbow swivel about the shoulder-wrist line: std (deg), time scale (s)


def _mirror(side: str, v: np.ndarray) -> np.ndarray:
    """A right-arm vector for ``side`` (mirror x for the left arm)."""
    return v if side == "right" else v * np.array([-1.0, 1.0, 1.0])


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vectors ``a`` (3,) to ``b`` (..., 3); (..., 3, 3)."""
    v = np.cross(a, b)
    c = b @ a
    k = np.zeros((*v.shape[:-1], 3, 3))
    k[..., 0, 1], k[..., 0, 2] = -v[..., 2], v[..., 1]
    k[..., 1, 0], k[..., 1, 2] = v[..., 2], -v[..., 0]
    k[..., 2, 0], k[..., 2, 1] = -v[..., 1], v[..., 0]
    return np.eye(3) + k + (k @ k) / (1.0 + c)[..., None, None]


def _envelope(t: np.ndarray, blocks: Sequence[tuple[float, float]], ramp: float) -> np.ndarray:
    """1 inside each block, smooth (smoothstep) ramps of ``ramp`` seconds outside, 0 far off."""
    out = np.zeros_like(t)
    for a, b in blocks:
        x = np.clip(np.minimum(t - (a - ramp), (b + ramp) - t) / ramp, 0.0, 1.0)
        out = np.maximum(out, x * x * (3.0 - 2.0 * x))
    return out


def _blocks(spans: Sequence[tuple[float, float]], *, gap: float) -> list[tuple[float, float]]:
    """Merge spans whose gap is shorter than ``gap``."""
    merged: list[list[float]] = []
    for a, b in spans:
        if merged and a - merged[-1][1] < gap:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    return [(a, b) for a, b in merged]


def _two_bone_ik(
    shoulder: np.ndarray,
    target: np.ndarray,
    pole: np.ndarray,
    l1: float,
    l2: float,
    swivel: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Elbow and (reachable) wrist positions, both (T, 3), for wrist targets (T, 3).

    The elbow lies in the plane of the shoulder-wrist line and ``pole`` (3,), turned about that
    line by ``swivel`` (T,) radians when given.
    """
    d = target - shoulder
    dist = np.linalg.norm(d, axis=1, keepdims=True)
    u = d / np.maximum(dist, 1e-9)
    dist = np.clip(dist, abs(l1 - l2) + 0.05 * min(l1, l2), 0.995 * (l1 + l2))
    x = (l1**2 - l2**2 + dist**2) / (2.0 * dist)
    r = np.sqrt(np.maximum(l1**2 - x**2, 0.0))
    p = pole - (u @ pole)[:, None] * u
    p /= np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)
    if swivel is not None:
        p = np.cos(swivel)[:, None] * p + np.sin(swivel)[:, None] * np.cross(u, p)
    return shoulder + x * u + r * p, shoulder + dist * u


_SHOULDER_CHAIN = (
    "Hips",
    "Spine",
    "Spine1",
    "Spine2",
    "Spine3",
    "RightShoulder",
    "RightArm",
    "LeftShoulder",
    "LeftArm",
)


def demo_skeleton(speaker: int | str | DemoSpeaker) -> Skeleton:
    """The BEAT skeleton scaled to a demo speaker's body size."""
    return beat_skeleton(scale=demo_speaker(speaker).scale)


def synthesize_motion(plan: TakePlan) -> np.ndarray:
    """The BVH channel values of a take.

    Parameters
    ----------
    plan : TakePlan

    Returns
    -------
    np.ndarray, shape (plan.num_frames, 228), float64
        One row per frame at 120 fps, columns in the order of :func:`demo_skeleton`
        (Hips position in cm, then every joint's X, Y, Z rotation in degrees).
    """
    rng = take_rng(plan.speaker, plan.take, plan.seed, MOTION_STREAM)
    skel = demo_skeleton(plan.speaker)
    names = skel.names
    idx = {n: i for i, n in enumerate(names)}
    n = plan.num_frames
    t = np.arange(n) / FPS
    spk = plan.speaker
    dominant = spk.hand
    other = "left" if dominant == "right" else "right"

    angles = np.zeros((n, len(names), 3))
    root = np.zeros((n, 3))

    # Body: a slight forward lean, slow sway, breathing; the head nods with the beats.
    sway_root = smooth_noise(rng, n, seconds=1.5, fps=FPS, channels=2)
    root[:, 0], root[:, 2] = 0.5 * sway_root[:, 0], 0.3 * sway_root[:, 1]
    angles[:, idx["Hips"], 1] = 1.5 * smooth_noise(rng, n, seconds=2.0, fps=FPS)[:, 0]
    breath = np.sin(2 * np.pi * 0.25 * t + rng.uniform(0, 2 * np.pi))
    beat_times = np.array([s.time for s in plan.strokes if s.kind == "beat"])
    nod = np.zeros(n)
    if beat_times.size:
        # Gaussian bumps just after each stroke (sum over strokes near each frame).
        d = t[None, :] - (beat_times[:, None] + 0.05)
        nod = np.exp(-0.5 * (d / 0.08) ** 2).sum(axis=0)
    spine = smooth_noise(rng, n, seconds=1.2, fps=FPS, channels=9).reshape(n, 3, 3)
    for k, (name, lean, sway) in enumerate(
        (("Spine", 3.0, 1.0), ("Spine1", 2.0, 0.6), ("Spine2", 1.0, 0.4))
    ):
        angles[:, idx[name]] = sway * spine[:, k] * (1.0, 1.0, 0.5)
        angles[:, idx[name], 0] += lean + 0.4 * nod
    angles[:, idx["Spine3"], 0] = 0.6 * breath
    head = smooth_noise(rng, n, seconds=0.8, fps=FPS, channels=9).reshape(n, 3, 3)
    for k, (name, amp) in enumerate((("Neck", 2.0), ("Neck1", 1.5), ("Head", 1.5))):
        angles[:, idx[name]] = amp * head[:, k]
    angles[:, idx["Head"], 0] += 4.0 * nod - 2.0
    for onset, end in plan.head_shakes:
        env = ndtr((t - onset) / 0.05) * (1.0 - ndtr((t - (end + 0.15)) / 0.08))
        angles[:, idx["Neck1"], 1] += 14.0 * np.sin(2 * np.pi * 3.2 * (t - onset)) * env
    # Gesture space: the hands rise before a phrase and rest in long pauses.
    spans = [(a - 0.15, b + 0.2) for a, b in plan.phrases]
    env = {
        dominant: _envelope(t, _blocks(spans, gap=_REST_GAP), _PREPARATION),
        other: _envelope(
            t,
            _blocks(
                [s for s, two in zip(spans, plan.two_handed, strict=True) if two], gap=_REST_GAP
            ),
            _PREPARATION,
        ),
    }

    # Shoulders lift with the strokes; wrists and fingers take the gesture's hand shapes.
    hand_rng = take_rng(plan.speaker, plan.take, plan.seed, HAND_STREAM)
    for name, values in shoulder_motion(plan, env, hand_rng).items():
        angles[:, idx[name]] = values
    for name, values in hand_motion(plan, env, hand_rng).items():
        angles[:, idx[name]] = values

    # Hips, spine and shoulders are final now: place the shoulder joints (forward kinematics
    # of that chain alone; the arms hang from it).
    chain = [idx[c] for c in _SHOULDER_CHAIN]
    chain_parents = np.array([chain.index(p) if p >= 0 else -1 for p in skel.parents[chain]])
    local = euler_to_matrix(angles[:, chain], "XYZ")
    glob_chain = forward_kinematics_rotations(parents=chain_parents, rotations=local)
    pos_chain = forward_kinematics(
        parents=chain_parents, offsets=skel.offsets[chain], rotations=local, root_positions=root
    )
    glob = {name: glob_chain[:, k] for k, name in enumerate(_SHOULDER_CHAIN)}
    pos = {name: pos_chain[:, k] for k, name in enumerate(_SHOULDER_CHAIN)}

    hold = np.zeros((n, 3))
    if plan.phrases:
        centres = np.array([(a + b) / 2 for a, b in plan.phrases])
        jit = np.array(plan.holds)
        for k in range(3):
            hold[:, k] = np.interp(t, centres, jit[:, k])

    for side in ("right", "left"):
        prefix = side.capitalize()
        sh, arm, fore, hand = (prefix + s for s in ("Shoulder", "Arm", "ForeArm", "Hand"))
        l1 = float(np.linalg.norm(skel.offsets[idx[fore]]))
        l2 = float(np.linalg.norm(skel.offsets[idx[hand]]))
        length = l1 + l2
        g = env[side][:, None]
        base = _REST + g * (_HOLD - _REST + hold)
        target = _mirror(side, base)
        target = target + 0.012 * smooth_noise(rng, n, seconds=0.7, fps=FPS, channels=3)
        # Idle sway: real arms are almost never still, between strokes too.
        sway = _SWAY[0] + (_SWAY[1] - _SWAY[0]) * g
        target = target + sway * smooth_noise(rng, n, seconds=_SWAY[2], fps=FPS, channels=3)
        amp_side = 1.0 if side == dominant else 0.7
        for s in plan.strokes:
            if s.kind != "beat" or (side != dominant and s.hands != "both"):
                continue
            lo, hi = np.searchsorted(t, [s.time - 0.6, s.time + 1.0])
            tt = t[lo:hi] - s.time
            # Fast descent (speed peak at the stroke time), slower recovery.
            shape = stroke_pulse(tt)
            target[lo:hi] += (
                amp_side * s.amplitude * shape[:, None] * _mirror(side, np.array(s.direction))
            )
        for s in plan.strokes:
            if s.kind == "beat" or (side != dominant and s.hands != "both"):
                continue
            word = plan.words[s.word]
            w = ndtr((t - s.time) / 0.07) * (1.0 - ndtr((t - (word.end + 0.15)) / 0.15))
            goal = _mirror(side, _SEMANTIC_TARGETS[s.kind] + s.amplitude * np.array(s.direction))
            target = (1.0 - w[:, None]) * target + w[:, None] * goal

        shoulder = pos[arm]
        # The elbow swivels about the shoulder-wrist line, which turns the upper arm without
        # moving the wrist.
        swivel = np.deg2rad(_SWIVEL[0]) * smooth_noise(rng, n, seconds=_SWIVEL[1], fps=FPS)[:, 0]
        elbow, wrist = _two_bone_ik(
            shoulder, shoulder + length * target, _mirror(side, _POLE), l1, l2, swivel
        )
        g_sh = glob[sh]
        rest_arm = skel.offsets[idx[fore]] / l1
        rest_fore = skel.offsets[idx[hand]] / l2
        d_arm = np.einsum("tji,tj->ti", g_sh, (elbow - shoulder) / l1)
        r_arm = _rotation_between(rest_arm, d_arm / np.linalg.norm(d_arm, axis=1, keepdims=True))
        g_arm = g_sh @ r_arm
        d_fore = np.einsum("tji,tj->ti", g_arm, (wrist - elbow) / l2)
        r_fore = _rotation_between(
            rest_fore, d_fore / np.linalg.norm(d_fore, axis=1, keepdims=True)
        )
        angles[:, idx[arm]] = matrix_to_euler(r_arm, "XYZ")
        angles[:, idx[fore]] = matrix_to_euler(r_fore, "XYZ")

    return np.concatenate([root, angles.reshape(n, -1)], axis=1)
