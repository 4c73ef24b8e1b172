"""Reading motion for the scores: cropping corpus motion, checking skeletons, joint positions.

Every score compares joint positions by forward kinematics of the upper-body joints of the
reference's layout (:func:`~qpg_cli.layout.layout_of_skeleton`: BEAT's 15, or SMPL-X's 13 for
BEAT2 motion), seen from the body (:func:`~qpg_cli.features.body_frame`: without BEAT's Hips or
SMPL-X's pelvis, whose rotation is the global orientation), so a prediction must have the
reference's joint names and hierarchy (:func:`skeleton_difference`); with ``--bones reference``
its rotations are read on the reference take's bone lengths. The whole-skeleton scores read,
besides, the rotation speeds of the hands (the wrists and every joint below them: BEAT's
fingers, or SMPL-X's), the spread of every rotation channel, and where the output switched
source (from the trace beside the file, when there is one).

The files scored are BVH, or BEAT2 npz (SMPL-X rotations, read onto the skeleton of their body
shape: :func:`read_motion`).
"""

from __future__ import annotations

import json
import logging
import math
import os
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..bvh import BvhMotion, Skeleton, read_bvh
from ..constants import FEATURE_FPS
from ..errors import InputError
from ..features import (
    body_frame,
    joint_positions,
    local_rotations,
    motion_fps,
    resample_rotations,
)
from ..layout import BodyLayout, layout_of_skeleton
from ..metrics import channel_moments, rotation_speed
from .params import ScoreParams
from .plan import Body, EvalPlan, PlanTake

if TYPE_CHECKING:
    from .bodies import Bodies

log = logging.getLogger("qpg")

#: The suffixes of the files ``qpg score`` reads: BVH, and BEAT2's SMPL-X npz.
MOTION_SUFFIXES = (".bvh", ".npz")


def crop_rows(motion: BvhMotion, take: PlanTake, *, path: str) -> BvhMotion:
    """The rows of a corpus motion that make the take's 60 fps frames ``start .. start + n``."""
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


def read_take(take: PlanTake, *, rest_joints: Body | None) -> BvhMotion:
    """A plan take's corpus motion, cut to the part the database used: its BVH, or its BEAT2
    npz on the SMPL-X skeleton of ``rest_joints`` (:meth:`EvalPlan.rest_joints`), as the build
    read it."""
    if take.npz is None:
        motion = read_bvh(take.motion_file)
    else:
        # Imported here: the build package imports torch, which a BEAT gt take does not need.
        from ..build.takes import read_take_motion
        from ..corpus import Take

        corpus_take = Take(
            take.stem, None, None, Path(take.wav), None, npz=Path(take.npz), rest_joints=rest_joints
        )
        motion = read_take_motion(corpus_take)
    return crop_rows(motion, take, path=take.motion_file)


def _chain(skeleton: Skeleton, name: str) -> list[str]:
    names = skeleton.names
    j = names.index(name)
    out = []
    while j >= 0:
        out.append(names[j])
        j = skeleton.joints[j].parent
    return out


def skeleton_difference(
    reference: Skeleton, other: Skeleton, *, joints: Sequence[str] | None = None
) -> str | None:
    """How ``other`` differs from ``reference`` on the scored joints, or None if it does not.

    Joint names and the chain of parents from each scored joint (``joints``; default the
    upper body of the reference's layout) up to the root must agree; offsets (bone lengths) and
    the rest of the hierarchy may differ.
    """
    if joints is None:
        joints = layout_of_skeleton(reference.names).upper_body
    names = set(other.names)
    missing = [n for n in joints if n not in names]
    if missing:
        return f"lacks joint(s) {', '.join(missing)}"
    for name in joints:
        mine, theirs = _chain(other, name), _chain(reference, name)
        if mine != theirs:
            return (
                f"joint {name} hangs below {' > '.join(mine[1:]) or 'nothing'} here, below "
                f"{' > '.join(theirs[1:]) or 'nothing'} in the reference"
            )
    return None


