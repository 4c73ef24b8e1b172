"""The SMPL-X skeleton as a BVH hierarchy, in the GENEA Leaderboard converter's conventions.

* A ``root`` joint above the pelvis carries the translation: ``Xposition Yposition Zposition``
  (``trans × 100``) and three rotation channels that are always zero. Its OFFSET is zero.
* Below it the 55 SMPL-X joints with their SMPL-X names, in depth-first order (children by SMPL-X
  index), each with ``Zrotation Xrotation Yrotation`` channels (``ZXY``: R = Rz · Rx · Ry).
* OFFSETs in centimetres: the pelvis's is its rest position ``J_pelvis`` (so that the pelvis is at
  ``(trans + J_pelvis) × 100``, where SMPL-X puts it), every other joint's is
  ``J[i] - J[parent]`` of the rest joints for the body shape used.
* Every leaf (feet, jaw, eyes, finger tips) gets an End Site continuing its own bone (the same
  offset again): the file has no fingertip or toe position, and BVH readers expect an End Site
  at each leaf. It is only drawn, never used by qpg.

Where the converter is silent qpg chose: the root's rotation channels are written (zero) so
that every joint has three rotation channels; the root's own order is ZXY too.
"""

from __future__ import annotations

import numpy as np

from ..bvh import Joint, Skeleton
from .joints import JOINT_NAMES, PARENTS, depth_first_order
from .model import bone_offsets

#: Name of the zero-rotation joint above the pelvis.
ROOT_NAME = "root"
#: Euler order of every joint's rotation channels.
EULER_ORDER = "ZXY"
#: BVH units per metre (offsets and positions are in centimetres).
CM_PER_M = 100.0

_ROTATIONS = tuple(f"{axis}rotation" for axis in EULER_ORDER)
_ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", *_ROTATIONS)


def smplx_skeleton(rest_joints: np.ndarray) -> Skeleton:
    """The BVH skeleton of SMPL-X for rest joints in metres (:meth:`SmplxModel.rest_joints`).

    Parameters
    ----------
    rest_joints : np.ndarray, shape (55, 3)

    Returns
    -------
    Skeleton
        56 joints: ``root``, then the SMPL-X joints in
        :func:`~qpg_cli.smplx.joints.depth_first_order`.
    """
    offsets = bone_offsets(rest_joints) * CM_PER_M
    order = depth_first_order()
    slot = {j: k + 1 for k, j in enumerate(order)}
    has_child = set(int(p) for p in PARENTS[1:])
    joints = [Joint(ROOT_NAME, -1, (0.0, 0.0, 0.0), _ROOT_CHANNELS)]
    for j in order:
        offset = tuple(float(v) for v in offsets[j])
        parent = 0 if PARENTS[j] < 0 else slot[int(PARENTS[j])]
        end = None if j in has_child else offset
        joints.append(Joint(JOINT_NAMES[j], parent, offset, _ROTATIONS, end))  # type: ignore[arg-type]
    return Skeleton(tuple(joints))
