"""Retargeting a motion onto other characters, and in place (issue 26).

How the issue checks it: onto the real ZEGGS skeleton and onto synthetic Mixamo (A-pose) and VRM
characters, the hands' paths relative to the shoulders, over the arm's length, follow the
source's within 0.1 arm lengths at the 95th percentile, and the wrists' and fingers' rotation
speeds keep their distribution; in place, the hips' horizontal position and heading are constant
to 1e-6. The command and its reruns: test_retarget_cli.py; VRM Animation: test_vrma.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from qpg_cli.beat_skeleton import beat_skeleton
from qpg_cli.bvh import BvhMotion, Joint, Skeleton, format_hierarchy, read_bvh, write_bvh
from qpg_cli.errors import RetargetError
from qpg_cli.features import joint_positions, local_rotations
from qpg_cli.kinematics import forward_kinematics_rotations
from qpg_cli.metrics import hellinger_distance, rotation_speed_histogram
from qpg_cli.retarget import (
    TABLES,
    VRM_BONES,
    apply_joint_map,
    humanoid_map,
    in_place,
    read_joint_map,
    retarget,
)
from retarget_helpers import (
    BEAT_ARMS,
    SIDES,
    arm_paths,
    character,
    mixamo_apose,
    renamed_beat,
    rest_positions,
    speeds,
    vrm_palms_forward,
    with_turning_hips,
)

ZEGGS = "other/zeggs_067_Speech_2_x_1_0_30fps.bvh"
HAND_TOLERANCE = 0.1  # arm lengths, 95th percentile (the issue's)


@pytest.fixture
def source(beat_motion) -> BvhMotion:
    return beat_motion


def _arms(hmap) -> dict[str, tuple[str, str, str]]:
    names = hmap.skeleton.names
    return {
        side: tuple(
            names[hmap.bones[f"{side.lower()}{p}"]] for p in ("UpperArm", "LowerArm", "Hand")
        )
        for side, _ in SIDES
    }


def _hand_path_error(src: BvhMotion, out: BvhMotion) -> float:
    """95th percentile of the distance between the hands' paths (relative to the shoulders, over
    the arm's length), source against output, at the output's 30 fps."""
    a = arm_paths(src, BEAT_ARMS, fps=30.0)
    b = arm_paths(out, _arms(humanoid_map(out.skeleton)), fps=30.0)
    assert len(a) == len(b)
    return float(np.percentile(np.linalg.norm(a - b, axis=-1), 95))


def _assert_speeds_kept(src: BvhMotion, out: BvhMotion) -> None:
    """Wrists' and fingers' local rotation speeds: the same distribution (Hellinger distance of
    their histograms < 0.1, median and 95th percentile within 10 %)."""
    smap, tmap = humanoid_map(src.skeleton), humanoid_map(out.skeleton)
    fingers = [
        b
        for b in tmap.bones
        if b in smap.bones
        and any(f in b for f in ("Thumb", "Index", "Middle", "Ring", "Little"))
        and not b.endswith(("Tip", "IndexMetacarpal", "RingMetacarpal", "LittleMetacarpal"))
    ]
    assert len(fingers) >= 28  # every finger of both hands transfers
    for bones in (["leftHand", "rightHand"], fingers):
        s = speeds(src, [src.skeleton.names[smap.bones[b]] for b in bones], fps=30.0)
        t = speeds(out, [out.skeleton.names[tmap.bones[b]] for b in bones], fps=30.0)
        assert s.max() > 20.0  # they do move
        h = hellinger_distance(rotation_speed_histogram([s]), rotation_speed_histogram([t]))
        assert h < 0.1, (bones, h)
        for q in (50, 95):
            assert np.percentile(t, q) == pytest.approx(np.percentile(s, q), rel=0.1)


# --- name tables ---------------------------------------------------------------------------


def _star(names: list[str]) -> Skeleton:
    """A skeleton of these names (all below the first): enough to test name pairing."""
    joints = [Joint(names[0], -1, (0.0, 0.0, 0.0), ("Xrotation", "Yrotation", "Zrotation"))]
    joints += [
        Joint(n, 0, (1.0, 0.0, 0.0), ("Xrotation", "Yrotation", "Zrotation")) for n in names[1:]
    ]
    return Skeleton(tuple(joints))


@pytest.mark.parametrize("table", list(TABLES))
def test_each_built_in_table_pairs_its_own_skeletons(table):
    names = list(TABLES[table].values())
    hmap = humanoid_map(_star(names))
    assert hmap.source == table
    assert set(hmap.bones) == set(TABLES[table])
    assert hmap.missing() == []


def test_tables_know_the_55_smplx_joints_and_the_vrm_bones():
    assert len(TABLES["smplx"]) == 55
    assert len(VRM_BONES) == 55 and set(TABLES["vrm"]) == set(VRM_BONES)
    # Mixamo names without their namespace still pair as Mixamo, not as BEAT (Spine2 is the
    # upper chest there)
    bare = [n.split(":")[1] for n in TABLES["mixamo"].values()]
    hmap = humanoid_map(_star(bare))
    assert hmap.source == "mixamo" and hmap.skeleton.names[hmap.bones["upperChest"]] == "Spine2"


def test_the_real_zeggs_skeleton_pairs_by_the_beat_table(samples):
    zeggs = read_bvh(samples / ZEGGS)
    hmap = humanoid_map(zeggs.skeleton)
    assert hmap.source == "beat" and hmap.missing() == []
    assert "leftIndexMetacarpal" not in hmap.bones  # ZEGGS has no metacarpal joints


# --- onto the real ZEGGS skeleton ------------------------------------------------------------


def test_onto_the_real_zeggs_skeleton(samples, source, tmp_path):
    zeggs = read_bvh(samples / ZEGGS)
    write_bvh(tmp_path / "out.bvh", retarget(source, zeggs))
    out = read_bvh(tmp_path / "out.bvh")  # as a user's tools read it
    # the target's hierarchy, names, OFFSETs, ZYX channels and frame time, exactly
    assert format_hierarchy(out.skeleton) == format_hierarchy(zeggs.skeleton)
    assert out.frame_time == zeggs.frame_time and out.num_frames == source.num_frames // 2
    assert _hand_path_error(source, out) < HAND_TOLERANCE
    _assert_speeds_kept(source, out)
    # joints without a source (ZEGGS's zero-length *End joints) stay at rest
    for name in ("RightForeArmEnd", "LeftArmEnd", "RightUpLegEnd"):
        assert np.all(out.values[:, zeggs.skeleton.rotation_columns(name)] == 0)
    # the root stands at the target's height: BEAT's hips at 0 are ZEGGS's at its OFFSET, and
    # they move as much as the source's times the ratio of the legs' lengths
    hips = zeggs.skeleton.channel_columns("Hips")[:3]
    rest = np.array(zeggs.skeleton.joints[0].offset)
    scale = _standing_height(zeggs.skeleton) / _standing_height(source.skeleton)
    moved = joint_positions(source, joints=["Hips"], hip_centric=False, fps=30.0)[:, 0]
    np.testing.assert_allclose(out.values[:, hips], rest + scale * moved, atol=1e-4)


def _standing_height(skeleton: Skeleton) -> float:
    """The hips' height above the lowest joint at rest."""
    heights = [v[1] for v in rest_positions(skeleton).values()]
    return rest_positions(skeleton)[skeleton.names[0]][1] - min(heights)


