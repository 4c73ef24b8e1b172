"""Source motions and synthetic characters for the retargeting tests, and what they measure.

The characters are built here from joint positions, independently of the code under test: a
Mixamo-named one in an A-pose (arms 45° down, ``ZXY`` channels, 30 fps, hips 1 m above the
floor) and a VRM-named one whose hands hold their palms forward at rest (``YXZ`` channels).
"""

from __future__ import annotations

import numpy as np

from qpg_cli.beat_skeleton import beat_skeleton
from qpg_cli.bvh import BvhMotion, Joint, Skeleton
from qpg_cli.demo_corpus.motion import demo_skeleton, synthesize_motion
from qpg_cli.demo_corpus.plan import plan_take
from qpg_cli.features import joint_positions, local_rotations, motion_fps, resample_rotations
from qpg_cli.kinematics import forward_kinematics
from qpg_cli.metrics import rotation_speed
from qpg_cli.rotations import elementary_matrix

SIDES = (("Left", 1.0), ("Right", -1.0))
FINGERS = ("Thumb", "Index", "Middle", "Ring", "Pinky")


def beat_source(*, seconds: float = 8.0, fps: int = 60) -> BvhMotion:
    """A demo-corpus take on the BEAT skeleton (speaker 2), at ``fps`` (qpg match writes 60)."""
    plan = plan_take(2, 9, seconds=seconds, seed=0)
    values = synthesize_motion(plan)[:: 120 // fps]
    return BvhMotion(demo_skeleton(2), 1.0 / fps, values.astype(np.float32))


def with_turning_hips(motion: BvhMotion) -> BvhMotion:
    """The motion with hips that walk (30 cm), sway and turn (±40°) and legs that bend."""
    skel = motion.skeleton
    v = np.asarray(motion.values, dtype=np.float64).copy()
    t = np.arange(motion.num_frames) / motion_fps(motion)
    hips = skel.channel_columns("Hips")
    v[:, hips[0]] += 30.0 * np.sin(0.7 * t)
    v[:, hips[2]] += 20.0 * np.sin(0.4 * t)
    v[:, hips[1]] -= 3.0 * (1 - np.cos(1.1 * t))
    v[:, hips[3]] += 8.0 * np.sin(0.9 * t)  # X: tilt
    v[:, hips[4]] += 40.0 * np.sin(0.5 * t)  # Y: heading
    for leg in ("LeftUpLeg", "RightLeg"):
        v[:, skel.rotation_columns(leg)[0]] += 15.0 * np.sin(1.3 * t)
    return motion.with_values(v)


def rest_positions(skeleton: Skeleton) -> dict[str, np.ndarray]:
    rot = np.broadcast_to(np.eye(3), (len(skeleton.joints), 3, 3))
    pos = forward_kinematics(parents=skeleton.parents, offsets=skeleton.offsets, rotations=rot)
    return dict(zip(skeleton.names, pos, strict=True))


def skeleton_from_positions(
    rows: list[tuple[str, str | None, np.ndarray]], *, order: str
) -> Skeleton:
    """A skeleton from (name, parent name, rest position) rows, parents first; the root gets
    position channels, every joint the rotation channels of ``order``."""
    rotations = tuple(f"{axis}rotation" for axis in order)
    index: dict[str, int] = {}
    where: dict[str, np.ndarray] = {}
    joints: list[Joint] = []
    for name, parent, at in rows:
        offset = at if parent is None else at - where[parent]
        channels = rotations if parent else ("Xposition", "Yposition", "Zposition", *rotations)
        joints.append(
            Joint(
                name,
                -1 if parent is None else index[parent],
                tuple(float(x) for x in offset),
                channels,
            )
        )
        index[name], where[name] = len(joints) - 1, at
    return Skeleton(tuple(joints))


def character(skeleton: Skeleton, *, fps: float) -> BvhMotion:
    """A character file's content: the skeleton, no motion rows."""
    return BvhMotion(skeleton, 1.0 / fps, np.zeros((0, skeleton.num_channels), np.float32))


def _turn(points: dict[str, np.ndarray], names: list[str], centre: np.ndarray, r: np.ndarray):
    for n in names:
        points[n] = centre + r @ (points[n] - centre)


def _below(skeleton: Skeleton, name: str) -> list[str]:
    """``name`` and every joint below it (file order lists parents first)."""
    below = [name]
    for joint in skeleton.joints:
        if joint.parent >= 0 and skeleton.joints[joint.parent].name in below:
            below.append(joint.name)
    return below


def renamed_beat(prefix: str) -> BvhMotion:
    """A character with BEAT's skeleton whose joint names carry ``prefix``: no table knows it."""
    skel = beat_skeleton()
    joints = tuple(
        Joint(prefix + j.name, j.parent, j.offset, j.channels, j.end_site) for j in skel.joints
    )
    return character(Skeleton(joints), fps=30.0)


def mixamo_apose() -> BvhMotion:
    """A Mixamo-named character (``mixamorig:*``), 1.1 times BEAT's size, arms 45° down, upper
    arms 10 % longer and forearms 5 % shorter than that, ``ZXY`` channels, 30 fps, standing on
    Y = 0 (its root OFFSET is the hips' height)."""
    beat = beat_skeleton(scale=1.1)
    p = rest_positions(beat)
    for side, x in SIDES:
        elbow = p[f"{side}ForeArm"] - p[f"{side}Arm"]
        for n in _below(beat, f"{side}ForeArm"):
            p[n] = p[n] + 0.1 * elbow
        wrist = p[f"{side}Hand"] - p[f"{side}ForeArm"]
        for n in _below(beat, f"{side}Hand"):
            p[n] = p[n] - 0.05 * wrist
        # A-pose: each arm turned 45° down about the forward axis
        r = elementary_matrix(np.array(-45.0 * x), "Z")
        _turn(p, _below(beat, f"{side}Arm")[1:], p[f"{side}Arm"], r)
    floor = min(v[1] for v in p.values())
    p = {k: v - np.array([0.0, floor, 0.0]) for k, v in p.items()}
    rows: list[tuple[str, str | None, str]] = [
        ("Hips", None, "Hips"),
        ("Spine", "Hips", "Spine"),
        ("Spine1", "Spine", "Spine1"),
        ("Spine2", "Spine1", "Spine3"),
        ("Neck", "Spine2", "Neck"),
        ("Head", "Neck", "Head"),
        ("HeadTop_End", "Head", "HeadEnd"),
    ]
    for side, _ in SIDES:
        rows += [
            (f"{side}Shoulder", "Spine2", f"{side}Shoulder"),
            (f"{side}Arm", f"{side}Shoulder", f"{side}Arm"),
            (f"{side}ForeArm", f"{side}Arm", f"{side}ForeArm"),
            (f"{side}Hand", f"{side}ForeArm", f"{side}Hand"),
        ]
        for finger in FINGERS:
            above = f"{side}Hand"
            for k in range(1, 5):
                name = f"{side}Hand{finger}{k}"
                rows.append((name, above, name))
                above = name
    for side, _ in SIDES:
        rows += [
            (f"{side}UpLeg", "Hips", f"{side}UpLeg"),
            (f"{side}Leg", f"{side}UpLeg", f"{side}Leg"),
            (f"{side}Foot", f"{side}Leg", f"{side}Foot"),
            (f"{side}ToeBase", f"{side}Foot", f"{side}ToeBase"),
            (f"{side}Toe_End", f"{side}ToeBase", f"{side}ToeBaseEnd"),
        ]
    named = [
        (f"mixamorig:{n}", None if q is None else f"mixamorig:{q}", p[at]) for n, q, at in rows
    ]
    return character(skeleton_from_positions(named, order="ZXY"), fps=30.0)


#: BEAT joint -> VRM bone, for the VRM-named character.
VRM_OF_BEAT = {
    "Hips": "hips",
    "Spine": "spine",
    "Spine1": "chest",
    "Spine3": "upperChest",
    "Neck": "neck",
    "Head": "head",
}
for _side, _ in SIDES:
    _s = _side.lower()
    VRM_OF_BEAT |= {
        f"{_side}Shoulder": f"{_s}Shoulder",
        f"{_side}Arm": f"{_s}UpperArm",
        f"{_side}ForeArm": f"{_s}LowerArm",
        f"{_side}Hand": f"{_s}Hand",
        f"{_side}UpLeg": f"{_s}UpperLeg",
        f"{_side}Leg": f"{_s}LowerLeg",
        f"{_side}Foot": f"{_s}Foot",
        f"{_side}ToeBase": f"{_s}Toes",
    }
    for _k, _part in enumerate(("Metacarpal", "Proximal", "Distal"), start=1):
        VRM_OF_BEAT[f"{_side}HandThumb{_k}"] = f"{_s}Thumb{_part}"
    for _f, _vrm in (
        ("Index", "Index"),
        ("Middle", "Middle"),
        ("Ring", "Ring"),
        ("Pinky", "Little"),
    ):
        for _k, _part in enumerate(("Proximal", "Intermediate", "Distal"), start=1):
            VRM_OF_BEAT[f"{_side}Hand{_f}{_k}"] = f"{_s}{_vrm}{_part}"


def vrm_palms_forward() -> BvhMotion:
    """A VRM-named character, 0.8 times BEAT's size with 1.2 times longer legs, T-pose with the
    palms facing forward (each hand's fingers turned 90° about the arm), ``YXZ`` channels."""
    beat = beat_skeleton(scale=0.8)
    p = rest_positions(beat)
    for side, x in SIDES:
        r = elementary_matrix(np.array(-90.0 * x), "X")
        _turn(p, _below(beat, f"{side}Hand")[1:], p[f"{side}Hand"], r)
    for side, _ in SIDES:
        names = _below(beat, f"{side}UpLeg")[1:]
        top = p[f"{side}UpLeg"]
        for n in names:
            p[n] = top + 1.2 * (p[n] - top)
    rows = []
    for joint in beat.joints:
        if joint.name not in VRM_OF_BEAT:
            continue
        k = joint.parent
        while k >= 0 and beat.joints[k].name not in VRM_OF_BEAT:
            k = beat.joints[k].parent
        parent = VRM_OF_BEAT[beat.joints[k].name] if k >= 0 else None
        rows.append((VRM_OF_BEAT[joint.name], parent, p[joint.name]))
    return character(skeleton_from_positions(rows, order="YXZ"), fps=30.0)


# ----------------------------------------------------------------------------------------------
# measures


def arm_paths(motion: BvhMotion, arms: dict[str, tuple[str, str, str]], *, fps: float):
    """Each hand's world position relative to its shoulder joint, over the arm's length,
    (T, 2, 3): ``arms`` maps each side to its (upper arm, forearm, hand) joint names."""
    out = []
    for upper, fore, hand in arms.values():
        pos = joint_positions(motion, joints=[upper, fore, hand], hip_centric=False, fps=fps)
        rest = rest_positions(motion.skeleton)
        length = np.linalg.norm(rest[fore] - rest[upper]) + np.linalg.norm(rest[hand] - rest[fore])
        out.append((pos[:, 2] - pos[:, 0]) / length)
    return np.stack(out, axis=1)


BEAT_ARMS = {s: (f"{s}Arm", f"{s}ForeArm", f"{s}Hand") for s, _ in SIDES}


def speeds(motion: BvhMotion, joints: list[str], *, fps: float) -> np.ndarray:
    """Local rotation speeds (deg/s) of ``joints`` at ``fps``, pooled, (N,)."""
    idx = [motion.skeleton.index(j) for j in joints]
    rot = local_rotations(motion, joints=idx)
    rot = resample_rotations(rot, src_fps=motion_fps(motion), dst_fps=fps)
    return rotation_speed(rot, fps=fps).reshape(-1)
