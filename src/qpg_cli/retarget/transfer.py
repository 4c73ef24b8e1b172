"""Transfer a motion onto another skeleton: its hierarchy, bone lengths, rest pose, joint names,
channel orders and frame rate.

The method is the world-space ("global delta") transfer with the rest poses aligned bone by bone
(docs/retarget.md). For a bone both skeletons have, with ``G_s(t)`` the source joint's world
rotation, ``W`` the axis rotation between the two worlds and ``A`` the bone's rest alignment
(:func:`~qpg_cli.retarget.rest.bone_alignments`), the target joint's world rotation is::

    G_t(t) = W · G_s(t) · Wᵀ · Aᵀ

At the source's rest (``G_s = I``) the target bone points where the source bone points; as the
source bone turns by ``D`` in the world, the target bone turns by the same ``D``. The target's
local rotations follow from its own hierarchy (``L = G_parentᵀ · G``), so joints that only one
skeleton has are handled: a source joint between two paired ones passes its rotation on through
the world rotations, a target joint without a source keeps its rest (identity) rotation.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..bvh import BvhMotion
from ..features import (
    local_rotations,
    motion_fps,
    resample_linear,
    resample_rotations,
    root_positions,
)
from ..kinematics import forward_kinematics, forward_kinematics_rotations
from .channels import check_writable_rotations, set_positions, set_rotations
from .names import HumanoidMap, check_key_bones, humanoid_map
from .rest import body_frame, bone_alignments, rest_positions, standing_height, world_alignment


@dataclass(frozen=True)
class RetargetPlan:
    """What stays constant when one skeleton's motion is put on another.

    Attributes
    ----------
    source, target : HumanoidMap
    world : np.ndarray, shape (3, 3)
        Axis rotation from the source's world into the target's.
    alignments : dict of str to np.ndarray
        Bone -> rest alignment ``A`` (3, 3), for every paired bone.
    scale : float
        Hips translation scale: the target's standing height over the source's.
    """

    source: HumanoidMap
    target: HumanoidMap
    world: np.ndarray
    alignments: dict[str, np.ndarray]
    scale: float

    @property
    def pairs(self) -> list[tuple[str, int, int]]:
        """(bone, source joint, target joint) of every paired bone, in target joint order."""
        source = self.source.bones
        rows = [(b, source[b], j) for b, j in self.target.bones.items() if b in source]
        return sorted(rows, key=lambda r: r[2])


def plan_retarget(
    source: HumanoidMap,
    target: HumanoidMap,
    *,
    source_path: str | os.PathLike[str] | None = None,
    target_path: str | os.PathLike[str] | None = None,
) -> RetargetPlan:
    """Compare two skeletons' rest poses (see :class:`RetargetPlan`).

    Raises
    ------
    RetargetError
        When either side lacks a key bone (:data:`~qpg_cli.retarget.names.KEY_BONES`), or a
        target joint's rotation channels cannot hold a rotation.
    """
    check_key_bones(source, role="source", path=source_path)
    check_key_bones(target, role="target", path=target_path)
    check_writable_rotations(target.skeleton, path=target_path)
    world = world_alignment(source, target)
    up_s = body_frame(source)[:, 1]
    up_t = body_frame(target)[:, 1]
    height_s = standing_height(source, up_s)
    height_t = standing_height(target, up_t)
    scale = height_t / height_s if height_s > 0 and height_t > 0 else 1.0
    return RetargetPlan(source, target, world, bone_alignments(source, target, world), scale)


def transfer_rotations(
    plan: RetargetPlan, rotations: np.ndarray, roots: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The target's local rotations and root positions for the source's.

    Parameters
    ----------
    plan : RetargetPlan
    rotations : np.ndarray, shape (T, Js, 3, 3)
        The source's local rotations, every joint.
    roots : np.ndarray, shape (T, 3)
        The source root's world positions.

    Returns
    -------
    locals : np.ndarray, shape (T, Jt, 3, 3)
        The target's local rotations (identity for joints without a source).
    root_positions : np.ndarray, shape (T, 3)
        The target root's positions: its OFFSET plus the source hips' displacement from their
        rest position, turned into the target's world and scaled by ``plan.scale``.
    """
    src, tgt = plan.source.skeleton, plan.target.skeleton
    w = plan.world
    n = rotations.shape[0]
    glob_s = forward_kinematics_rotations(parents=src.parents, rotations=rotations)
    hips = plan.source.bones["hips"]
    if hips == 0:
        hips_at = roots
    else:
        hips_at = forward_kinematics(
            parents=src.parents, offsets=src.offsets, rotations=rotations, root_positions=roots
        )[:, hips]
    displacement = (hips_at - rest_positions(src)[hips]) @ w.T
    root_t = np.asarray(tgt.joints[0].offset, dtype=np.float64) + plan.scale * displacement

    source_of = {t: (b, s) for b, s, t in plan.pairs}
    parents = tgt.parents
    glob_t = np.empty((n, len(tgt.joints), 3, 3))
    local_t = np.broadcast_to(np.eye(3), glob_t.shape).copy()
    for j, joint in enumerate(tgt.joints):
        above = glob_t[:, parents[j]] if parents[j] >= 0 else np.eye(3)
        if j in source_of and joint.rotation_order:
            bone, s = source_of[j]
            glob_t[:, j] = w @ glob_s[:, s] @ w.T @ plan.alignments[bone].T
            local_t[:, j] = np.swapaxes(above, -1, -2) @ glob_t[:, j]
        else:  # no source, or no rotation channels: the rest rotation
            glob_t[:, j] = above
    return local_t, root_t


