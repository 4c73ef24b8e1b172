"""Hands and shoulders of the demo corpus: wrist, finger and shoulder angles from a take's plan.

A hand is driven by nine parameters (:data:`HAND_PARAMETERS`): the flexion of each finger, the
spread of the fingers and the wrist's three angles. Each finger flexes by one synergy, all of its
joints together and the outer ones less, as real fingers curl, and spreading fans the four
fingers apart at their bases. The parameters follow the gesture: a relaxed curl with the arms at
rest, a slightly opened hand in gesture space, the speaker's beat shape (:class:`HandStyle`: a
pinch or a loose fist) around every beat stroke, with a tightening of the fingers and a flick of
the wrist at the stroke itself, open spread palms for "big", thumb and index pinched for
"small", an index finger pointing for "you", "me" and "up" (:data:`SEMANTIC_HANDS`). Smooth
noise (one grip shared by the fingers, one per finger, the spread, the wrist) keeps the hands
alive, less in a deliberate shape. The shoulders lift a little with the strokes, more for "big"
and "up", and with breathing. The finger tips (``*4``, which only carry End Sites) stay at zero.

Amplitudes and speeds follow a real BEAT take; docs/history.md §5 compares the two.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

from .plan import FPS, TakePlan
from .randomness import smooth_noise

#: The parameters of a hand (degrees, right hand; the left hand mirrors them).
HAND_PARAMETERS = (
    "thumb",
    "index",
    "middle",
    "ring",
    "pinky",
    "spread",
    "wrist twist",
    "wrist deviation",
    "wrist flexion",
)
_CURL = slice(0, 5)  # flexion of the five fingers at their base joint
_SPREAD = 5
_WRIST = slice(6, 9)

# Hand shapes as offsets from the relaxed pose (degrees, in the order of HAND_PARAMETERS): a
# finger's value is the extra flexion of its base joint (negative: straighter).
_SHAPES: dict[str, tuple[float, ...]] = {
    "rest": (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    "hold": (-2.0, -4.0, -4.0, -3.0, -2.0, 2.0, 0.0, 0.0, -5.0),
    "open": (-8.0, -12.0, -18.0, -20.0, -22.0, 16.0, 0.0, -3.0, -12.0),
    "point": (6.0, -10.0, 21.0, 22.0, 24.0, -3.0, 0.0, 0.0, -3.0),
    "pinch": (22.0, 32.0, 4.0, 7.0, 9.0, -3.0, 0.0, 0.0, 6.0),
    "fist": (8.0, 15.0, 21.0, 22.0, 24.0, -3.0, 0.0, 0.0, 6.0),
}

#: The hand shape each semantic gesture takes (the others keep the shape of the moment).
SEMANTIC_HANDS = {"big": "open", "small": "pinch", "you": "point", "me": "point", "up": "point"}

# Per finger joint (right hand), the angles (x, y, z) it turns per degree of its finger's
# flexion: base, middle and outer joint flex together, the outer one least (half to three
# quarters of the middle joint, the ratios of the real take's spreads); the metacarpals cup the
# palm a little. The thumb's gains bring its tip onto the index tip in the pinch.
_FLEXION_GAINS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "RightHandThumb1": ("thumb", (0.45, -0.1, 1.0)),
    "RightHandThumb2": ("thumb", (0.0, 0.0, 0.4)),
    "RightHandThumb3": ("thumb", (0.0, 0.0, 0.2)),
    "RightHandIndex": ("index", (-0.15, 0.0, 0.0)),
    "RightHandIndex1": ("index", (0.0, 0.0, 1.0)),
    "RightHandIndex2": ("index", (0.0, 0.0, 0.65)),
    "RightHandIndex3": ("index", (0.0, 0.0, 0.42)),
    "RightHandMiddle1": ("middle", (0.0, 0.0, 1.0)),
    "RightHandMiddle2": ("middle", (0.0, 0.0, 0.68)),
    "RightHandMiddle3": ("middle", (0.0, 0.0, 0.38)),
    "RightHandRing": ("ring", (-0.25, 0.0, 0.0)),
    "RightHandRing1": ("ring", (0.0, 0.0, 1.0)),
    "RightHandRing2": ("ring", (0.0, 0.0, 0.66)),
    "RightHandRing3": ("ring", (0.0, 0.0, 0.34)),
    "RightHandPinky": ("pinky", (-0.18, 0.0, 0.0)),
    "RightHandPinky1": ("pinky", (0.0, 0.0, 1.0)),
    "RightHandPinky2": ("pinky", (0.0, 0.0, 0.8)),
    "RightHandPinky3": ("pinky", (0.0, 0.0, 0.6)),
}
# Spreading turns the base joints in the plane of the palm (Y), index and pinky the most.
_SPREAD_GAINS = {
    "RightHandIndex1": 0.8,
    "RightHandMiddle1": 0.15,
    "RightHandRing1": -0.4,
    "RightHandPinky1": -0.8,
}

# Relaxed pose (degrees, XYZ) of the right hand; the left hand mirrors it (X, -Y, -Z).
_RELAXED_RIGHT: dict[str, tuple[float, float, float]] = {
    "RightHand": (0.0, 0.0, 8.0),
    "RightHandMiddle1": (2.0, -4.0, 20.0),
    "RightHandMiddle2": (0.0, 0.0, 24.0),
    "RightHandMiddle3": (0.0, 0.0, 14.0),
    "RightHandRing": (-5.0, -1.5, -1.0),
    "RightHandRing1": (1.0, -6.0, 24.0),
    "RightHandRing2": (-1.0, 0.0, 26.0),
    "RightHandRing3": (0.0, 0.0, 14.0),
    "RightHandPinky": (-5.0, -2.0, -1.0),
    "RightHandPinky1": (-2.0, -6.0, 26.0),
    "RightHandPinky2": (-3.0, 0.0, 28.0),
    "RightHandPinky3": (-3.0, 0.0, 18.0),
    "RightHandIndex": (-3.0, 5.0, 1.0),
    "RightHandIndex1": (8.0, -16.0, 14.0),
    "RightHandIndex2": (1.0, 0.0, 18.0),
    "RightHandIndex3": (1.0, 0.0, 12.0),
    "RightHandThumb1": (45.0, 4.0, 2.0),
    "RightHandThumb2": (0.0, -4.0, 4.0),
    "RightHandThumb3": (3.0, -5.0, 9.0),
}
_MIRROR = np.array([1.0, -1.0, -1.0])  # right-hand angles to left-hand ones

# Noise (degrees at a fidget of 1) and its time scale (s): a grip shared by all fingers, each
# finger alone, the spread and the wrist's twist, deviation and flexion.
_GRIP_NOISE = (2.5, 0.3)
_FINGER_NOISE = (2.5, 0.18)
_FINGER_MOBILITY = np.array([0.8, 0.7, 1.0, 1.0, 1.0])  # thumb to pinky: the thumb moves least
_SPREAD_NOISE = (1.5, 0.4)
_WRIST_NOISE = ((1.5, 5.0, 7.0), 0.22)
_AT_REST = 0.6  # noise with the arms at rest, relative to gesture space
_HELD = 0.6  # how much less noise in a semantic gesture's hand shape

_BEAT_SHAPE = 0.6  # how far a beat takes the hand into the speaker's beat shape
_UNIT_BEAT = 0.18  # arm lengths: a beat of the plan at amplitude 1
_BEAT_TIGHTEN = 4.0  # extra flexion of every finger at a beat stroke (deg)
_BEAT_FLICK = 20.0  # wrist flexion at a beat stroke (deg)
_SHOULDER_LIFT = {"beat": 3.5, "big": 4.0, "small": 1.5, "you": 2.0, "me": 1.0, "up": 8.0}
_SHOULDER_FORWARD = {"you": 5.0, "small": 2.0, "big": -2.0}


def _gain_matrix(side: str) -> tuple[list[str], np.ndarray]:
    """Joint names of one hand and its gains from parameters to angles, (9, joints * 3)."""
    names = [side + n[5:] for n in _RELAXED_RIGHT]
    gains = np.zeros((len(HAND_PARAMETERS), len(names), 3))
    for j, right in enumerate(_RELAXED_RIGHT):
        if right in _FLEXION_GAINS:
            finger, g = _FLEXION_GAINS[right]
            gains[HAND_PARAMETERS.index(finger), j] = g
        if right in _SPREAD_GAINS:
            gains[_SPREAD, j, 1] = _SPREAD_GAINS[right]
    wrist = names.index(side + "Hand")
    for k in range(3):  # twist about X, deviation about Y, flexion about Z
        gains[_WRIST.start + k, wrist, k] = 1.0
    if side == "Left":
        gains = gains * _MIRROR
    return names, gains.reshape(len(HAND_PARAMETERS), -1)


#: The stroke's time course: the spread of its descent (s; its speed peak is ~1/(2.5 of it)),
#: and the delay and spread of the slower return. The arms and the hands share it.
STROKE_RISE = 0.035
STROKE_RECOVERY = (0.3, 0.13)


def stroke_pulse(tt: np.ndarray) -> np.ndarray:
    """A fast rise at ``tt = 0`` (its speed peak) and a slower return: a beat stroke's course
    over the times ``tt`` (s) from it."""
    delay, spread = STROKE_RECOVERY
    return ndtr(tt / STROKE_RISE) - ndtr((tt - delay) / spread)


def _window(t: np.ndarray, a: float, b: float) -> slice:
    """The frames of times ``t`` (sorted) from ``a`` to ``b`` s (a stroke has no effect outside)."""
    lo, hi = np.searchsorted(t, [a, b])
    return slice(int(lo), int(hi))


def _sides(plan: TakePlan, stroke_hands: str) -> tuple[str, ...]:
    dominant = plan.speaker.hand
    other = "left" if dominant == "right" else "right"
    return (dominant, other) if stroke_hands == "both" else (dominant,)


def hand_motion(
    plan: TakePlan, gesture: dict[str, np.ndarray], rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Wrist and finger angles of both hands over a take.

    Parameters
    ----------
    plan : TakePlan
    gesture : dict of str to np.ndarray, shape (plan.num_frames,)
        Per side (``"right"``, ``"left"``), how far the arm is raised into gesture space (0 at
        rest, 1 in gesture space).
    rng : np.random.Generator
        The take's hand stream.

    Returns
    -------
    dict of str to np.ndarray, shape (plan.num_frames, 3)
        Per joint name (both wrists and every finger joint that bends, tips excluded), its X, Y,
        Z rotation in degrees.
    """
    n = plan.num_frames
    t = np.arange(n) / FPS
    style = plan.speaker.hands
    beat_shape = np.array(_SHAPES[style.beat])
    out: dict[str, np.ndarray] = {}
    for side in ("right", "left"):
        g = gesture[side][:, None]
        # The relaxed curl at rest, the opened hand in gesture space, the speaker's tension.
        p = (1.0 - g) * np.array(_SHAPES["rest"]) + g * np.array(_SHAPES["hold"])
        p[:, _CURL] += style.tension
        p[:, _SPREAD] += style.spread
        p[:, _WRIST] += g * np.array(style.wrist)
        # Beats: the speaker's beat shape around the stroke, tightened at the stroke itself.
        beat_w = np.zeros(n)
        pulse = np.zeros(n)
        for s in plan.strokes:
            if s.kind != "beat" or side not in _sides(plan, s.hands):
                continue
            k = _window(t, s.time - 0.75, s.time + 1.0)
            tt = t[k] - s.time
            w = ndtr((tt + 0.25) / 0.08) * (1.0 - ndtr((tt - 0.35) / 0.12))
            beat_w[k] = np.maximum(beat_w[k], w)
            pulse[k] += s.amplitude / _UNIT_BEAT * stroke_pulse(tt)
        b = _BEAT_SHAPE * beat_w[:, None]
        p = (1.0 - b) * p + b * beat_shape
        # Semantic gestures: their own hand shape, formed just before the stroke, over the word.
        held = np.zeros(n)
        for s in plan.strokes:
            if s.kind == "beat" or side not in _sides(plan, s.hands):
                continue
            end = plan.words[s.word].end
            k = _window(t, s.time - 0.6, end + 1.0)
            w = ndtr((t[k] - (s.time - 0.1)) / 0.07) * (1.0 - ndtr((t[k] - (end + 0.15)) / 0.15))
            shape = np.array(_SHAPES[SEMANTIC_HANDS[s.kind]])
            p[k] = (1.0 - w[:, None]) * p[k] + w[:, None] * shape
            held[k] = np.maximum(held[k], w)
        p[:, _CURL] += _BEAT_TIGHTEN * pulse[:, None]
        p[:, _WRIST.stop - 1] += _BEAT_FLICK * pulse

        # Restless fingers, less so at rest and in a deliberate shape.
        level = style.fidget * (_AT_REST + (1.0 - _AT_REST) * g) * (1.0 - _HELD * held[:, None])
        amp, sec = _GRIP_NOISE
        grip = smooth_noise(rng, n, seconds=sec, fps=FPS)
        p[:, _CURL] += level * amp * _FINGER_MOBILITY * grip
        amp, sec = _FINGER_NOISE
        own = smooth_noise(rng, n, seconds=sec, fps=FPS, channels=5)
        p[:, _CURL] += level * amp * _FINGER_MOBILITY * own
        amp, sec = _SPREAD_NOISE
        p[:, _SPREAD] += level[:, 0] * amp * smooth_noise(rng, n, seconds=sec, fps=FPS)[:, 0]
        amps, sec = _WRIST_NOISE
        wrist = smooth_noise(rng, n, seconds=sec, fps=FPS, channels=3)
        p[:, _WRIST] += level * np.array(amps) * wrist

        # Parameters to angles, channel by channel (a few gains each), from the relaxed pose.
        names, gains = _gain_matrix(side.capitalize())
        relaxed = np.array(list(_RELAXED_RIGHT.values()))
        relaxed = (relaxed if side == "right" else relaxed * _MIRROR).reshape(-1, 1)
        channels = np.repeat(relaxed, n, axis=1)  # (joints * 3, n)
        by_parameter = np.ascontiguousarray(p.T)
        for k, c in zip(*np.nonzero(gains), strict=True):
            channels[c] += gains[k, c] * by_parameter[k]
        angles = channels.T.reshape(n, len(names), 3)
        out.update({name: angles[:, j] for j, name in enumerate(names)})
    return out