def _with_bones(
    motion: BvhMotion, reference: Skeleton, joints: Sequence[str]
) -> tuple[BvhMotion, float]:
    """The motion on the reference's bone offsets; also the largest bone direction change (°)."""
    ref = {j.name: j for j in reference.joints}
    chain_joints = {n for name in joints for n in _chain(reference, name)}
    out = []
    worst = 0.0
    for j in motion.skeleton.joints:
        if j.name in chain_joints and j.name in ref:
            a, b = np.asarray(j.offset), np.asarray(ref[j.name].offset)
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na > 1e-6 and nb > 1e-6:
                cos = float(np.clip(a @ b / (na * nb), -1.0, 1.0))
                worst = max(worst, math.degrees(math.acos(cos)))
            j = replace(j, offset=ref[j.name].offset)
        out.append(j)
    return replace(motion, skeleton=Skeleton(tuple(out))), worst


def _scored_positions(
    motion: BvhMotion, *, fps: float, path: Path, joints: Sequence[str]
) -> np.ndarray:
    """Joint positions at ``fps`` of a file to score (at least 4 frames)."""
    pos = joint_positions(body_frame(motion, joints=joints), joints=joints, fps=fps, path=path)
    if pos.shape[0] < 4:
        raise InputError(f"has {pos.shape[0]} frames at {fps:g} fps, too short", path=path)
    return pos


@dataclass
class Motion:
    """One scored take: its joint positions and the skeleton they came from, and for the
    whole-skeleton scores its hands' rotation speeds, channel moments and switch frames."""

    positions: np.ndarray  # (T, J, 3) at params.fps, the layout's upper-body joints
    skeleton: Skeleton
    bone_turn: float = 0.0  # largest bone direction change when put on the reference bones
    hand_speed: np.ndarray | None = None  # (T − 1, H) deg/s at params.fps (the wrists and below)
    channels: np.ndarray | None = None  # (3, C) channel_moments of every rotation channel
    channel_names: tuple[str, ...] = ()  # "joint.channel" of each of them
    boundaries: np.ndarray | None = None  # frames at params.fps where the output switched


def hand_joints(skeleton: Skeleton, *, wrists: Sequence[str] | None = None) -> list[int]:
    """Indices of the wrists and every joint below them, in file order (parents first).

    ``wrists`` default to those of the skeleton's layout (BEAT's ``RightHand``/``LeftHand``,
    SMPL-X's ``right_wrist``/``left_wrist``: its fingers are the joints below them).
    """
    if wrists is None:
        wrists = layout_of_skeleton(skeleton.names).hands
    inside: list[int] = []  # parents come before their children in file order
    for j, (joint, parent) in enumerate(zip(skeleton.joints, skeleton.parents, strict=True)):
        if joint.name in wrists or int(parent) in inside:
            inside.append(j)
    return inside


def _whole_skeleton(motion: BvhMotion, *, fps: float, layout: BodyLayout) -> dict:
    """The hands' rotation speeds at ``fps`` and the moments of every rotation channel."""
    skeleton = motion.skeleton
    channels = [(j.name, ch) for j in skeleton.joints for ch in j.channels]  # value columns
    columns = [k for k, (_, ch) in enumerate(channels) if ch.endswith("rotation")]
    values = np.asarray(motion.values, dtype=np.float64)[:, columns]
    # the wrists are among the scored joints, so every take scored has them
    rot = local_rotations(motion, joints=hand_joints(skeleton, wrists=layout.hands))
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


def motion_files(folder: Path, *, what: str) -> dict[str, Path]:
    """The ``<stem>.bvh`` and ``<stem>.npz`` (BEAT2) files of a folder by stem (an error if
    there is none, or a stem has both)."""
    if not folder.is_dir():
        raise InputError(
            f"{what} is not a folder", path=folder, hint="give a folder of .bvh or .npz files"
        )
    files: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix not in MOTION_SUFFIXES or not p.is_file():
            continue
        if p.stem in files:
            raise InputError(
                f"{what} holds both {files[p.stem].name} and {p.name}: which one to score is "
                "not clear",
                path=folder,
                hint="keep one file per take",
            )
        files[p.stem] = p
    if not files:
        raise InputError(f"{what} holds no .bvh or .npz file", path=folder)
    return files


