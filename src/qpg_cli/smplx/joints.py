"""The 55 joints of SMPL-X, in the order of BEAT2's ``poses``, and their parents.

``poses[:, 3*i : 3*i + 3]`` is joint ``i``'s rotation (axis-angle, radians) relative to its
parent. In SMPL-X names ``*_shoulder`` is the upper arm and ``*_collar`` the clavicle (BEAT's
``*Shoulder``). Each hand is 15 joints, three per finger from the wrist, fingers in the order
index, middle, pinky, ring, thumb.
"""

from __future__ import annotations

import numpy as np

_BODY = (
    ("pelvis", None),
    ("left_hip", "pelvis"),
    ("right_hip", "pelvis"),
    ("spine1", "pelvis"),
    ("left_knee", "left_hip"),
    ("right_knee", "right_hip"),
    ("spine2", "spine1"),
    ("left_ankle", "left_knee"),
    ("right_ankle", "right_knee"),
    ("spine3", "spine2"),
    ("left_foot", "left_ankle"),
    ("right_foot", "right_ankle"),
    ("neck", "spine3"),
    ("left_collar", "spine3"),
    ("right_collar", "spine3"),
    ("head", "neck"),
    ("left_shoulder", "left_collar"),
    ("right_shoulder", "right_collar"),
    ("left_elbow", "left_shoulder"),
    ("right_elbow", "right_shoulder"),
    ("left_wrist", "left_elbow"),
    ("right_wrist", "right_elbow"),
    ("jaw", "head"),
    ("left_eye_smplhf", "head"),
    ("right_eye_smplhf", "head"),
)

#: The fingers of one hand, in SMPL-X order; each is a chain of three joints from the wrist.
FINGERS: tuple[str, ...] = ("index", "middle", "pinky", "ring", "thumb")


def _hand(side: str) -> list[tuple[str, str]]:
    rows = []
    for finger in FINGERS:
        parent = f"{side}_wrist"
        for k in (1, 2, 3):
            rows.append((f"{side}_{finger}{k}", parent))
            parent = f"{side}_{finger}{k}"
    return rows


_TABLE = (*_BODY, *_hand("left"), *_hand("right"))

#: The 55 joint names, in ``poses`` order.
JOINT_NAMES: tuple[str, ...] = tuple(name for name, _ in _TABLE)
#: Number of joints, 55.
NUM_JOINTS = len(JOINT_NAMES)
#: Parent index of each joint (-1 for the pelvis), shape (55,).
PARENTS: np.ndarray = np.array(
    [-1 if parent is None else JOINT_NAMES.index(parent) for _, parent in _TABLE], dtype=np.int64
)
PARENTS.setflags(write=False)

#: The face joints, which qpg does not animate: BEAT2 output keeps them at rest.
FACE_JOINTS: tuple[str, ...] = ("jaw", "left_eye_smplhf", "right_eye_smplhf")
#: Index of the first joint of the left hand (25) and of the right hand (40) in ``poses``.
LEFT_HAND_START = JOINT_NAMES.index("left_index1")
RIGHT_HAND_START = JOINT_NAMES.index("right_index1")
#: Joints per hand.
HAND_JOINTS = 15


def joint_index(name: str) -> int:
    """Index of an SMPL-X joint in ``poses`` order; KeyError for another name."""
    try:
        return JOINT_NAMES.index(name)
    except ValueError:
        raise KeyError(name) from None


def depth_first_order() -> list[int]:
    """The joints in depth-first order (children by index), as a BVH hierarchy lists them:
    every parent comes before its children, and each subtree is contiguous."""
    children: dict[int, list[int]] = {i: [] for i in range(NUM_JOINTS)}
    for i, p in enumerate(PARENTS):
        if p >= 0:
            children[int(p)].append(i)
    order: list[int] = []
    stack = [0]
    while stack:
        i = stack.pop()
        order.append(i)
        stack.extend(reversed(children[i]))
    return order
