"""Humanoid bone names, and which joint of a skeleton is which bone.

Joints of two skeletons are paired through a common vocabulary, the humanoid bones: the 55
bone names of the VRM 1.0 humanoid (``hips``, ``spine``, ``chest``, ``upperChest``, ``neck``,
``head``, ``leftShoulder``, ``leftUpperArm``, ``leftLowerArm``, ``leftHand``, the fingers'
``leftThumbMetacarpal`` … ``leftLittleDistal``, the legs' ``leftUpperLeg`` … ``leftToes``, eyes
and jaw), plus :data:`EXTRA_BONES` for joints other skeletons have and VRM does not (a fourth
spine joint, a second neck joint, finger tips, the hand's metacarpals, the toes' ends).

A built-in table (:data:`TABLES`) gives, for one family of skeletons, the joint name of each
bone: BEAT and ZEGGS (the same names), Mixamo (``mixamorig:*``), SMPL-X, the VRM humanoid,
Unity's humanoid (``HumanBodyBones``) and the Unreal mannequins (UE4, UE5). The table that pairs
the most joints of a skeleton is used (:func:`humanoid_map`); names are compared without any
``namespace:`` prefix and, when no table matches exactly, without case.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

from ..bvh import Skeleton
from ..errors import RetargetError

_SIDES = ("left", "right")
_FINGERS = ("Thumb", "Index", "Middle", "Ring", "Little")
_THUMB_SEGMENTS = ("Metacarpal", "Proximal", "Distal")
_FINGER_SEGMENTS = ("Proximal", "Intermediate", "Distal")
# the four fingers as BEAT, Mixamo (capitalised), SMPL-X and Unreal (lower case) spell them
_SPELLED = {"Index": "Index", "Middle": "Middle", "Ring": "Ring", "Little": "Pinky"}
_SPELLED_LOWER = {finger: spelled.lower() for finger, spelled in _SPELLED.items()}


def _vrm_bones() -> tuple[str, ...]:
    bones = ["hips", "spine", "chest", "upperChest", "neck", "head", "leftEye", "rightEye", "jaw"]
    for side in _SIDES:
        bones += [f"{side}UpperLeg", f"{side}LowerLeg", f"{side}Foot", f"{side}Toes"]
    for side in _SIDES:
        bones += [f"{side}Shoulder", f"{side}UpperArm", f"{side}LowerArm", f"{side}Hand"]
    for side in _SIDES:
        for finger in _FINGERS:
            segments = _THUMB_SEGMENTS if finger == "Thumb" else _FINGER_SEGMENTS
            bones += [f"{side}{finger}{segment}" for segment in segments]
    return tuple(bones)


#: The 55 humanoid bone names of VRM 1.0 (VRMC_vrm humanoid.md), in the specification's order.
VRM_BONES: tuple[str, ...] = _vrm_bones()

#: Bones some skeletons have that VRM 1.0 does not name: ``midChest`` (a spine joint between
#: ``chest`` and ``upperChest``), ``upperNeck`` (a second neck joint), ``headTop``, each finger's
#: ``…Tip`` (the joint past the distal phalanx), the ``…Metacarpal`` joints of the four fingers
#: (BEAT's ``*HandIndex``, ``*HandRing``, ``*HandPinky``; UE5's ``*_metacarpal_*``) and the toes'
#: ``…ToesEnd``.
EXTRA_BONES: tuple[str, ...] = (
    "midChest",
    "upperNeck",
    "headTop",
    *(f"{side}{finger}Tip" for side in _SIDES for finger in _FINGERS),
    *(f"{side}{finger}Metacarpal" for side in _SIDES for finger in _FINGERS[1:]),
    *(f"{side}ToesEnd" for side in _SIDES),
)

#: Every bone name a table or a joint map may use.
BONES: tuple[str, ...] = VRM_BONES + EXTRA_BONES

#: Bones both skeletons must have for a transfer to mean anything: the hips, spine, neck and
#: head, and each arm from the shoulder joint (the upper arm's root) through the elbow to the
#: wrist. A clavicle (``leftShoulder``) is optional, as in VRM.
KEY_BONES: tuple[str, ...] = (
    "hips",
    "spine",
    "neck",
    "head",
    *(f"{side}{part}" for side in _SIDES for part in ("UpperArm", "LowerArm", "Hand")),
)


def _sided(rows: Mapping[str, str], left: str, right: str) -> dict[str, str]:
    """Bone -> joint for both sides from rows written once: ``{s}`` in a bone stands for
    left/right, ``{S}`` in a joint name for the skeleton's own spelling of the side."""
    out: dict[str, str] = {}
    for bone, joint in rows.items():
        if "{s}" in bone:
            for side, spelled in (("left", left), ("right", right)):
                out[bone.replace("{s}", side)] = joint.replace("{S}", spelled)
        else:
            out[bone] = joint
    return out


