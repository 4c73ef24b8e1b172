"""Rest poses compared bone by bone: body axes, world alignment, standing height, and the
rotation that turns each source bone's rest direction into the target's.

The rest pose of a BVH skeleton is its zero-rotation pose: every joint frame is aligned with the
world and each bone points along its OFFSET. Two skeletons differ there in their world axes (Y or
Z up, facing +Z or -Z), in their proportions, and in their bone directions: a T-pose's arms point
sideways, an A-pose's 45° down, a hand may hold its palm down or forward. Pure math on arrays,
float64 (docs/retarget.md).
"""

from __future__ import annotations

import itertools

import numpy as np

from ..bvh import Skeleton
from ..kinematics import forward_kinematics
from .names import HumanoidMap

# Shorter bones (in the file's units) have no direction: ZEGGS's zero-length *End joints.
_MIN_LENGTH = 1e-6

_SIDES = ("left", "right")
_FINGERS = ("Thumb", "Index", "Middle", "Ring", "Little")


def _primary_children() -> dict[str, tuple[str, ...]]:
    """Bone -> the bones whose direction from it is its own direction, in order of preference
    (the first one both skeletons have is used)."""
    rows: dict[str, tuple[str, ...]] = {
        "spine": ("chest", "midChest", "upperChest", "neck"),
        "chest": ("midChest", "upperChest", "neck"),
        "midChest": ("upperChest", "neck"),
        "upperChest": ("neck", "upperNeck", "head"),
        "neck": ("upperNeck", "head"),
        "upperNeck": ("head",),
    }
    for s in _SIDES:
        rows[f"{s}Shoulder"] = (f"{s}UpperArm",)
        rows[f"{s}UpperArm"] = (f"{s}LowerArm",)
        rows[f"{s}LowerArm"] = (f"{s}Hand",)
        rows[f"{s}Hand"] = tuple(f"{s}{f}Proximal" for f in ("Middle", "Ring", "Index", "Little"))
        rows[f"{s}UpperLeg"] = (f"{s}LowerLeg",)
        rows[f"{s}LowerLeg"] = (f"{s}Foot",)
        rows[f"{s}Foot"] = (f"{s}Toes",)
        rows[f"{s}Toes"] = (f"{s}ToesEnd",)
        chain = ("Metacarpal", "Proximal", "Intermediate", "Distal", "Tip")
        for f in _FINGERS:
            bones = [
                f"{s}{f}{part}" for part in chain if not (f == "Thumb" and part == "Intermediate")
            ]
            for k, bone in enumerate(bones[:-1]):
                rows[bone] = tuple(bones[k + 1 :])
    return rows


#: Bone -> candidate children whose direction is the bone's direction.
PRIMARY_CHILDREN = _primary_children()

#: Bone -> candidate pairs (a, b) whose direction a -> b fixes the bone's roll about its own
#: direction: across the palm, so that a palm facing down on one skeleton faces down on the other.
ROLL_PAIRS: dict[str, tuple[tuple[str, str], ...]] = {
    f"{s}Hand": tuple(
        (f"{s}{a}Proximal", f"{s}{b}Proximal")
        for a, b in (("Index", "Little"), ("Index", "Ring"), ("Middle", "Little"))
    )
    for s in _SIDES
}

#: Bones that keep the source's world orientation whatever their rest directions: the pelvis,
#: the head and eyes (the gaze stays where the source looks) and the feet (a flat foot stays
#: flat, though the ankle sits higher or lower above the toes on the other skeleton).
WORLD_ORIENTED = ("hips", "head", "leftEye", "rightEye", "leftFoot", "rightFoot")


def _limb(bone: str) -> str:
    """Which part of the body a bone belongs to: ``torso`` (spine, neck, head), or a side's
    ``Arm`` (clavicle to finger tips) or ``Leg``."""
    for side in _SIDES:
        if bone.startswith(side):
            legs = ("UpperLeg", "LowerLeg", "Foot", "Toes")
            return side + ("Leg" if any(p in bone for p in legs) else "Arm")
    return "torso"


def rest_positions(skeleton: Skeleton) -> np.ndarray:
    """World positions of the joints in the zero-rotation pose, root at its OFFSET, (J, 3)."""
    rotations = np.broadcast_to(np.eye(3), (len(skeleton.joints), 3, 3))
    return forward_kinematics(
        parents=skeleton.parents, offsets=skeleton.offsets, rotations=rotations
    )


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return None if n < _MIN_LENGTH else v / n