def read_motion(
    path: Path, *, bodies: Bodies | None, reference: Skeleton | None = None
) -> BvhMotion:
    """A file to score: a BVH as read, or a BEAT2 npz as BVH motion on the SMPL-X skeleton of
    its body shape (:class:`~qpg_cli.evaluate.bodies.Bodies`: the model file, or a database's
    stored shapes).

    Where ``bodies`` do not know the npz's shape, a prediction (``reference`` given: scored on
    its reference take's bones) is read on the reference's skeleton, which it then has anyway.

    Raises
    ------
    InputError
        For an npz whose skeleton is not known (saying what to give).
    """
    if path.suffix.lower() != ".npz":
        return read_bvh(path)
    from ..smplx.beat2_npz import read_beat2_npz
    from ..smplx.convert import beat2_to_bvh
    from ..smplx.joints import NUM_JOINTS

    take = read_beat2_npz(path)
    rest = None if bodies is None else bodies.rest_joints(take.betas)
    if rest is not None:
        return beat2_to_bvh(take, rest_joints=rest)
    if reference is not None:
        motion = beat2_to_bvh(take, rest_joints=np.zeros((NUM_JOINTS, 3)))
        if motion.skeleton.same_topology(reference):
            return replace(motion, skeleton=reference)
    lacking = "" if bodies is None or not bodies.stored else f", which {bodies.source} lack"
    raise InputError(
        f"is a BEAT2 npz: its skeleton is the SMPL-X model's for its body shape (betas){lacking}",
        path=path,
        hint="give --smplx-model SMPLX_NEUTRAL_2020.npz (BEAT2 users have it from the EMAGE "
        "setup or https://smpl-x.is.tue.mpg.de), or --plan of the BEAT2 database that stores "
        "this speaker's shape",
    )


def load_reference(
    files: dict[str, Path], *, fps: float, bodies: Bodies | None = None
) -> tuple[dict[str, Motion], BodyLayout]:
    """The reference takes, each on its own skeleton, and their layout (the first take's)."""
    out = {}
    layout = None
    for stem, path in files.items():
        motion = read_motion(path, bodies=bodies)
        if layout is None:
            layout = layout_of_skeleton(motion.skeleton.names)
        out[stem] = Motion(
            _scored_positions(motion, fps=fps, path=path, joints=layout.upper_body),
            motion.skeleton,
            **_whole_skeleton(motion, fps=fps, layout=layout),
        )
    assert layout is not None  # motion_files gives at least one
    return out, layout


def load_system(
    folder: Path,
    reference: dict[str, Motion],
    ref_files: dict[str, Path],
    params: ScoreParams,
    *,
    layout: BodyLayout,
    bodies: Bodies | None = None,
) -> dict[str, Motion]:
    """One system's takes, checked against the reference's names and skeletons."""
    files = motion_files(folder, what="prediction folder")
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
        on_reference = ref.skeleton if params.bones == "reference" else None
        motion = read_motion(path, bodies=bodies, reference=on_reference)
        diff = skeleton_difference(ref.skeleton, motion.skeleton, joints=layout.upper_body)
        if diff is not None:
            raise InputError(
                f"has another skeleton than the reference {ref_files[stem]}: {diff}",
                path=path,
                hint="score motion of the reference's skeleton (same joint names and hierarchy)",
            )
        turn = 0.0
        if params.bones == "reference":
            motion, turn = _with_bones(motion, ref.skeleton, layout.upper_body)
        pos = _scored_positions(motion, fps=params.fps, path=path, joints=layout.upper_body)
        out[stem] = Motion(
            pos,
            motion.skeleton,
            turn,
            **_whole_skeleton(motion, fps=params.fps, layout=layout),
            boundaries=trace_boundaries(path.with_suffix(".json"), fps=params.fps),
        )
    return out


def train_positions(plan: EvalPlan, *, fps: float, joints: Sequence[str]) -> list[np.ndarray]:
    """The database's training motion: each training take's motion, the part the database used,
    as positions of ``joints``."""
    jobs = [(t, plan.rest_joints(t), fps, tuple(joints)) for t in plan.train]
    if len(jobs) > 4 and (os.cpu_count() or 1) > 1:
        with ProcessPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
            return list(pool.map(_train_take_positions, jobs))
    return [_train_take_positions(j) for j in jobs]


def _train_take_positions(job: tuple[PlanTake, Body | None, float, tuple[str, ...]]) -> np.ndarray:
    take, rest, fps, joints = job
    motion = read_take(take, rest_joints=rest)
    motion = body_frame(motion, joints=joints)
    return joint_positions(motion, joints=joints, fps=fps, path=take.motion_file)