def _beat() -> dict[str, str]:
    rows = {
        "hips": "Hips",
        "spine": "Spine",
        "chest": "Spine1",
        "midChest": "Spine2",
        "upperChest": "Spine3",
        "neck": "Neck",
        "upperNeck": "Neck1",
        "head": "Head",
        "headTop": "HeadEnd",
        "{s}Shoulder": "{S}Shoulder",
        "{s}UpperArm": "{S}Arm",
        "{s}LowerArm": "{S}ForeArm",
        "{s}Hand": "{S}Hand",
        "{s}UpperLeg": "{S}UpLeg",
        "{s}LowerLeg": "{S}Leg",
        "{s}Foot": "{S}Foot",
        "{s}Toes": "{S}ToeBase",
        "{s}ToesEnd": "{S}ToeBaseEnd",
        "{s}ThumbMetacarpal": "{S}HandThumb1",
        "{s}ThumbProximal": "{S}HandThumb2",
        "{s}ThumbDistal": "{S}HandThumb3",
        "{s}ThumbTip": "{S}HandThumb4",
        # BEAT's metacarpal joints: *HandIndex parents Index1 and Thumb1, *HandRing parents
        # Ring1 and the pinky's *HandPinky (ZEGGS has none of them)
        "{s}IndexMetacarpal": "{S}HandIndex",
        "{s}RingMetacarpal": "{S}HandRing",
        "{s}LittleMetacarpal": "{S}HandPinky",
    }
    for finger, spelled in _SPELLED.items():
        for k, segment in enumerate((*_FINGER_SEGMENTS, "Tip"), start=1):
            rows[f"{{s}}{finger}{segment}"] = f"{{S}}Hand{spelled}{k}"
    return _sided(rows, "Left", "Right")


def _mixamo() -> dict[str, str]:
    rows = {
        "hips": "Hips",
        "spine": "Spine",
        "chest": "Spine1",
        "upperChest": "Spine2",
        "neck": "Neck",
        "head": "Head",
        "headTop": "HeadTop_End",
        "{s}Shoulder": "{S}Shoulder",
        "{s}UpperArm": "{S}Arm",
        "{s}LowerArm": "{S}ForeArm",
        "{s}Hand": "{S}Hand",
        "{s}UpperLeg": "{S}UpLeg",
        "{s}LowerLeg": "{S}Leg",
        "{s}Foot": "{S}Foot",
        "{s}Toes": "{S}ToeBase",
        "{s}ToesEnd": "{S}Toe_End",
    }
    for k, segment in enumerate((*_THUMB_SEGMENTS, "Tip"), start=1):
        rows[f"{{s}}Thumb{segment}"] = f"{{S}}HandThumb{k}"
    for finger, spelled in _SPELLED.items():
        for k, segment in enumerate((*_FINGER_SEGMENTS, "Tip"), start=1):
            rows[f"{{s}}{finger}{segment}"] = f"{{S}}Hand{spelled}{k}"
    return {bone: f"mixamorig:{joint}" for bone, joint in _sided(rows, "Left", "Right").items()}


