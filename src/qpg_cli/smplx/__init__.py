"""BEAT2's body model, SMPL-X: its joints, the user's model file, BEAT2 npz files, BVH conversion.

One topic per module:

* :mod:`~qpg_cli.smplx.joints`: the 55 joint names and parents, in ``poses`` order.
* :mod:`~qpg_cli.smplx.npzfile`: reading npz arrays key by key, never unpickling.
* :mod:`~qpg_cli.smplx.model`: the SMPL-X model file (``SMPLX_NEUTRAL_2020.npz``) and the rest
  joints of a body shape.
* :mod:`~qpg_cli.smplx.beat2_npz`: BEAT2 motion files, read with validation and written exactly.
* :mod:`~qpg_cli.smplx.skeleton`: the SMPL-X skeleton as a BVH hierarchy.
* :mod:`~qpg_cli.smplx.convert`: npz ↔ BVH motion, and :func:`convert_motion` for files.
* :mod:`~qpg_cli.smplx.hands`: finger flexion, the measurement behind the hand rest pose.

See docs/beat2.md.
"""

from __future__ import annotations

from .beat2_npz import BEAT2_FPS, Beat2Motion, read_beat2_npz, write_beat2_npz
from .convert import ConvertReport, beat2_to_bvh, bvh_to_beat2, convert_motion
from .joints import JOINT_NAMES, NUM_JOINTS, PARENTS
from .model import MODEL_FILE_NAME, SmplxModel, bone_offsets, load_smplx_model
from .skeleton import smplx_skeleton

__all__ = [
    "BEAT2_FPS",
    "JOINT_NAMES",
    "MODEL_FILE_NAME",
    "NUM_JOINTS",
    "PARENTS",
    "Beat2Motion",
    "ConvertReport",
    "SmplxModel",
    "beat2_to_bvh",
    "bone_offsets",
    "bvh_to_beat2",
    "convert_motion",
    "load_smplx_model",
    "read_beat2_npz",
    "smplx_skeleton",
    "write_beat2_npz",
]
