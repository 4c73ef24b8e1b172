"""From rotation matrices back to a BVH's channels, each joint in its declared order."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from ..bvh import Skeleton
from ..errors import RetargetError
from ..inertialize import continuous_euler
from ..rotations import EULER_ORDERS, matrix_to_euler


def check_writable_rotations(
    skeleton: Skeleton,
    *,
    joints: Sequence[int] | None = None,
    path: str | os.PathLike[str] | None = None,
) -> None:
    """A :class:`RetargetError` naming every joint (of ``joints``, default all) whose rotation
    channels cannot hold any rotation (one or two axes, or an axis twice): qpg writes three
    distinct axes or none."""
    chosen = range(len(skeleton.joints)) if joints is None else joints
    bad = [
        f"{j.name} ({' '.join(j.channels)})"
        for j in (skeleton.joints[k] for k in chosen)
        if j.rotation_order and j.rotation_order not in EULER_ORDERS
    ]
    if bad:
        raise RetargetError(
            f"joints without three distinct rotation channels cannot take a rotation: "
            f"{', '.join(bad)}",
            path=path,
            hint="give a target whose joints have Xrotation, Yrotation and Zrotation in any order",
        )


def set_rotations(
    values: np.ndarray, skeleton: Skeleton, joints: Sequence[int], rotations: np.ndarray
) -> None:
    """Write local rotations into the rotation channels of ``joints``, in place.

    Parameters
    ----------
    values : np.ndarray, shape (T, C)
        Motion rows, columns as ``skeleton`` declares them.
    skeleton : Skeleton
    joints : sequence of int
        Joints to write (each with three distinct rotation axes or none; none are skipped).
    rotations : np.ndarray, shape (T, len(joints), 3, 3)
        Their local rotations.

    Notes
    -----
    Angles are each joint's intrinsic Euler angles in its declared order, made continuous in
    time (:func:`~qpg_cli.inertialize.continuous_euler`): no ±180° or 360° jumps.
    """
    by_order: dict[str, list[int]] = {}
    for k, j in enumerate(joints):
        order = skeleton.joints[j].rotation_order
        if order:
            by_order.setdefault(order, []).append(k)
    for order, ks in by_order.items():
        angles = continuous_euler(matrix_to_euler(rotations[:, ks], order))
        for k, a in zip(ks, np.moveaxis(angles, 1, 0), strict=True):
            values[:, skeleton.rotation_columns(skeleton.joints[joints[k]].name)] = a


def set_positions(values: np.ndarray, skeleton: Skeleton, root_positions: np.ndarray) -> None:
    """Write position channels, in place: the root's from ``root_positions`` (T, 3), every other
    joint's from its OFFSET (what such channels hold at rest)."""
    for i, joint in enumerate(skeleton.joints):
        cols = skeleton.channel_columns(joint.name)
        for col, channel in zip(cols, joint.channels, strict=True):
            if channel.endswith("position"):
                axis = "XYZ".index(channel[0])
                values[:, col] = root_positions[:, axis] if i == 0 else joint.offset[axis]