def _smplx() -> dict[str, str]:
    # the 55 SMPL-X joints (docs: beat2-format.md); its *_shoulder is the upper arm, *_collar the
    # clavicle, *_foot the toes
    rows = {
        "hips": "pelvis",
        "spine": "spine1",
        "chest": "spine2",
        "upperChest": "spine3",
        "neck": "neck",
        "head": "head",
        "jaw": "jaw",
        "{s}Eye": "{S}_eye_smplhf",
        "{s}Shoulder": "{S}_collar",
        "{s}UpperArm": "{S}_shoulder",
        "{s}LowerArm": "{S}_elbow",
        "{s}Hand": "{S}_wrist",
        "{s}UpperLeg": "{S}_hip",
        "{s}LowerLeg": "{S}_knee",
        "{s}Foot": "{S}_ankle",
        "{s}Toes": "{S}_foot",
    }
    for k, segment in enumerate(_THUMB_SEGMENTS, start=1):
        rows[f"{{s}}Thumb{segment}"] = f"{{S}}_thumb{k}"
    for finger, spelled in _SPELLED_LOWER.items():
        for k, segment in enumerate(_FINGER_SEGMENTS, start=1):
            rows[f"{{s}}{finger}{segment}"] = f"{{S}}_{spelled}{k}"
    return _sided(rows, "left", "right")


def _unity() -> dict[str, str]:
    # Unity's HumanBodyBones: its thumb is Proximal/Intermediate/Distal, VRM 1.0's
    # Metacarpal/Proximal/Distal (UniVRM pairs them in this order)
    out = {bone: bone[0].upper() + bone[1:] for bone in VRM_BONES}
    for side, spelled in (("left", "Left"), ("right", "Right")):
        for vrm, unity in zip(_THUMB_SEGMENTS, _FINGER_SEGMENTS, strict=True):
            out[f"{side}Thumb{vrm}"] = f"{spelled}Thumb{unity}"
    return out


def _unreal(*, ue5: bool) -> dict[str, str]:
    rows = {
        "hips": "pelvis",
        "spine": "spine_01",
        "neck": "neck_01",
        "head": "head",
        "{s}Shoulder": "clavicle_{S}",
        "{s}UpperArm": "upperarm_{S}",
        "{s}LowerArm": "lowerarm_{S}",
        "{s}Hand": "hand_{S}",
        "{s}UpperLeg": "thigh_{S}",
        "{s}LowerLeg": "calf_{S}",
        "{s}Foot": "foot_{S}",
        "{s}Toes": "ball_{S}",
    }
    if ue5:  # UE5's Manny and Quinn: five spine joints, two neck joints, metacarpals
        rows |= {"chest": "spine_03", "midChest": "spine_04", "upperChest": "spine_05"}
        rows |= {"upperNeck": "neck_02"}
        for finger, spelled in _SPELLED_LOWER.items():
            rows[f"{{s}}{finger}Metacarpal"] = f"{spelled}_metacarpal_{{S}}"
    else:  # UE4's mannequin
        rows |= {"chest": "spine_02", "upperChest": "spine_03"}
    for k, segment in enumerate(_THUMB_SEGMENTS, start=1):
        rows[f"{{s}}Thumb{segment}"] = f"thumb_0{k}_{{S}}"
    for finger, spelled in _SPELLED_LOWER.items():
        for k, segment in enumerate(_FINGER_SEGMENTS, start=1):
            rows[f"{{s}}{finger}{segment}"] = f"{spelled}_0{k}_{{S}}"
    return _sided(rows, "l", "r")


#: The built-in tables, bone -> joint name, in the order ties are broken.
TABLES: dict[str, dict[str, str]] = {
    "beat": _beat(),  # BEAT and ZEGGS
    "mixamo": _mixamo(),
    "smplx": _smplx(),
    "vrm": {bone: bone for bone in VRM_BONES},
    "unity": _unity(),
    "unreal": _unreal(ue5=False),
    "unreal5": _unreal(ue5=True),
}

#: What each table is for, as the documentation and messages say it.
TABLE_NAMES: dict[str, str] = {
    "beat": "BEAT and ZEGGS",
    "mixamo": "Mixamo (mixamorig:*)",
    "smplx": "SMPL-X",
    "vrm": "VRM 1.0 humanoid",
    "unity": "Unity humanoid (HumanBodyBones)",
    "unreal": "Unreal mannequin (UE4)",
    "unreal5": "Unreal mannequin (UE5)",
}


