"""VRM Animation files (``.vrma``): a motion for any VRM 1.0 avatar.

A ``.vrma`` is a binary glTF 2.0 file with the ``VRMC_vrm_animation`` extension (spec: the
vrm-c/vrm-specification repository, ``specification/VRMC_vrm_animation-1.0``). Its nodes are the
humanoid bones, in the VRM T-pose when no animation is applied (facing +Z, Y up, metres, arms
and fingers along ±X, thumbs 45° forward, legs straight down), each with an identity rest
rotation: the animation's rotations are then the "normalized" local rotations a VRM runtime
applies to an avatar's normalized bones. The extension maps each bone to its node
(``humanoid.humanBones.<bone>.node``); the first animation holds one rotation channel per bone
(quaternions, linear) and the hips' translation.

The motion is first put on a T-pose rig built from its own skeleton (same bone lengths; the
limbs turned into the T-pose) with the transfer of :mod:`qpg_cli.retarget.transfer`, so any
rest pose (A-pose, arms at 45°) plays right.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import atomic_path
from ..bvh import BvhMotion, Joint, Skeleton
from ..errors import InputError, QpgError
from ..features import motion_fps
from ..inertialize import quat_from_matrix
from .names import VRM_BONES, HumanoidMap, check_key_bones, humanoid_map
from .rest import PRIMARY_CHILDREN, body_frame, rest_positions, rotation_between
from .transfer import plan_retarget, resampled, transfer_rotations

EXTENSION = "VRMC_vrm_animation"

#: Source units per metre assumed for BVH files (BEAT and ZEGGS are in centimetres).
CENTIMETRES = 0.01

_SIDES = ("left", "right")
_FINGERS = ("Index", "Middle", "Ring", "Little")


def _vrm_parents() -> dict[str, tuple[str, ...]]:
    """Bone -> its VRM parent, then the bones to try when that one is absent (humanoid.md)."""
    rows: dict[str, tuple[str, ...]] = {
        "spine": ("hips",),
        "chest": ("spine",),
        "upperChest": ("chest",),
        "neck": ("upperChest", "chest", "spine"),
        "head": ("neck", "upperChest", "chest", "spine"),
        "jaw": ("head",),
    }
    for s in _SIDES:
        rows[f"{s}UpperLeg"] = ("hips",)
        rows[f"{s}LowerLeg"] = (f"{s}UpperLeg",)
        rows[f"{s}Foot"] = (f"{s}LowerLeg",)
        rows[f"{s}Toes"] = (f"{s}Foot",)
        rows[f"{s}Shoulder"] = ("upperChest", "chest", "spine")
        rows[f"{s}UpperArm"] = (f"{s}Shoulder", "upperChest", "chest", "spine")
        rows[f"{s}LowerArm"] = (f"{s}UpperArm",)
        rows[f"{s}Hand"] = (f"{s}LowerArm",)
        rows[f"{s}ThumbMetacarpal"] = (f"{s}Hand",)
        rows[f"{s}ThumbProximal"] = (f"{s}ThumbMetacarpal",)
        rows[f"{s}ThumbDistal"] = (f"{s}ThumbProximal",)
        for f in _FINGERS:
            rows[f"{s}{f}Proximal"] = (f"{s}Hand",)
            rows[f"{s}{f}Intermediate"] = (f"{s}{f}Proximal",)
            rows[f"{s}{f}Distal"] = (f"{s}{f}Intermediate",)
    return rows


_VRM_PARENTS = _vrm_parents()
# bones that exist only under their own parent (humanoid.md, "Needs Parent Bone: Yes")
_NEEDS_PARENT = {"upperChest"} | {
    bone
    for bone, parents in _VRM_PARENTS.items()
    if len(parents) == 1 and any(x in bone for x in ("Intermediate", "Distal", "ThumbProximal"))
}


def _tpose_directions() -> dict[str, np.ndarray]:
    """Bone -> its direction in the VRM T-pose (tpose.md), for the bones it fixes."""
    out: dict[str, np.ndarray] = {}
    for s, x in (("left", 1.0), ("right", -1.0)):
        along = np.array([x, 0.0, 0.0])
        for part in ("UpperArm", "LowerArm", "Hand"):
            out[f"{s}{part}"] = along
        for f in _FINGERS:
            for part in ("Proximal", "Intermediate", "Distal"):
                out[f"{s}{f}{part}"] = along
        for part in ("Metacarpal", "Proximal", "Distal"):
            out[f"{s}Thumb{part}"] = np.array([x, 0.0, 1.0]) / np.sqrt(2.0)
        for part in ("UpperLeg", "LowerLeg"):
            out[f"{s}{part}"] = np.array([0.0, -1.0, 0.0])
    return out


_TPOSE = _tpose_directions()


def vrm_rig(hmap: HumanoidMap) -> HumanoidMap:
    """A skeleton of VRM humanoid bones in the VRM T-pose, with ``hmap``'s bone lengths.

    Every VRM bone (eyes excepted: a VRM Animation cannot move them) that ``hmap`` has becomes a
    joint named after the bone, below its VRM parent. The rest pose is the source's, brought to
    face +Z with Y up, with the arms, hands and fingers turned onto ±X, the thumbs 45° forward
    and the legs straight down, each joint by the smallest rotation; the hips stand at their
    standing height above Y = 0 at X = Z = 0.

    Returns
    -------
    HumanoidMap
        The rig (joints named by bone, the root ``hips`` with position channels) and its map.
    """
    frame = body_frame(hmap)  # columns left, up, forward: +X, +Y, +Z of the VRM world
    p = rest_positions(hmap.skeleton) @ frame
    kept: list[str] = []
    parent: dict[str, str | None] = {}
    for bone in VRM_BONES:
        if bone not in hmap.bones or bone in ("leftEye", "rightEye"):
            continue
        if bone == "hips":
            parent[bone] = None
            kept.append(bone)
            continue
        options = _VRM_PARENTS[bone]
        found = next((q for q in options if q in parent), None)
        if found is None or (bone in _NEEDS_PARENT and found != options[0]):
            continue  # its required parent is missing (VRM forbids it without)
        parent[bone] = found
        kept.append(bone)

    placed: dict[str, np.ndarray] = {}
    turned: dict[str, np.ndarray] = {}  # the rotation applied to each bone and below it
    for bone in kept:  # VRM_BONES order: every parent before its children
        at = p[hmap.bones[bone]]
        q = parent[bone]
        if q is None:
            placed[bone], turn = at, np.eye(3)
        else:
            turn = turned[q]
            placed[bone] = placed[q] + turn @ (at - p[hmap.bones[q]])
        child = next((c for c in PRIMARY_CHILDREN.get(bone, ()) if c in hmap.bones), None)
        if bone in _TPOSE and child is not None:
            d = turn @ (p[hmap.bones[child]] - at)
            n = np.linalg.norm(d)
            if n > 0:
                turn = rotation_between(d / n, _TPOSE[bone]) @ turn
        turned[bone] = turn
    lowest = min(float(v[1]) for v in placed.values())
    height = float(placed["hips"][1]) - lowest

    joints: list[Joint] = []
    index: dict[str, int] = {}
    for bone in kept:
        q = parent[bone]
        if q is None:
            offset = (0.0, height, 0.0)
            channels = ("Xposition", "Yposition", "Zposition", *_ROTATIONS)
        else:
            offset = tuple(float(v) for v in placed[bone] - placed[q])
            channels = _ROTATIONS
        index[bone] = len(joints)
        joints.append(Joint(bone, -1 if q is None else index[q], offset, channels))
    rig = Skeleton(tuple(joints))
    return HumanoidMap(rig, dict(index), "vrm")


_ROTATIONS = ("Xrotation", "Yrotation", "Zrotation")


def vrma_rotations(
    motion: BvhMotion, *, hmap: HumanoidMap | None = None, fps: float | None = None
) -> tuple[HumanoidMap, np.ndarray, np.ndarray, float]:
    """The motion on its VRM T-pose rig (:func:`vrm_rig`).

    Returns
    -------
    rig : HumanoidMap
    rotations : np.ndarray, shape (T, J, 3, 3)
        Normalized local rotation of each rig joint.
    hips : np.ndarray, shape (T, 3)
        The hips' position, in the source's units.
    fps : float
    """
    hmap = check_key_bones(hmap or humanoid_map(motion.skeleton), role="motion")
    rig = vrm_rig(hmap)
    plan = plan_retarget(hmap, rig)
    fps = motion_fps(motion) if fps is None else float(fps)
    rotations, roots = resampled(motion, fps=fps)
    local, hips = transfer_rotations(plan, rotations, roots)
    return rig, local, hips, fps


def continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Quaternions (T, ..., 4) with each frame's sign chosen nearest the previous frame's, so that
    interpolating between keys never takes the long way round."""
    q = np.array(q, dtype=np.float64)
    if len(q) > 1:
        dots = np.einsum("t...k,t...k->t...", q[1:], q[:-1])
        flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
        q[1:] *= flips[..., None]
    return q


