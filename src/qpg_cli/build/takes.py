"""The motion of a build's takes: a BEAT take's BVH, or a BEAT2 take's SMPL-X npz as BVH motion.

A BEAT2 take (:attr:`~qpg_cli.corpus.Take.npz`) is read onto the SMPL-X skeleton of its own body
shape (:func:`with_rest_joints` gives every take its rest joints from the model file, once) by
:func:`~qpg_cli.smplx.convert.beat2_to_bvh`: 30 fps, a zero-rotation ``root`` above the pelvis,
centimetres, ``ZXY`` degrees. From there on the build treats it as any BVH take; the features
resample it to 60 fps like every other rate (docs/method.md §1.2).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

import numpy as np

from ..bvh import BvhMotion, Skeleton, read_bvh
from ..bvh_header import bvh_summary
from ..constants import FEATURE_FPS
from ..corpus import Take
from ..smplx.beat2_npz import read_beat2_betas, read_beat2_npz
from ..smplx.convert import beat2_to_bvh
from ..smplx.model import SmplxModel
from ..smplx.skeleton import smplx_skeleton


def _rest_joints(take: Take) -> np.ndarray:
    if take.rest_joints is None:
        raise ValueError(f"take {take.stem}: a BEAT2 take needs its rest joints")
    return np.asarray(take.rest_joints, dtype=np.float64)


def with_rest_joints(takes: Iterable[Take], model: SmplxModel) -> list[Take]:
    """The takes, each BEAT2 one with the rest joints of its own ``betas`` under ``model``.

    Every npz is checked from its headers here (keys, shapes, dtypes, 30 fps) and its betas
    read, so that a bad file stops the build before any training, with one line naming it.

    Raises
    ------
    Beat2Error
        For a take whose npz is not a valid BEAT2 motion file.
    """
    out = []
    for take in takes:
        if take.npz is not None:
            rest = model.rest_joints(read_beat2_betas(take.npz))
            take = replace(take, rest_joints=tuple(tuple(float(v) for v in row) for row in rest))
        out.append(take)
    return out


def read_take_motion(take: Take) -> BvhMotion:
    """The take's motion: its BVH as read, or its BEAT2 npz on its SMPL-X skeleton.

    Raises
    ------
    BvhError, Beat2Error
        For a file that cannot be read, naming it.
    """
    if take.npz is None:
        return read_bvh(take.bvh)
    return beat2_to_bvh(read_beat2_npz(take.npz), rest_joints=_rest_joints(take))


def take_skeleton(take: Take) -> Skeleton:
    """The skeleton of the take's motion, without reading the motion."""
    if take.npz is None:
        return bvh_summary(take.bvh).skeleton
    return smplx_skeleton(_rest_joints(take))


def rest_template(skeleton: Skeleton) -> BvhMotion:
    """One frame of ``skeleton`` at rest (every channel 0): the output template of a BEAT2
    database, whose rest pose is SMPL-X's (a BEAT database's is its first take's first frame)."""
    return BvhMotion(skeleton, 1.0 / FEATURE_FPS, np.zeros((1, skeleton.num_channels), np.float32))
