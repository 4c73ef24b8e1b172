"""Finger flexion of SMPL-X hand poses: how the hand rest pose of BEAT2 was decided.

SMPL-X's hand pose parameters are either the finger rotations themselves (``flat_hand_mean=True``:
zero is a flat hand) or offsets from MANO's mean hand pose, a relaxed curl, which the model adds
(``flat_hand_mean=False``, the library's default). The files do not say which. In the rest pose
of SMPL-X the arms point along ±x with the palms down (-y), so every finger joint except the
thumb's bends toward the palm about the z axis: the z component of its axis-angle vector, negated
on the left hand, is its flexion. docs/beat2.md measures it on a real take.
"""

from __future__ import annotations

import numpy as np

from .joints import HAND_JOINTS, LEFT_HAND_START, NUM_JOINTS, RIGHT_HAND_START

#: The fingers measured (the thumb bends about another axis), in SMPL-X order.
FLEXION_FINGERS: tuple[str, ...] = ("index", "middle", "pinky", "ring")


def finger_flexion(poses: np.ndarray, *, hands_mean: np.ndarray | None = None) -> np.ndarray:
    """Flexion of each finger joint (thumbs excepted) of both hands, in radians.

    Parameters
    ----------
    poses : np.ndarray, shape (T, 165)
        BEAT2 ``poses``.
    hands_mean : np.ndarray, shape (2, 15, 3), optional
        A mean hand pose (left, right) to add first, as SMPL-X does with
        ``flat_hand_mean=False`` (:attr:`~qpg_cli.smplx.model.SmplxModel.hands_mean`).

    Returns
    -------
    np.ndarray, shape (T, 2, 4, 3), float64
        ``[t, hand, finger, k]``: hand 0 left, 1 right; fingers as :data:`FLEXION_FINGERS`; k the
        joint from the knuckle out. Positive bends toward the palm, 0 is straight.
    """
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 * NUM_JOINTS:
        raise ValueError(f"poses must have shape (T, {3 * NUM_JOINTS}), got {p.shape}")
    rot = p.reshape(len(p), NUM_JOINTS, 3)
    hands = np.stack(
        [rot[:, s : s + HAND_JOINTS] for s in (LEFT_HAND_START, RIGHT_HAND_START)], axis=1
    )
    if hands_mean is not None:
        hands = hands + np.asarray(hands_mean, dtype=np.float64).reshape(1, 2, HAND_JOINTS, 3)
    fingers = 3 * len(FLEXION_FINGERS)
    flexion = hands[:, :, :fingers, 2] * np.array([-1.0, 1.0])[None, :, None]
    return flexion.reshape(len(p), 2, len(FLEXION_FINGERS), 3)