def test_a_real_beat_take_onto_zeggs_upsamples_to_30_fps(samples):
    real = read_bvh(samples / "beat" / "2_scott_0_1_1.bvh_rot_vis.bvh")
    # the cache's rows after the first are every 8th frame of the 120 fps take: 15 fps
    real = BvhMotion(real.skeleton, 1 / 15, real.values[1:])
    out = retarget(real, read_bvh(samples / ZEGGS))
    assert out.num_frames == 2 * real.num_frames
    assert _hand_path_error(real, out) < HAND_TOLERANCE
    _assert_speeds_kept(real, out)


# --- synthetic characters -----------------------------------------------------------------------


def test_onto_a_mixamo_character_in_an_a_pose(source):
    target = mixamo_apose()
    out = retarget(source, target)
    assert out.skeleton is target.skeleton and out.frame_time == target.frame_time
    assert all(j.rotation_order == "ZXY" for j in out.skeleton.joints)
    assert _hand_path_error(source, out) < HAND_TOLERANCE
    _assert_speeds_kept(source, out)


def test_an_smplx_motion_onto_a_character_with_joints_smplx_lacks(source):
    """SMPL-X has three spine joints and one neck joint, BEAT four and two: the target's extra
    bones have no source and stay at rest (their pairing once raised a KeyError)."""
    from qpg_cli.smplx.skeleton import smplx_skeleton
    from smplx_helpers import rest_joints

    smplx = smplx_skeleton(rest_joints())
    values = np.zeros((4, smplx.num_channels), np.float32)
    for joint in ("spine2", "spine3", "neck", "head", "right_elbow"):  # all but the extra ones
        values[:, smplx.rotation_columns(joint)] = [30.0, 10.0, 5.0]
    target = character(beat_skeleton(), fps=30.0)
    assert {"midChest", "upperNeck"} <= set(humanoid_map(target.skeleton).bones)
    assert not {"midChest", "upperNeck"} & set(humanoid_map(smplx).bones)
    out = retarget(BvhMotion(smplx, 1 / 30, values), target)
    assert format_hierarchy(out.skeleton) == format_hierarchy(target.skeleton)
    rotations = local_rotations(out)
    names = out.skeleton.names
    for joint in ("Spine2", "Neck1"):  # BEAT's joints that SMPL-X has none for
        assert np.allclose(rotations[:, names.index(joint)], np.eye(3), atol=1e-6)
    assert not np.allclose(rotations[:, names.index("RightForeArm")], np.eye(3), atol=1e-3)


