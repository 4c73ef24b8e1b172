"""BEAT2 motion (SMPL-X npz) to BVH and back.

npz → BVH (:func:`beat2_to_bvh`): each joint's axis-angle becomes a rotation matrix, then ``ZXY``
Euler angles in degrees, written continuously in time (no ±180° jumps; the rotations are
unchanged); ``root`` gets ``trans × 100`` and zero rotation; the skeleton's offsets are the rest
joints of the body shape (:mod:`qpg_cli.smplx.skeleton`). The hand poses are written as they
are: BEAT2's hand rotations are relative to a flat hand (``flat_hand_mean=True``; measured in
docs/beat2.md), which is the rest pose of the BVH's fingers.

BVH → npz (:func:`bvh_to_beat2`): for a BVH on that skeleton (SMPL-X joint names and parents;
the jaw and eyes may be missing, then they are at rest). The pelvis's rotation is its global one
(the joints above it folded in, so a rotated ``root`` is kept), ``trans`` is the pelvis's world
position minus its rest position, in metres. The motion is resampled to 30 fps in rotation space
(:func:`~qpg_cli.features.resample_rotations`: the frame plan every resampling in qpg uses) and
made exactly ``round(duration × 30)`` frames long, the last pose held where resampling gives
fewer. ``expressions`` are zeros: a BVH has no face.

A round trip npz → BVH → npz returns every rotation to within 1e-5 rad and ``trans`` to within
1e-6 m (the BVH's six decimals: 1e-6° and 1e-8 m); ``expressions`` do not survive it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bvh import BvhMotion, read_bvh, write_bvh
from ..errors import BvhError, InputError, OutputError
from ..features import joint_positions, local_rotations, motion_fps, resample_rotations
from ..inertialize import continuous_euler, quat_exp, quat_from_matrix, quat_log, quat_to_matrix
from ..rotations import matrix_to_euler
from .beat2_npz import BEAT2_FPS, BETAS_SIZE, Beat2Motion, read_beat2_npz, write_beat2_npz
from .joints import FACE_JOINTS, JOINT_NAMES, NUM_JOINTS, PARENTS, depth_first_order
from .model import load_smplx_model
from .npzfile import file_kind
from .skeleton import CM_PER_M, EULER_ORDER, smplx_skeleton


def beat2_to_bvh(motion: Beat2Motion, *, rest_joints: np.ndarray) -> BvhMotion:
    """A BEAT2 take as BVH motion on the SMPL-X skeleton of ``rest_joints``.

    Parameters
    ----------
    motion : Beat2Motion
    rest_joints : np.ndarray, shape (55, 3)
        Rest joint positions in metres (:meth:`~qpg_cli.smplx.model.SmplxModel.rest_joints`).

    Returns
    -------
    BvhMotion
        30 fps, ``root`` + 55 joints, centimetres, ``ZXY`` degrees.
    """
    skeleton = smplx_skeleton(rest_joints)
    frames = motion.num_frames
    matrices = quat_to_matrix(quat_exp(motion.rotations()[:, depth_first_order()]))
    angles = continuous_euler(matrix_to_euler(matrices, EULER_ORDER))
    values = np.zeros((frames, skeleton.num_channels), dtype=np.float64)
    values[:, :3] = np.asarray(motion.trans, dtype=np.float64) * CM_PER_M
    values[:, 6:] = angles.reshape(frames, -1)
    return BvhMotion(skeleton, 1.0 / BEAT2_FPS, values.astype(np.float32))


def _listed(names: Sequence[str]) -> str:
    shown = ", ".join(names[:5])
    return shown + (f" and {len(names) - 5} more" if len(names) > 5 else "")


def _smplx_slots(motion: BvhMotion, path: str | os.PathLike[str] | None) -> list[int | None]:
    """The BVH joint of each SMPL-X joint (None: a face joint the file lacks), checking that each
    hangs from its SMPL-X parent."""
    skeleton = motion.skeleton
    present = {name: k for k, name in enumerate(skeleton.names)}
    missing = [n for n in JOINT_NAMES if n not in present and n not in FACE_JOINTS]
    if missing:
        raise BvhError(
            f"is not on the SMPL-X skeleton: it lacks {len(missing)} SMPL-X joint(s), "
            f"{_listed(missing)}",
            path=path,
            hint="converting to BEAT2 npz takes a BVH with SMPL-X joint names, as qpg convert "
            "writes from an npz",
        )
    slots: list[int | None] = [present.get(n) for n in JOINT_NAMES]
    for j in range(1, NUM_JOINTS):
        k = slots[j]
        if k is None:
            continue
        parent = skeleton.joints[k].parent
        want = JOINT_NAMES[int(PARENTS[j])]
        got = skeleton.joints[parent].name if parent >= 0 else "nothing (it is the root)"
        if got != want:
            raise BvhError(
                f"joint {JOINT_NAMES[j]} hangs from {got}; in SMPL-X it hangs from {want}",
                path=path,
                hint="the joint rotations of another hierarchy mean other things",
            )
    return slots


def bvh_to_beat2(
    motion: BvhMotion,
    *,
    betas: np.ndarray | None = None,
    pelvis_rest: np.ndarray | None = None,
    duration: float | None = None,
    face_at_rest: bool = False,
    path: str | os.PathLike[str] | None = None,
) -> Beat2Motion:
    """BVH motion on the SMPL-X skeleton as a BEAT2 take (30 fps).

    Parameters
    ----------
    motion : BvhMotion
        Any frame rate; SMPL-X joint names and parents (:func:`beat2_to_bvh`'s skeleton).
    betas : np.ndarray, optional
        The body shape to store (the speaker's); None: zeros, the mean shape.
    pelvis_rest : np.ndarray, shape (3,), optional
        The pelvis's rest position in metres for ``betas`` (``SmplxModel.rest_joints(betas)[0]``);
        None: the BVH's own (the offsets from its root down to the pelvis, over 100).
    duration : float, optional
        Seconds of output; the result has exactly ``round(duration × 30)`` frames (at least 1).
        None: the BVH's length.
    face_at_rest : bool
        Keep the jaw and eyes at rest even where the BVH moves them.
    path : str or PathLike, optional
        The BVH's file, only to name it in errors.

    Returns
    -------
    Beat2Motion

    Raises
    ------
    BvhError
        When the BVH is not on the SMPL-X skeleton (naming the joints), or has no frame.
    """
    if motion.num_frames == 0:
        raise BvhError("has no motion frame", path=path)
    if duration is not None and not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be positive and finite, got {duration}")
    slots = _smplx_slots(motion, path)
    skeleton = motion.skeleton
    pelvis = slots[0]
    assert pelvis is not None
    chain = [pelvis]
    while skeleton.joints[chain[-1]].parent >= 0:
        chain.append(skeleton.joints[chain[-1]].parent)
    chain.reverse()  # the BVH root first, the pelvis last

    src_fps = motion_fps(motion)
    present = [k for k in slots if k is not None]
    local = local_rotations(motion, joints=sorted(set(present) | set(chain)))
    row = {k: r for r, k in enumerate(sorted(set(present) | set(chain)))}
    rotations = np.broadcast_to(np.eye(3), (motion.num_frames, NUM_JOINTS, 3, 3)).copy()
    for j, k in enumerate(slots):
        if k is not None and not (face_at_rest and JOINT_NAMES[j] in FACE_JOINTS):
            rotations[:, j] = local[:, row[k]]
    glob = local[:, row[chain[0]]]
    for k in chain[1:]:
        glob = glob @ local[:, row[k]]
    rotations[:, 0] = glob  # SMPL-X's global orientation
    rotations = resample_rotations(rotations, src_fps=src_fps, dst_fps=BEAT2_FPS)
    world = joint_positions(
        motion, joints=(JOINT_NAMES[0],), hip_centric=False, fps=BEAT2_FPS, path=path
    )[:, 0]
    if pelvis_rest is None:
        pelvis_rest = skeleton.offsets[chain].sum(axis=0) / CM_PER_M
    trans = world / CM_PER_M - np.asarray(pelvis_rest, dtype=np.float64)

    if duration is None:
        duration = motion.num_frames / src_fps
    wanted = max(1, int(round(duration * BEAT2_FPS)))
    if len(rotations) < wanted:  # resampling rounding, or a longer duration: hold the last pose
        extra = wanted - len(rotations)
        rotations = np.concatenate([rotations, np.repeat(rotations[-1:], extra, axis=0)])
        trans = np.concatenate([trans, np.repeat(trans[-1:], extra, axis=0)])
    rotations, trans = rotations[:wanted], trans[:wanted]
    poses = quat_log(quat_from_matrix(rotations)).reshape(wanted, 3 * NUM_JOINTS)
    return Beat2Motion(
        poses=poses.astype(np.float32),
        trans=trans.astype(np.float64),
        betas=np.zeros(BETAS_SIZE, np.float32) if betas is None else np.asarray(betas, np.float32),
    )


# ----------------------------------------------------------------------------------------------
# files


@dataclass(frozen=True)
class ConvertReport:
    """What :func:`convert_motion` wrote.

    Attributes
    ----------
    out : Path
    frames : int
    fps : float
    shape : str
        Whose body shape the skeleton or the npz has, in words.
    """

    out: Path
    frames: int
    fps: float
    shape: str

    @property
    def duration(self) -> float:
        return self.frames / self.fps


def _kind_of_input(path: Path) -> str:
    try:
        kind = file_kind(path)
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        reason = "does not exist" if not path.exists() else f"cannot be read: {exc.strerror}"
        raise InputError(reason, path=path, hint="give a BEAT2 .npz or a BVH file") from None
    if kind == "npz":
        return "npz"
    if head.lstrip(b"\xef\xbb\xbf \t\r\n").upper().startswith(b"HIERARCHY"):
        return "bvh"
    raise InputError(
        "is neither a BEAT2 motion npz nor a BVH file",
        path=path,
        hint="qpg convert turns a BEAT2 .npz into a .bvh and such a .bvh back into an .npz",
    )


def output_kind(out: str | os.PathLike[str]) -> str:
    """``"bvh"`` or ``"npz"`` from the output's name; an OutputError for another suffix."""
    suffix = Path(out).suffix.lower()
    if suffix not in (".bvh", ".npz"):
        raise OutputError(
            "is neither a .bvh nor an .npz name, so it is not clear what to write",
            path=out,
            hint="give -o a name ending in .bvh (from an npz) or .npz (from a BVH)",
        )
    return suffix[1:]


def convert_motion(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    smplx_model: str | os.PathLike[str] | None = None,
    betas_from: str | os.PathLike[str] | None = None,
    neutral_shape: bool = False,
) -> ConvertReport:
    """Convert a BEAT2 npz to BVH, or a BVH on the SMPL-X skeleton to a BEAT2 npz.

    The direction follows the input's content and the output's suffix.

    Parameters
    ----------
    source : str or PathLike
        A BEAT2 motion npz, or a BVH as this function writes.
    out : str or PathLike
        ``.bvh`` or ``.npz``; written atomically.
    smplx_model : str or PathLike, optional
        The SMPL-X model file: needed for npz → BVH (the bone lengths); for BVH → npz it gives
        the pelvis's rest position for the stored shape (default: the BVH's own).
    betas_from : str or PathLike, optional
        A BEAT2 npz whose body shape to use instead (npz → BVH: instead of the take's own; BVH →
        npz: the shape to store, default zeros).
    neutral_shape : bool
        Use the mean shape (zero betas), as the GENEA Leaderboard converter does.

    Returns
    -------
    ConvertReport

    Raises
    ------
    InputError
        For an input that is neither, a conversion to the same kind, a bad npz or BVH (one line
        naming it), or a missing model where it is needed (saying where to get it).
    """
    source, out = Path(source), Path(out)
    kind_out = output_kind(out)
    kind_in = _kind_of_input(source)
    if kind_in == kind_out:
        raise InputError(
            f"is already a{'n' if kind_in == 'npz' else ''} {kind_in} file, and so is the output",
            path=source,
            hint="qpg convert goes from .npz to .bvh or from .bvh to .npz",
        )
    if neutral_shape and betas_from is not None:
        raise InputError(
            "--neutral-shape and --betas both choose the body shape", hint="give one of them"
        )
    shape_from = None if betas_from is None else read_beat2_npz(betas_from)
    if kind_in == "npz":
        model = load_smplx_model(smplx_model)
        take = read_beat2_npz(source)
        if neutral_shape:
            betas, shape = None, "the mean (neutral) body shape"
        elif shape_from is not None:
            betas, shape = shape_from.betas, f"the body shape of {betas_from}"
        else:
            betas, shape = take.betas, "the take's own body shape"
        motion = beat2_to_bvh(take, rest_joints=model.rest_joints(betas))
        write_bvh(out, motion)
        return ConvertReport(out, motion.num_frames, BEAT2_FPS, shape)
    bvh = read_bvh(source)
    betas = None if shape_from is None else shape_from.betas
    shape = "zero betas (the mean shape)" if betas is None else f"the body shape of {betas_from}"
    pelvis = None
    if smplx_model is not None:
        pelvis = load_smplx_model(smplx_model).rest_joints(betas)[0]
    take = bvh_to_beat2(bvh, betas=betas, pelvis_rest=pelvis, path=source)
    write_beat2_npz(out, take)
    return ConvertReport(out, take.num_frames, BEAT2_FPS, shape)
