"""In-place motion: the hips stay where they are and keep facing one way, the legs stay at rest.

For seated or standing avatars: the upper body gestures, the character does not walk, turn or
shift its weight. The hips' position is their rest position (the root's OFFSET, the skeleton's
standing height) on every frame. Their rotation loses its heading, the turn about the world's
up axis (measured on the body's forward axis, projected onto the ground), and keeps its tilt.
Every joint of the legs gets its rest (zero) rotation. The other joints' channels are left as
they are, byte for byte.
"""

from __future__ import annotations

import os

import numpy as np

from ..bvh import BvhMotion
from ..features import local_rotations
from ..kinematics import forward_kinematics_rotations
from ..rotations import elementary_matrix
from .channels import check_writable_rotations, set_rotations
from .names import HumanoidMap, check_key_bones, humanoid_map
from .rest import body_frame

# Below this horizontal length of the forward axis (the hips pitched straight up or down) the
# heading is not defined and the frame's rotation is kept.
_MIN_HORIZONTAL = 1e-9


def heading(rotations: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Heading angles (radians) of world rotations: how far each turns the body's forward axis
    about the up axis, from forward towards left.

    Parameters
    ----------
    rotations : np.ndarray, shape (T, 3, 3)
    frame : np.ndarray, shape (3, 3)
        The body's axes (columns left, up, forward; :func:`~qpg_cli.retarget.rest.body_frame`).

    Returns
    -------
    np.ndarray, shape (T,)
        0 where the forward axis has no horizontal part.
    """
    left, _, forward = frame.T
    turned = rotations @ forward
    x, y = turned @ forward, turned @ left
    return np.where(np.hypot(x, y) > _MIN_HORIZONTAL, np.arctan2(y, x), 0.0)


def leg_joints(hmap: HumanoidMap) -> list[int]:
    """The joints of both legs: each upper leg and every joint below it."""
    parents = hmap.skeleton.parents
    roots = {hmap.bones[b] for b in ("leftUpperLeg", "rightUpperLeg") if b in hmap.bones}
    legs: list[int] = []
    for j in range(len(parents)):
        k = j
        while k >= 0 and k not in roots:
            k = int(parents[k])
        if k >= 0:
            legs.append(j)
    return legs


def in_place(
    motion: BvhMotion,
    *,
    hmap: HumanoidMap | None = None,
    path: str | os.PathLike[str] | None = None,
) -> BvhMotion:
    """The motion with the hips still and the legs at rest (see the module's description).

    Parameters
    ----------
    motion : BvhMotion
    hmap : HumanoidMap, optional
        Which joints are the hips and the legs; default: the best built-in name table.
    path : str or PathLike, optional
        The motion's file, to name it in errors.

    Returns
    -------
    BvhMotion
        Same skeleton, frames and frame time.

    Raises
    ------
    RetargetError
        When the skeleton's key bones cannot be paired.
    """
    hmap = check_key_bones(hmap or humanoid_map(motion.skeleton), role="motion", path=path)
    skel = motion.skeleton
    hips = hmap.bones["hips"]
    chain = [hips]
    while skel.parents[chain[-1]] >= 0:
        chain.append(int(skel.parents[chain[-1]]))
    # the hips and what carries them (a root above the hips): their rotations are rewritten
    check_writable_rotations(skel, joints=chain, path=path)
    frame = body_frame(hmap)
    up = frame[:, 1]
    rotations = local_rotations(motion, joints=chain[::-1])
    hips_world = forward_kinematics_rotations(
        parents=np.arange(-1, len(chain) - 1), rotations=rotations
    )[:, -1]
    # R' = R_up(-heading) · R: about the up axis, whichever coordinate axis it is
    axis = "XYZ"[int(np.argmax(np.abs(up)))]
    sign = float(np.sign(up[np.argmax(np.abs(up))]))
    untwist = elementary_matrix(-sign * heading(hips_world, frame), axis, degrees=False)
    level = untwist @ hips_world

    values = np.asarray(motion.values, dtype=np.float64).copy()
    still = np.zeros((motion.num_frames, len(chain), 3, 3))
    still[:] = np.eye(3)
    still[:, 0] = level  # the ancestors at rest, so the hips' local rotation is its world one
    set_rotations(values, skel, chain, still)
    for j in leg_joints(hmap):
        values[:, skel.rotation_columns(skel.joints[j].name)] = 0.0
    for j in chain:  # position channels of the hips and above: the rest position, the OFFSET
        joint = skel.joints[j]
        for col, channel in zip(skel.channel_columns(joint.name), joint.channels, strict=True):
            if channel.endswith("position"):
                values[:, col] = joint.offset["XYZ".index(channel[0])]
    return motion.with_values(values.astype(np.float32))
