"""Reading motion for the scores: cropping corpus BVH, checking skeletons, joint positions.

Every score compares joint positions by forward kinematics of the 15 upper-body joints, so a
prediction must have the reference's joint names and hierarchy (:func:`skeleton_difference`);
with ``--bones reference`` its rotations are read on the reference take's bone lengths. The
whole-skeleton scores read, besides, the rotation speeds of the hands (the wrists and every
joint below them), the spread of every rotation channel, and where the output switched source
(from the trace beside the BVH, when there is one).
"""

from __future__ import annotations

import json
import logging
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..bvh import BvhMotion, Skeleton, read_bvh
from ..constants import FEATURE_FPS
from ..errors import InputError
from ..features import (
    HAND_JOINTS,
    UPPER_BODY_JOINTS,
    joint_positions,
    local_rotations,
    motion_fps,
    resample_rotations,
)
from ..metrics import channel_moments, rotation_speed
from .params import ScoreParams
from .plan import EvalPlan, PlanTake

log = logging.getLogger("qpg")


def crop_rows(motion: BvhMotion, take: PlanTake, *, path: str) -> BvhMotion:
    """The rows of a corpus BVH that make the take's 60 fps frames ``start .. start + n``."""
    src = motion_fps(motion)
    ratio = src / FEATURE_FPS
    step = round(ratio)
    if step >= 1 and abs(ratio - step) < 1e-6:
        # Integer ratio: the features keep rows 0, r, 2r, ...; keep the same rows here.
        first, stop = take.start_frame * step, (take.start_frame + take.n_frames) * step
    else:
        first = int(round(take.start_frame * ratio))
        stop = first + int(math.ceil(take.n_frames * ratio - 1e-9))
    if stop > motion.num_frames:
        raise InputError(
            f"has {motion.num_frames} frames at {src:g} fps, the database used {stop}",
            path=path,
            hint="the corpus changed since the database was built: rebuild it",
        )
    return motion.with_values(motion.values[first:stop])


def _chain(skeleton: Skeleton, name: str) -> list[str]:
    names = skeleton.names
    j = names.index(name)
    out = []
    while j >= 0:
        out.append(names[j])
        j = skeleton.joints[j].parent
    return out


def skeleton_difference(reference: Skeleton, other: Skeleton) -> str | None:
    """How ``other`` differs from ``reference`` on the scored joints, or None if it does not.

    Joint names and the chain of parents from each of the 15 upper-body joints up to the root
    must agree; offsets (bone lengths) and the rest of the hierarchy may differ.
    """
    names = set(other.names)
    missing = [n for n in UPPER_BODY_JOINTS if n not in names]
    if missing:
        return f"lacks joint(s) {', '.join(missing)}"
    for name in UPPER_BODY_JOINTS:
        mine, theirs = _chain(other, name), _chain(reference, name)
        if mine != theirs:
            return (
                f"joint {name} hangs below {' > '.join(mine[1:]) or 'nothing'} here, below "
                f"{' > '.join(theirs[1:]) or 'nothing'} in the reference"
            )
    return None


def _with_bones(motion: BvhMotion, reference: Skeleton) -> tuple[BvhMotion, float]:
    """The motion on the reference's bone offsets; also the largest bone direction change (°)."""
    ref = {j.name: j for j in reference.joints}
    chain_joints = {n for name in UPPER_BODY_JOINTS for n in _chain(reference, name)}
    joints = []
    worst = 0.0
    for j in motion.skeleton.joints:
        if j.name in chain_joints and j.name in ref:
            a, b = np.asarray(j.offset), np.asarray(ref[j.name].offset)
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na > 1e-6 and nb > 1e-6:
                cos = float(np.clip(a @ b / (na * nb), -1.0, 1.0))
                worst = max(worst, math.degrees(math.acos(cos)))
            j = replace(j, offset=ref[j.name].offset)
        joints.append(j)
    return replace(motion, skeleton=Skeleton(tuple(joints))), worst


def _scored_positions(motion: BvhMotion, *, fps: float, path: Path) -> np.ndarray:
    """Joint positions at ``fps`` of a file to score (at least 4 frames)."""
    pos = joint_positions(motion, fps=fps, path=path)
    if pos.shape[0] < 4:
        raise InputError(f"has {pos.shape[0]} frames at {fps:g} fps, too short", path=path)
    return pos


@dataclass
class Motion:
    """One scored take: its joint positions and the skeleton they came from, and for the
    whole-skeleton scores its hands' rotation speeds, channel moments and switch frames."""

    positions: np.ndarray  # (T, 15, 3) at params.fps
    skeleton: Skeleton
    bone_turn: float = 0.0  # largest bone direction change when put on the reference bones
    hand_speed: np.ndarray | None = None  # (T − 1, H) deg/s at params.fps (the wrists and below)
    channels: np.ndarray | None = None  # (3, C) channel_moments of every rotation channel
    channel_names: tuple[str, ...] = ()  # "joint.channel" of each of them
    boundaries: np.ndarray | None = None  # frames at params.fps where the output switched


def hand_joints(skeleton: Skeleton) -> list[int]:
    """Indices of the wrists (:data:`~qpg_cli.features.HAND_JOINTS`) and every joint below them,
    in file order (parents first)."""
    inside: list[int] = []  # parents come before their children in file order
    for j, (joint, parent) in enumerate(zip(skeleton.joints, skeleton.parents, strict=True)):
        if joint.name in HAND_JOINTS or int(parent) in inside:
            inside.append(j)
    return inside