def _axis_rotations() -> np.ndarray:
    """The 24 rotations that map coordinate axes onto coordinate axes, (24, 3, 3)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.array(out)


_AXIS_ROTATIONS = _axis_rotations()


def body_frame(hmap: HumanoidMap, positions: np.ndarray | None = None) -> np.ndarray:
    """The body's axes at rest, snapped onto the coordinate axes.

    Up is from the hips to the neck, left from the right upper arm to the left one (made
    perpendicular to up), forward is left × up. Real skeletons lean a little; snapping makes two
    skeletons that face the same world direction get exactly the same frame.

    Parameters
    ----------
    hmap : HumanoidMap
        Must have hips, neck and both upper arms (:data:`~qpg_cli.retarget.names.KEY_BONES`).
    positions : np.ndarray, shape (J, 3), optional
        Rest positions (default :func:`rest_positions`).

    Returns
    -------
    np.ndarray, shape (3, 3)
        Columns: left, up, forward, each a signed coordinate axis.
    """
    p = rest_positions(hmap.skeleton) if positions is None else positions
    up = p[hmap.bones["neck"]] - p[hmap.bones["hips"]]
    left = p[hmap.bones["leftUpperArm"]] - p[hmap.bones["rightUpperArm"]]
    up = up / max(np.linalg.norm(up), _MIN_LENGTH)
    left = left - (left @ up) * up
    left = left / max(np.linalg.norm(left), _MIN_LENGTH)
    frame = np.stack([left, up, np.cross(left, up)], axis=1)
    # the axis rotation nearest the frame: the one with the largest trace of frameᵀ · candidate
    best = int(np.argmax(np.einsum("ij,kij->k", frame, _AXIS_ROTATIONS)))
    return _AXIS_ROTATIONS[best]


def world_alignment(source: HumanoidMap, target: HumanoidMap) -> np.ndarray:
    """The axis rotation W taking the source's world onto the target's (identity when both are
    Y up and face the same way), (3, 3)."""
    return body_frame(target) @ body_frame(source).T


def standing_height(hmap: HumanoidMap, up: np.ndarray) -> float:
    """Height of the hips above the lowest joint at rest, along ``up`` (the legs' length)."""
    p = rest_positions(hmap.skeleton)
    heights = p @ up
    return float(heights[hmap.bones["hips"]] - heights.min())


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking direction ``a`` onto direction ``b`` (unit vectors), (3, 3)."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-12:  # opposite: half a turn about an axis perpendicular to a
        helper = np.eye(3)[int(np.argmin(np.abs(a)))]
        axis = np.cross(a, helper)
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def _frame(direction: np.ndarray, across: np.ndarray) -> np.ndarray | None:
    """Orthonormal columns (direction, across made perpendicular, their cross); None when
    ``across`` is (nearly) parallel to ``direction``."""
    side = across - (across @ direction) * direction
    side = _unit(side)
    if side is None:
        return None
    return np.stack([direction, side, np.cross(direction, side)], axis=1)


def bone_alignments(
    source: HumanoidMap, target: HumanoidMap, world: np.ndarray
) -> dict[str, np.ndarray]:
    """For each bone both skeletons have, the rotation A (in the target's world) that turns the
    source bone's rest direction, brought into the target's world by ``world``, onto the target
    bone's rest direction.

    A bone's direction is towards its first child of :data:`PRIMARY_CHILDREN` both skeletons
    have. A hand's roll is fixed too, by the direction across its palm (:data:`ROLL_PAIRS`).
    Other bones with a direction turn it by the smallest rotation from where their parent's
    alignment put it, so that roll passes down a limb unchanged (a finger keeps the roll of its
    hand); a limb's first bone (a clavicle, an upper leg) starts from the source's world
    orientation, whatever the torso's alignment. A bone without a direction takes its parent's
    alignment. :data:`WORLD_ORIENTED` bones always keep the source's world orientation
    (identity).

    Parameters
    ----------
    source, target : HumanoidMap
    world : np.ndarray, shape (3, 3)
        :func:`world_alignment`.

    Returns
    -------
    dict of str to np.ndarray
        Bone -> A, shape (3, 3), for every bone in both maps.
    """
    ps = rest_positions(source.skeleton) @ world.T
    pt = rest_positions(target.skeleton)
    shared = [b for b in target.bones if b in source.bones]
    bone_at = {target.bones[b]: b for b in shared}
    parents = target.skeleton.parents

    def direction(bone: str, child: str) -> tuple[np.ndarray, np.ndarray] | None:
        ds = _unit(ps[source.bones[child]] - ps[source.bones[bone]])
        dt = _unit(pt[target.bones[child]] - pt[target.bones[bone]])
        return None if ds is None or dt is None else (ds, dt)

    out: dict[str, np.ndarray] = {}
    for joint in sorted(bone_at):  # file order: every parent before its children
        bone = bone_at[joint]
        above = int(parents[joint])
        while above >= 0 and above not in bone_at:
            above = int(parents[above])
        same_limb = above >= 0 and _limb(bone_at[above]) == _limb(bone)
        inherited = out[bone_at[above]] if same_limb else np.eye(3)
        if bone in WORLD_ORIENTED:
            out[bone] = np.eye(3)
            continue
        dirs = next(
            (
                d
                for c in PRIMARY_CHILDREN.get(bone, ())
                if c in source.bones and c in target.bones and (d := direction(bone, c))
            ),
            None,
        )
        if dirs is None:
            out[bone] = inherited
            continue
        ds, dt = dirs
        rolled = None
        for a, b in ROLL_PAIRS.get(bone, ()):
            if all(x in source.bones and x in target.bones for x in (a, b)):
                fs = _frame(ds, ps[source.bones[b]] - ps[source.bones[a]])
                ft = _frame(dt, pt[target.bones[b]] - pt[target.bones[a]])
                if fs is not None and ft is not None:
                    rolled = ft @ fs.T
                    break
        if rolled is not None:
            out[bone] = rolled
        else:
            out[bone] = rotation_between(inherited @ ds, dt) @ inherited
    return out