@dataclass(frozen=True)
class HumanoidMap:
    """Which joint of one skeleton is which humanoid bone.

    Attributes
    ----------
    skeleton : Skeleton
    bones : dict of str to int
        Humanoid bone name -> joint index in ``skeleton``, for every bone the skeleton has.
    source : str
        Where the pairing came from: a table's key (``"beat"``) or a joint map's path.
    """

    skeleton: Skeleton
    bones: dict[str, int]
    source: str

    def joint(self, bone: str) -> int | None:
        """The joint index of ``bone``, None when the skeleton has no such joint."""
        return self.bones.get(bone)

    def bone_of(self) -> dict[int, str]:
        """Joint index -> humanoid bone, for the paired joints."""
        return {j: b for b, j in self.bones.items()}

    def missing(self, bones: tuple[str, ...] = KEY_BONES) -> list[str]:
        """Of ``bones``, those this skeleton has no joint for."""
        return [b for b in bones if b not in self.bones]


def _bare(name: str) -> str:
    """A joint name without its ``namespace:`` prefix (``mixamorig:Hips`` -> ``Hips``)."""
    return name.rsplit(":", 1)[-1]


def _match(skeleton: Skeleton, table: Mapping[str, str], *, fold: bool) -> dict[str, int]:
    """Bone -> joint index for the table's names found in the skeleton."""
    key = (lambda n: _bare(n).lower()) if fold else _bare
    index: dict[str, int] = {}
    for i, name in enumerate(skeleton.names):
        index.setdefault(key(name), i)  # the first of two joints spelled alike wins
    return {bone: index[key(joint)] for bone, joint in table.items() if key(joint) in index}


def humanoid_map(skeleton: Skeleton, *, table: str | None = None) -> HumanoidMap:
    """Pair a skeleton's joints with humanoid bones by a built-in name table.

    Parameters
    ----------
    skeleton : Skeleton
    table : str, optional
        A key of :data:`TABLES`; by default the table that pairs the most joints (exact names
        before names compared without case; ties in the order of :data:`TABLES`).

    Returns
    -------
    HumanoidMap
        Possibly without some bones; :func:`check_key_bones` says whether it is usable.
    """
    if table is not None:
        if table not in TABLES:
            raise ValueError(f"unknown joint-name table {table!r}; known: {', '.join(TABLES)}")
        candidates = [table]
    else:
        candidates = list(TABLES)
    best: tuple[int, int] | None = None
    chosen = HumanoidMap(skeleton, {}, candidates[0])
    for key in candidates:
        exact = _match(skeleton, TABLES[key], fold=False)
        folded = _match(skeleton, TABLES[key], fold=True)
        bones = exact if len(exact) >= len(folded) else folded
        score = (len(exact), len(folded))
        if best is None or score > best:
            best, chosen = score, HumanoidMap(skeleton, bones, key)
    return chosen


def check_key_bones(
    hmap: HumanoidMap, *, role: str, path: str | os.PathLike[str] | None = None
) -> HumanoidMap:
    """``hmap`` itself, or a :class:`RetargetError` listing the key bones it lacks.

    Parameters
    ----------
    hmap : HumanoidMap
    role : str
        Whose skeleton it is, for the message: ``"source"``, ``"target"`` or ``"motion"``.
    path : str or PathLike, optional
        The skeleton's file, named first in the message.
    """
    missing = hmap.missing(KEY_BONES)
    if not missing:
        return hmap
    if hmap.source in TABLES:
        how = f"any built-in name table ({', '.join(TABLE_NAMES.values())})"
        hint = "give --joint-map FILE, one '<joint> <humanoid bone>' line per joint"
    else:
        how = f"the joint map {hmap.source}"
        hint = "add a '<joint> <humanoid bone>' line for each to the joint map"
    raise RetargetError(
        f"the {role}'s joints for {', '.join(missing)} cannot be paired by {how}",
        path=path,
        hint=f"{hint} (docs/retarget.md)",
    )
