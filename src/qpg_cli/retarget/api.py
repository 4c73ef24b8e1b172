"""``qpg retarget``: a BVH file onto a character, in place, or as VRM Animation, file to file."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..atomic import check_writable
from ..bvh import BvhMotion, read_bvh, write_bvh
from ..errors import InputError
from ..features import motion_fps
from ..formats import format_of
from ..outputs import check_outputs
from .inplace import in_place as keep_in_place
from .joint_map import apply_joint_map, read_joint_map
from .names import HumanoidMap, check_key_bones, humanoid_map
from .transfer import retarget
from .vrma import gltf_writer, vrm_rig, write_vrma

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class RetargetReport:
    """What :func:`retarget_file` wrote.

    Attributes
    ----------
    out : Path
    kind : str
        ``"bvh"`` or ``"vrma"``.
    n_frames : int
    fps : float
    paired : int
        Bones paired between the motion and the target (or the VRM humanoid).
    joints : int
        Joints of the written skeleton (VRM humanoid bones for a ``.vrma``).
    names : str
        Where the written skeleton's pairing came from: a table key or the joint map's path.
    """

    out: Path
    kind: str
    n_frames: int
    fps: float
    paired: int
    joints: int
    names: str


def is_vrma(path: PathLike) -> bool:
    """Whether an output name asks for VRM Animation (a ``.vrma`` suffix, any case)."""
    return format_of(path).name == "vrma"


def paired_map(
    motion: BvhMotion, joint_map: PathLike | None, *, role: str, path: PathLike
) -> HumanoidMap:
    """Which of ``motion``'s joints is which humanoid bone: by ``joint_map``, else the best
    built-in name table, with the key bones checked (``role`` and ``path`` name it in errors).

    Raises
    ------
    RetargetError
        Key bones that cannot be paired (one line listing them), a bad joint map.
    """
    if joint_map is None:
        hmap = humanoid_map(motion.skeleton)
    else:
        pairs = read_joint_map(joint_map)
        hmap = apply_joint_map(motion.skeleton, pairs, source=joint_map, skeleton_path=path)
    return check_key_bones(hmap, role=role, path=path)


def retarget_file(
    motion: PathLike,
    *,
    out: PathLike,
    target: PathLike | None = None,
    joint_map: PathLike | None = None,
    in_place: bool = False,
) -> RetargetReport:
    """Read a BVH, put it on ``target`` and/or in place, write a BVH or a ``.vrma``.

    Parameters
    ----------
    motion : str or PathLike
        The BVH to transfer (any skeleton the built-in name tables pair, e.g. what qpg writes).
    out : str or PathLike
        The file to write: VRM Animation when it ends in ``.vrma``, a BVH otherwise.
    target : str or PathLike, optional
        The character's BVH (BVH output only): its hierarchy, bone lengths, rest pose, joint
        names, channel orders and frame rate.
    joint_map : str or PathLike, optional
        Which joint is which humanoid bone (:mod:`~qpg_cli.retarget.joint_map`), for the target,
        or for the motion when there is no target.
    in_place : bool
        Keep the hips still and the legs at rest (after the transfer).

    Raises
    ------
    InputError
        For an unreadable input, unpaired key bones (one line listing them), or options that
        ask for nothing or contradict each other. Nothing is written then.
    OutputError
        When ``out`` would overwrite an input or cannot be written.
    """
    vrma = is_vrma(out)
    if vrma and target is not None:
        raise InputError(
            "--target gives a BVH character, but -o asks for a .vrma, which plays on any VRM "
            "avatar",
            hint="leave out --target for a .vrma, or write a .bvh",
        )
    if not (vrma or target is not None or in_place):
        raise InputError(
            "nothing to do: the output would be the input",
            hint="give --target CHARACTER.bvh, --in-place, or -o OUT.vrma",
        )
    check_outputs({"-o": out}, {"MOTION": motion, "--target": target, "--joint-map": joint_map})
    check_writable(out)
    if vrma:
        gltf_writer()  # a missing optional dependency is said before any work
    source = read_bvh(motion)
    if target is not None:
        character = read_bvh(target)
        hmap = paired_map(character, joint_map, role="target", path=target)
        smap = humanoid_map(source.skeleton)
        result = retarget(
            source,
            character,
            source_map=smap,
            target_map=hmap,
            source_path=motion,
            target_path=target,
        )
        paired = sum(b in smap.bones for b in hmap.bones)
    else:
        result = source
        hmap = paired_map(source, joint_map, role="source", path=motion)
        paired = len(hmap.bones)
    if in_place:
        result = keep_in_place(result, hmap=hmap, path=target or motion)
    if vrma:
        write_vrma(out, result, hmap=hmap)
        bones = len(vrm_rig(hmap).bones)
        return RetargetReport(
            Path(out), "vrma", result.num_frames, motion_fps(result), bones, bones, "vrm"
        )
    write_bvh(out, result)
    return RetargetReport(
        Path(out),
        "bvh",
        result.num_frames,
        motion_fps(result),
        paired,
        len(result.skeleton.joints),
        hmap.source,
    )