def shoulder_motion(
    plan: TakePlan, gesture: dict[str, np.ndarray], rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Shoulder angles (lifts and forward shifts) of both sides over a take.

    Parameters
    ----------
    plan : TakePlan
    gesture : dict of str to np.ndarray, shape (plan.num_frames,)
        Per side, how far the arm is raised into gesture space (0 to 1).
    rng : np.random.Generator
        The take's hand stream.

    Returns
    -------
    dict of str to np.ndarray, shape (plan.num_frames, 3)
        ``"RightShoulder"`` and ``"LeftShoulder"``: X, Y, Z rotation in degrees (the right
        shoulder lifts by negative Z, the left by positive Z).
    """
    n = plan.num_frames
    t = np.arange(n) / FPS
    breath = np.sin(2 * np.pi * 0.25 * t + rng.uniform(0, 2 * np.pi))
    out: dict[str, np.ndarray] = {}
    for side in ("right", "left"):
        noise = smooth_noise(rng, n, seconds=0.3, fps=FPS, channels=2)
        lift = 1.8 * noise[:, 0] + 0.4 * breath + 1.5 * gesture[side]
        forward = 1.0 * noise[:, 1] + 1.0 * gesture[side]
        for s in plan.strokes:
            if side not in _sides(plan, s.hands):
                continue
            if s.kind == "beat":
                k = _window(t, s.time - 0.6, s.time + 0.7)
                bump = np.exp(-0.5 * ((t[k] - (s.time + 0.03)) / 0.1) ** 2)
                lift[k] += _SHOULDER_LIFT["beat"] * s.amplitude / _UNIT_BEAT * bump
            else:
                end = plan.words[s.word].end
                k = _window(t, s.time - 0.6, end + 1.0)
                w = ndtr((t[k] - s.time) / 0.08) * (1.0 - ndtr((t[k] - (end + 0.15)) / 0.15))
                lift[k] += _SHOULDER_LIFT[s.kind] * w
                forward[k] += _SHOULDER_FORWARD.get(s.kind, 0.0) * w
        angles = np.zeros((n, 3))
        angles[:, 1] = forward
        angles[:, 2] = 4.0 - lift  # the right shoulder's rest droop, lifted by negative Z
        out[side.capitalize() + "Shoulder"] = angles if side == "right" else angles * _MIRROR
    return out