def retarget(
    source: BvhMotion,
    target: BvhMotion,
    *,
    source_map: HumanoidMap | None = None,
    target_map: HumanoidMap | None = None,
    source_path: str | os.PathLike[str] | None = None,
    target_path: str | os.PathLike[str] | None = None,
) -> BvhMotion:
    """Put ``source``'s motion on ``target``'s skeleton.

    Parameters
    ----------
    source : BvhMotion
        The motion (any skeleton the name tables or ``source_map`` pair).
    target : BvhMotion
        The character: its hierarchy, joint names, OFFSETs, channels and frame time are used;
        its motion rows are not.
    source_map, target_map : HumanoidMap, optional
        Which joint is which bone; default: the best built-in table (:func:`humanoid_map`).
    source_path, target_path : str or PathLike, optional
        The files, to name them in errors.

    Returns
    -------
    BvhMotion
        On ``target.skeleton`` at the target's frame rate (resampled in rotation space), Euler
        angles in each joint's declared order; joints without a source at rest.

    Raises
    ------
    RetargetError
        When the key bones cannot be paired on either side (one line listing them).
    """
    smap = source_map or humanoid_map(source.skeleton)
    tmap = target_map or humanoid_map(target.skeleton)
    plan = plan_retarget(smap, tmap, source_path=source_path, target_path=target_path)
    rotations, roots = resampled(source, fps=motion_fps(target))
    local_t, root_t = transfer_rotations(plan, rotations, roots)
    return motion_on(target, local_t, root_t)


def resampled(motion: BvhMotion, *, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """A motion's local rotations (T', J, 3, 3) and root positions (T', 3) at ``fps``
    (:func:`~qpg_cli.features.resample_rotations`; positions linearly, same frames)."""
    src_fps = motion_fps(motion)
    rotations = resample_rotations(local_rotations(motion), src_fps=src_fps, dst_fps=fps)
    return rotations, resample_linear(root_positions(motion), src_fps=src_fps, dst_fps=fps)


def motion_on(target: BvhMotion, rotations: np.ndarray, roots: np.ndarray) -> BvhMotion:
    """A motion on ``target``'s skeleton and frame time from local rotations (T, J, 3, 3) and
    root positions (T, 3)."""
    skel = target.skeleton
    values = np.zeros((rotations.shape[0], skel.num_channels))
    set_rotations(values, skel, range(len(skel.joints)), rotations)
    set_positions(values, skel, roots)
    return BvhMotion(
        skel,
        target.frame_time,
        values.astype(np.float32),
        frame_time_text=target.frame_time_text,
    )