def joint_nodes(gl, skeleton: Skeleton, *, scale: float) -> list:
    """One glTF node per joint (index = joint index), at its offset times ``scale`` (metres per
    unit), with its children: the hierarchy of a ``.vrma`` and of the default avatar.

    ``gl`` is pygltflib (:func:`gltf_writer`).
    """
    children: dict[int, list[int]] = {j: [] for j in range(len(skeleton.joints))}
    for j, joint in enumerate(skeleton.joints):
        if joint.parent >= 0:
            children[joint.parent].append(j)
    return [
        gl.Node(
            name=joint.name,
            translation=[float(v) * scale for v in joint.offset],
            children=children[j],
        )
        for j, joint in enumerate(skeleton.joints)
    ]


def gltf_writer():
    """The ``pygltflib`` module (an optional dependency: ``qpg[vrm]``), or a
    :class:`~qpg_cli.errors.QpgError` saying how to install it."""
    try:
        import pygltflib
    except ImportError:
        raise QpgError(
            "writing VRM Animation needs pygltflib, which is not installed",
            hint="pip install 'qpg[vrm]'",
        ) from None
    return pygltflib


def write_vrma(
    path: str | os.PathLike[str],
    motion: BvhMotion,
    *,
    hmap: HumanoidMap | None = None,
    fps: float | None = None,
    metres_per_unit: float = CENTIMETRES,
    name: str = "qpg",
) -> Path:
    """Write a motion as a VRM Animation file, atomically.

    Parameters
    ----------
    path : str or PathLike
        The ``.vrma`` to write.
    motion : BvhMotion
        Any skeleton the name tables (or ``hmap``) pair.
    hmap : HumanoidMap, optional
        Which joint is which bone; default: the best built-in table.
    fps : float, optional
        Key rate; default: the motion's own.
    metres_per_unit : float
        The BVH's length unit in metres (0.01: centimetres, as BEAT and ZEGGS).
    name : str
        The animation's name.

    Returns
    -------
    Path

    Raises
    ------
    InputError
        For a motion without frames; :class:`~qpg_cli.errors.RetargetError` when its key
        bones cannot be paired; :class:`~qpg_cli.errors.QpgError` without pygltflib.
    """
    gl = gltf_writer()
    if motion.num_frames == 0:
        raise InputError("the motion has no frames: a VRM Animation needs at least one")
    rig, local, hips, fps = vrma_rotations(motion, hmap=hmap, fps=fps)
    skel = rig.skeleton
    n = local.shape[0]
    times = (np.arange(n) / fps).astype(np.float32)
    quats = continuous_quaternions(quat_from_matrix(local))[..., [1, 2, 3, 0]]  # (x, y, z, w)
    translation = (hips * metres_per_unit).astype(np.float32)

    blobs: list[bytes] = []
    accessors: list = []
    views: list = []

    def add(data: np.ndarray, kind: str, **bounds) -> int:
        offset = sum(len(b) for b in blobs)
        raw = np.ascontiguousarray(data, dtype="<f4").tobytes()
        blobs.append(raw)
        views.append(gl.BufferView(buffer=0, byteOffset=offset, byteLength=len(raw)))
        accessors.append(
            gl.Accessor(
                bufferView=len(views) - 1,
                componentType=gl.FLOAT,
                count=int(data.shape[0]),
                type=kind,
                **bounds,
            )
        )
        return len(accessors) - 1

    t_in = add(times, gl.SCALAR, min=[float(times[0])], max=[float(times[-1])])
    samplers, channels = [], []
    for j in range(len(skel.joints)):
        samplers.append(gl.AnimationSampler(input=t_in, output=add(quats[:, j], gl.VEC4)))
        channels.append(
            gl.AnimationChannel(
                sampler=len(samplers) - 1,
                target=gl.AnimationChannelTarget(node=j, path="rotation"),
            )
        )
    samplers.append(gl.AnimationSampler(input=t_in, output=add(translation, gl.VEC3)))
    channels.append(
        gl.AnimationChannel(
            sampler=len(samplers) - 1,
            target=gl.AnimationChannelTarget(node=rig.bones["hips"], path="translation"),
        )
    )

    nodes = joint_nodes(gl, skel, scale=metres_per_unit)
    blob = b"".join(blobs)
    gltf = gl.GLTF2(
        asset=gl.Asset(version="2.0", generator=f"qpg {__version__}"),
        scene=0,
        scenes=[gl.Scene(nodes=[rig.bones["hips"]])],
        nodes=nodes,
        buffers=[gl.Buffer(byteLength=len(blob))],
        bufferViews=views,
        accessors=accessors,
        animations=[gl.Animation(name=name, channels=channels, samplers=samplers)],
        extensionsUsed=[EXTENSION],
        extensions={
            EXTENSION: {
                "specVersion": "1.0",
                "humanoid": {"humanBones": {b: {"node": j} for b, j in rig.bones.items()}},
            }
        },
    )
    gltf.set_binary_blob(blob)
    path = Path(path)
    with atomic_path(path) as tmp:
        gltf.save_binary(str(tmp))
    return path