def test_an_arm_pointing_forward_points_forward_on_an_a_pose_character():
    skel = beat_skeleton()
    values = np.zeros((1, skel.num_channels), dtype=np.float32)
    values[0, skel.rotation_columns("LeftArm")] = (0.0, -90.0, 0.0)  # upper arm along +Z
    values[0, skel.rotation_columns("RightArm")] = (0.0, 0.0, 90.0)  # upper arm straight down
    out = retarget(BvhMotion(skel, 1 / 60, values), mixamo_apose())
    pos = joint_positions(
        out,
        joints=[f"mixamorig:{j}" for j in ("LeftArm", "LeftForeArm", "RightArm", "RightForeArm")],
        hip_centric=False,
    )[0]
    left = (pos[1] - pos[0]) / np.linalg.norm(pos[1] - pos[0])
    right = (pos[3] - pos[2]) / np.linalg.norm(pos[3] - pos[2])
    np.testing.assert_allclose(left, [0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(right, [0, -1, 0], atol=1e-6)


def _palm_normals(motion: BvhMotion, hand: str, index: str, little: str) -> np.ndarray:
    pos = joint_positions(motion, joints=[hand, index, little], hip_centric=False, fps=30.0)
    n = np.cross(pos[:, 1] - pos[:, 0], pos[:, 2] - pos[:, 0])
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def test_onto_a_vrm_character_whose_palms_face_forward_at_rest(source):
    out = retarget(source, vrm_palms_forward())
    assert _hand_path_error(source, out) < HAND_TOLERANCE
    _assert_speeds_kept(source, out)
    for side, _ in SIDES:  # the palms face where the source's face: hands are not flipped
        s = side.lower()
        a = _palm_normals(source, f"{side}Hand", f"{side}HandIndex1", f"{side}HandPinky1")
        b = _palm_normals(out, f"{s}Hand", f"{s}IndexProximal", f"{s}LittleProximal")
        angle = np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))
        # (a few degrees: BEAT's metacarpal joints move the finger bases; ignoring the roll
        # across the palm would leave them 90° apart)
        assert np.percentile(angle, 95) < 10.0


def test_onto_a_z_up_character_facing_minus_y(source):
    """Another world convention (Blender's): the motion turns with it, nothing else changes."""
    target = mixamo_apose()
    turn = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # Y up -> Z up, +Z forward -> -Y
    joints = tuple(
        Joint(j.name, j.parent, tuple(float(v) for v in turn @ j.offset), j.channels)
        for j in target.skeleton.joints
    )
    z_up = character(Skeleton(joints), fps=30.0)
    a = arm_paths(retarget(source, target), _arms(humanoid_map(target.skeleton)), fps=30.0)
    b = arm_paths(retarget(source, z_up), _arms(humanoid_map(z_up.skeleton)), fps=30.0)
    np.testing.assert_allclose(b, a @ turn.T, atol=1e-4)


# --- joint maps and skeletons that cannot be paired --------------------------------------------


def test_a_joint_map_pairs_any_skeleton(source, tmp_path):
    target = renamed_beat("Bip01_")
    lines = ["# a character no table knows", ""]
    for k, (bone, joint) in enumerate(TABLES["beat"].items()):
        # half the lines give the humanoid bone, half a BEAT joint name
        lines.append(f"Bip01_{joint}\t{bone if k % 2 else joint}")
    path = tmp_path / "map.txt"
    path.write_text("\n".join(lines) + "\n")
    hmap = apply_joint_map(target.skeleton, read_joint_map(path), source=path)
    out = retarget(source, target, target_map=hmap)
    same = retarget(source, character(beat_skeleton(), fps=30.0))
    np.testing.assert_array_equal(out.values, same.values)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("Bip01_Hips hips extra\n", "line 1 has 3 words"),
        ("# comment\nBip01_Hips pelvis\n", "line 2: 'pelvis' is not a humanoid bone"),
        ("Bip01_Hips hips\nBip01_Hips spine\n", "line 2: joint 'Bip01_Hips' is listed twice"),
        ("Bip01_Hips hips\nBip01_Spine Hips\n", "line 2: bone 'hips' is already given to line 1"),
        ("# nothing\n\n", "holds no joint pairs"),
    ],
)
def test_a_bad_joint_map_is_one_line_naming_the_file_and_line(tmp_path, text, message):
    path = tmp_path / "map.txt"
    path.write_text(text)
    with pytest.raises(RetargetError) as err:
        read_joint_map(path)
    assert str(path) in str(err.value) and message in str(err.value)
    assert "\n" not in str(err.value)


