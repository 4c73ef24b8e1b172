"""Put a motion on the user's own character: retargeting, in-place motion, VRM Animation.

* :mod:`~qpg_cli.retarget.names`: humanoid bone names and the built-in joint-name tables
  (BEAT/ZEGGS, Mixamo, SMPL-X, VRM, Unity, Unreal); :mod:`~qpg_cli.retarget.joint_map`: the
  ``--joint-map FILE`` format for any other skeleton.
* :mod:`~qpg_cli.retarget.rest`: the rest poses compared bone by bone.
* :mod:`~qpg_cli.retarget.transfer`: the motion written on the target's hierarchy.
* :mod:`~qpg_cli.retarget.inplace`: the hips still, the legs at rest.
* :mod:`~qpg_cli.retarget.vrma`: VRM Animation (``.vrma``) files.
* :mod:`~qpg_cli.retarget.avatar`: the page's default avatar, a VRM 1.0 humanoid qpg generates.
* :mod:`~qpg_cli.retarget.api`: ``qpg retarget``, file to file.

The method and its measured accuracy: docs/retarget.md.
"""

from .api import RetargetReport, is_vrma, retarget_file
from .avatar import avatar_bytes, write_avatar
from .inplace import in_place
from .joint_map import apply_joint_map, read_joint_map
from .names import BONES, KEY_BONES, TABLES, VRM_BONES, HumanoidMap, check_key_bones, humanoid_map
from .transfer import RetargetPlan, plan_retarget, retarget
from .vrma import vrm_rig, write_vrma

__all__ = [
    "BONES",
    "KEY_BONES",
    "TABLES",
    "VRM_BONES",
    "HumanoidMap",
    "RetargetPlan",
    "RetargetReport",
    "apply_joint_map",
    "avatar_bytes",
    "check_key_bones",
    "humanoid_map",
    "in_place",
    "is_vrma",
    "plan_retarget",
    "read_joint_map",
    "retarget",
    "retarget_file",
    "vrm_rig",
    "write_avatar",
    "write_vrma",
]