def _whole_skeleton(motion: BvhMotion, *, fps: float) -> dict:
    """The hands' rotation speeds at ``fps`` and the moments of every rotation channel."""
    skeleton = motion.skeleton
    channels = [(j.name, ch) for j in skeleton.joints for ch in j.channels]  # value columns
    columns = [k for k, (_, ch) in enumerate(channels) if ch.endswith("rotation")]
    values = np.asarray(motion.values, dtype=np.float64)[:, columns]
    # the wrists are among the scored joints, so every take scored has them
    rot = local_rotations(motion, joints=hand_joints(skeleton))
    rot = resample_rotations(rot, src_fps=motion_fps(motion), dst_fps=fps)
    return {
        "hand_speed": rotation_speed(rot, fps=fps),
        "channels": channel_moments(values),
        "channel_names": tuple("{}.{}".format(*channels[k]) for k in columns),
    }


def trace_boundaries(path: Path, *, fps: float) -> np.ndarray | None:
    """Frames (at ``fps``) where an output switched source, from its trace ``<stem>.json``.

    ``qpg match`` traces list steps: with playback (``--decode frames|hybrid``) each step's
    ``switch`` time (None where it continued the take before it); with the VQ-VAE decode every
    step's ``start`` after the first. Random segments list each segment's ``start``. None when
    there is no trace, or it says nothing about switches (a corpus take, another tool's file).
    """
    if not path.is_file():
        return None
    try:
        trace = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        log.warning("%s: not read as a trace (%s): no transition score for it", path, exc)
        return None
    if not isinstance(trace, dict):
        return None
    items = trace.get("steps", trace.get("segments"))
    if not isinstance(items, list) or not all(isinstance(i, dict) for i in items):
        return None
    if any("switch" in i for i in items):
        times = [i["switch"] for i in items if i.get("switch") is not None]
    else:
        times = [i.get("start") for i in items[1:]]
    if not all(isinstance(t, int | float) for t in times):
        return None
    return np.asarray(times, dtype=np.float64) * fps


def bvh_files(folder: Path, *, what: str) -> dict[str, Path]:
    """The ``<stem>.bvh`` files of a folder by stem (an error if there is none)."""
    if not folder.is_dir():
        raise InputError(f"{what} is not a folder", path=folder, hint="give a folder of .bvh files")
    files = {p.stem: p for p in sorted(folder.glob("*.bvh")) if p.is_file()}
    if not files:
        raise InputError(f"{what} holds no .bvh file", path=folder)
    return files


def load_reference(files: dict[str, Path], *, fps: float) -> dict[str, Motion]:
    """The reference takes, each on its own skeleton."""
    out = {}
    for stem, path in files.items():
        motion = read_bvh(path)
        out[stem] = Motion(
            _scored_positions(motion, fps=fps, path=path),
            motion.skeleton,
            **_whole_skeleton(motion, fps=fps),
        )
    return out


def load_system(
    folder: Path, reference: dict[str, Motion], ref_files: dict[str, Path], params: ScoreParams
) -> dict[str, Motion]:
    """One system's takes, checked against the reference's names and skeletons."""
    files = bvh_files(folder, what="prediction folder")
    missing = [s for s in reference if s not in files]
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        )
        raise InputError(
            f"lacks {len(missing)} of the reference's {len(reference)} takes: {shown}",
            path=folder,
            hint="run the system on every take of the reference folder (same file names)",
        )
    extra = [s for s in files if s not in reference]
    if extra:
        log.warning(
            "%s: %d file(s) not in the reference are ignored: %s",
            folder,
            len(extra),
            ", ".join(extra[:5]),
        )
    out = {}
    for stem, ref in reference.items():
        path = files[stem]
        motion = read_bvh(path)
        diff = skeleton_difference(ref.skeleton, motion.skeleton)
        if diff is not None:
            raise InputError(
                f"has another skeleton than the reference {ref_files[stem]}: {diff}",
                path=path,
                hint="score motion of the reference's skeleton (same joint names and hierarchy)",
            )
        turn = 0.0
        if params.bones == "reference":
            motion, turn = _with_bones(motion, ref.skeleton)
        pos = _scored_positions(motion, fps=params.fps, path=path)
        out[stem] = Motion(
            pos,
            motion.skeleton,
            turn,
            **_whole_skeleton(motion, fps=params.fps),
            boundaries=trace_boundaries(path.with_suffix(".json"), fps=params.fps),
        )
    return out


def train_positions(plan: EvalPlan, *, fps: float) -> list[np.ndarray]:
    """The database's training motion: each training take's BVH, the part the database used."""
    jobs = [(t, fps) for t in plan.train]
    if len(jobs) > 4 and (os.cpu_count() or 1) > 1:
        with ProcessPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
            return list(pool.map(_train_take_positions, jobs))
    return [_train_take_positions(j) for j in jobs]


def _train_take_positions(job: tuple[PlanTake, float]) -> np.ndarray:
    take, fps = job
    motion = crop_rows(read_bvh(take.bvh), take, path=take.bvh)
    return joint_positions(motion, fps=fps, path=take.bvh)