def test_a_joint_map_naming_absent_joints_lists_them(tmp_path):
    path = tmp_path / "map.txt"
    path.write_text("Bip01_Hips hips\nNoSuchJoint spine\nAlsoMissing neck\n")
    with pytest.raises(RetargetError, match="NoSuchJoint, AlsoMissing"):
        apply_joint_map(renamed_beat("Bip01_").skeleton, read_joint_map(path), source=path)


def test_a_partly_named_target_lists_only_what_is_missing(source):
    target = mixamo_apose()
    renamed = tuple(
        Joint(
            "Elbow_L" if j.name == "mixamorig:LeftForeArm" else j.name,
            j.parent,
            j.offset,
            j.channels,
        )
        for j in target.skeleton.joints
    )
    with pytest.raises(RetargetError, match=r"joints for leftLowerArm cannot be paired"):
        retarget(source, character(Skeleton(renamed), fps=30.0))


# --- in place ----------------------------------------------------------------------------------


def _hips_heading_and_tilt(motion: BvhMotion, hips: str) -> tuple[np.ndarray, np.ndarray]:
    j = motion.skeleton.index(hips)
    chain = [j]
    while motion.skeleton.parents[chain[-1]] >= 0:
        chain.append(int(motion.skeleton.parents[chain[-1]]))
    rot = local_rotations(motion, joints=chain[::-1])
    world = forward_kinematics_rotations(parents=np.arange(-1, len(chain) - 1), rotations=rot)[
        :, -1
    ]
    forward = world[:, :, 2]  # where the rest's +Z (forward) points
    heading = np.arctan2(forward[:, 0], forward[:, 2])
    tilt = np.degrees(np.arccos(np.clip(world[:, 1, 1], -1, 1)))  # the hips' up against Y
    return heading, tilt


def _assert_still(motion: BvhMotion, hips: str, legs: list[str]) -> None:
    skel = motion.skeleton
    heading, _ = _hips_heading_and_tilt(motion, hips)
    assert np.ptp(heading) < 1e-6
    position = motion.values[:, skel.channel_columns(hips)[:3]]
    assert np.all(np.ptp(position, axis=0) == 0)
    np.testing.assert_allclose(position[0], skel.joints[0].offset, atol=1e-5)
    for leg in legs:
        assert np.all(motion.values[:, skel.rotation_columns(leg)] == 0), leg


def test_in_place_keeps_the_hips_still_and_the_legs_at_rest(source, tmp_path):
    moving = with_turning_hips(source)
    heading, tilt = _hips_heading_and_tilt(moving, "Hips")
    assert np.ptp(heading) > 1.0  # the input turns
    write_bvh(tmp_path / "in.bvh", moving)
    written = read_bvh(tmp_path / "in.bvh")
    write_bvh(tmp_path / "out.bvh", in_place(written))
    out = read_bvh(tmp_path / "out.bvh")
    legs = [n for n in out.skeleton.names if "Leg" in n or "Foot" in n or "Toe" in n]
    _assert_still(out, "Hips", legs)
    np.testing.assert_allclose(_hips_heading_and_tilt(out, "Hips")[1], tilt, atol=1e-3)
    # every other joint is untouched, byte for byte
    moved = {"Hips", *legs}
    keep = np.concatenate(
        [out.skeleton.channel_columns(n) for n in out.skeleton.names if n not in moved]
    )
    np.testing.assert_array_equal(out.values[:, keep], written.values[:, keep])


def test_in_place_on_a_target(source):
    out = in_place(retarget(with_turning_hips(source), mixamo_apose()))
    legs = [n for n in out.skeleton.names if any(p in n for p in ("UpLeg", "Leg", "Foot", "Toe"))]
    assert len(legs) == 10
    _assert_still(out, "mixamorig:Hips", legs)
    # the hips keep the target's standing height (its OFFSET, above its lowest joint at Y = 0)
    assert out.skeleton.joints[0].offset[1] == pytest.approx(_standing_height(out.skeleton))
