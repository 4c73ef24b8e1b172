"""BEAT2 npz <-> BVH on the SMPL-X skeleton: the converter's conventions, exact round trips,
round(duration × 30) frames at any input rate, and ``qpg convert``'s one-line errors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from qpg_cli.beat_skeleton import beat_skeleton
from qpg_cli.bvh import BvhMotion, Skeleton, read_bvh, write_bvh
from qpg_cli.cli import main
from qpg_cli.errors import BvhError
from qpg_cli.features import joint_positions
from qpg_cli.kinematics import forward_kinematics
from qpg_cli.rotations import rotation_angle
from qpg_cli.smplx import (
    JOINT_NAMES,
    PARENTS,
    Beat2Motion,
    beat2_to_bvh,
    bone_offsets,
    bvh_to_beat2,
    convert_motion,
    load_smplx_model,
    read_beat2_npz,
)
from qpg_cli.smplx.hands import finger_flexion
from smplx_helpers import random_take, write_model, write_take

REAL = "2_scott_0_1_1.npz"


@pytest.fixture
def model_path(tmp_path):
    return write_model(tmp_path / "SMPLX_NEUTRAL_2020.npz")


def _take(rng, frames=45) -> Beat2Motion:
    a = random_take(rng, frames)
    return Beat2Motion(a["poses"], a["trans"], a["betas"], a["expressions"])


def _matrices(take: Beat2Motion) -> np.ndarray:
    return (
        Rotation.from_rotvec(take.rotations().reshape(-1, 3))
        .as_matrix()
        .reshape(take.num_frames, 55, 3, 3)
    )


def _assert_same_motion(a: Beat2Motion, b: Beat2Motion) -> None:
    assert a.num_frames == b.num_frames
    angle = rotation_angle(_matrices(a), _matrices(b), degrees=False)
    assert angle.max() < 1e-5
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-5)  # the same vectors, not only turns
    np.testing.assert_allclose(b.trans, a.trans, atol=1e-6)


def test_the_bvh_follows_the_genea_converter_conventions(model_path, rng):
    model = load_smplx_model(model_path)
    take = _take(rng)
    rest = model.rest_joints(take.betas)
    motion = beat2_to_bvh(take, rest_joints=rest)
    skel = motion.skeleton
    assert skel.names[0] == "root" and skel.joints[1].name == "pelvis"
    assert sorted(skel.names[1:]) == sorted(JOINT_NAMES)
    assert skel.joints[0].channels == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Xrotation",
        "Yrotation",
    )
    assert {j.rotation_order for j in skel.joints} == {"ZXY"}
    assert not motion.values[:, 3:6].any()  # the root never rotates
    np.testing.assert_allclose(motion.values[:, :3], take.trans * 100, atol=1e-4)  # centimetres
    np.testing.assert_allclose(skel.joints[1].offset, rest[0] * 100, atol=1e-9)
    assert motion.fps == pytest.approx(30.0)
    leaves = {j.name for j in skel.joints if j.end_site is not None}
    assert {"jaw", "left_foot", "right_thumb3", "left_eye_smplhf"} <= leaves
    assert "left_wrist" not in leaves

    # the BVH's joints are where SMPL-X puts them: trans + FK of the rest offsets
    world = joint_positions(motion, joints=JOINT_NAMES, hip_centric=False) / 100
    expected = forward_kinematics(
        parents=PARENTS,
        offsets=bone_offsets(rest),
        rotations=_matrices(take),
        root_positions=take.trans + rest[0],
    )
    np.testing.assert_allclose(world, expected, atol=1e-5)


def test_round_trip_of_the_real_take_through_files(samples, model_path, tmp_path):
    source = samples / "beat2" / REAL
    if not source.is_file():
        pytest.skip(f"{source} not found")
    bvh = tmp_path / "take.bvh"
    report = convert_motion(source, bvh, smplx_model=model_path)
    assert (report.frames, report.fps) == (1906, 30)
    assert read_bvh(bvh).num_frames == 1906
    back = tmp_path / "back.npz"
    convert_motion(bvh, back, betas_from=source)
    original, returned = read_beat2_npz(source), read_beat2_npz(back)
    _assert_same_motion(original, returned)
    np.testing.assert_array_equal(returned.betas, original.betas)
    with np.load(source, allow_pickle=False) as real, np.load(back, allow_pickle=False) as ours:
        assert ours.files == real.files
        for key in real.files:
            assert (ours[key].dtype, ours[key].shape) == (real[key].dtype, real[key].shape), key


def test_round_trip_of_a_synthetic_take_with_gimbal_lock(model_path, rng, tmp_path):
    take = _take(rng, frames=30)
    poses = take.poses.reshape(30, 55, 3).copy()
    # X at ±90° in the ZXY order: the Euler angles are degenerate, the rotation must survive
    lock = Rotation.from_euler("ZXY", [[30, 90, -20], [-170, -90, 45]], degrees=True)
    poses[:2, 16] = lock.as_rotvec()
    poses[2, 18] = [0.0, 0.0, 3.1]  # nearly half a turn
    take = Beat2Motion(poses.reshape(30, 165), take.trans, take.betas)
    path = write_take(
        tmp_path / "take.npz",
        {**random_take(rng, 30), "poses": take.poses, "trans": take.trans, "betas": take.betas},
    )
    convert_motion(path, tmp_path / "take.bvh", smplx_model=model_path)
    convert_motion(tmp_path / "take.bvh", tmp_path / "back.npz", betas_from=path)
    back = read_beat2_npz(tmp_path / "back.npz")
    angle = rotation_angle(_matrices(take), _matrices(back), degrees=False)
    assert angle.max() < 1e-5
    np.testing.assert_allclose(back.trans, take.trans, atol=1e-6)
    assert not back.expressions.any()  # a BVH has no face


def _resampled_bvh(motion: BvhMotion, fps: float) -> BvhMotion:
    """``motion`` (30 fps) played at ``fps`` by repeating or dropping frames in time."""
    n = int(round(motion.num_frames / 30 * fps))
    rows = np.minimum((np.arange(n) * 30 / fps).astype(int), motion.num_frames - 1)
    return motion.with_values(motion.values[rows], frame_time=1.0 / fps)


@pytest.mark.parametrize("fps", [30, 60, 120, 25, 24])
@pytest.mark.parametrize("duration", [None, 1.0, 0.71, 2.5, 0.01])
def test_any_duration_gives_round_duration_times_30_frames(model_path, rng, fps, duration):
    model = load_smplx_model(model_path)
    take = _take(rng, frames=40)
    motion = _resampled_bvh(beat2_to_bvh(take, rest_joints=model.rest_joints()), fps)
    out = bvh_to_beat2(motion, duration=duration)
    seconds = motion.num_frames / fps if duration is None else duration
    assert out.num_frames == max(1, round(seconds * 30))
    assert out.poses.dtype == np.float32 and np.all(np.isfinite(out.poses))


def test_60_fps_keeps_the_even_frames(model_path, rng):
    model = load_smplx_model(model_path)
    take = _take(rng, frames=40)
    motion = beat2_to_bvh(take, rest_joints=model.rest_joints())
    at60 = motion.with_values(motion.values, frame_time=1.0 / 60)  # 40 frames = 0.667 s at 60
    out = bvh_to_beat2(at60)
    assert out.num_frames == 20
    even = Beat2Motion(take.poses[::2], take.trans[::2], take.betas)
    _assert_same_motion(even, out)


def test_a_rotated_root_is_folded_into_the_pelvis(model_path, rng):
    model = load_smplx_model(model_path)
    take = _take(rng, frames=10)
    motion = beat2_to_bvh(take, rest_joints=model.rest_joints())
    values = np.array(motion.values)
    values[:, 3:6] = [25.0, -10.0, 40.0]  # root Z, X, Y
    turned = motion.with_values(values)
    out = bvh_to_beat2(turned)
    assert out.betas.shape == (300,) and not out.betas.any()  # no --betas: the mean shape
    pelvis_world = joint_positions(turned, joints=("pelvis",), hip_centric=False)[:, 0] / 100
    np.testing.assert_allclose(out.trans + model.rest_joints()[0], pelvis_world, atol=1e-6)
    root = Rotation.from_euler("ZXY", [25.0, -10.0, 40.0], degrees=True).as_matrix()
    expected = root @ _matrices(take)[:, 0]
    got = _matrices(out)[:, 0]
    assert rotation_angle(expected, got, degrees=False).max() < 1e-5
    np.testing.assert_allclose(out.poses[:, 3:], take.poses[:, 3:], atol=1e-5)


def test_face_joints_may_be_missing_or_kept_at_rest(model_path, rng):
    model = load_smplx_model(model_path)
    take = _take(rng, frames=8)
    motion = beat2_to_bvh(take, rest_joints=model.rest_joints())
    quiet = bvh_to_beat2(motion, face_at_rest=True).poses.reshape(8, 55, 3)
    assert not quiet[:, 22:25].any() and quiet[:, 15].any()
    np.testing.assert_allclose(
        bvh_to_beat2(motion).poses.reshape(8, 55, 3)[:, 22:25],
        take.poses.reshape(8, 55, 3)[:, 22:25],
        atol=1e-5,
    )


def test_a_bvh_on_another_skeleton_is_refused_naming_the_joints():
    skeleton = beat_skeleton()
    motion = BvhMotion(skeleton, 1 / 120, np.zeros((3, skeleton.num_channels), np.float32))
    with pytest.raises(BvhError, match="lacks 52 SMPL-X joint"):
        bvh_to_beat2(motion, path="beat.bvh")


def test_a_reparented_joint_is_refused(model_path, rng):
    model = load_smplx_model(model_path)
    motion = beat2_to_bvh(_take(rng, frames=3), rest_joints=model.rest_joints())
    joints = list(motion.skeleton.joints)
    elbow = motion.skeleton.index("left_elbow")
    joints[elbow] = replace(joints[elbow], parent=motion.skeleton.index("spine3"))
    moved = BvhMotion(Skeleton(tuple(joints)), motion.frame_time, motion.values)
    with pytest.raises(BvhError, match="left_elbow hangs from spine3; in SMPL-X it hangs from"):
        bvh_to_beat2(moved)


def test_the_neutral_shape_and_another_takes_shape(model_path, rng, tmp_path):
    model = load_smplx_model(model_path)
    arrays = random_take(rng, 6)
    take = write_take(tmp_path / "a.npz", arrays)
    other = write_take(tmp_path / "b.npz", {**arrays, "betas": -arrays["betas"]})
    for kwargs, betas in (
        ({}, arrays["betas"]),
        ({"neutral_shape": True}, None),
        ({"betas_from": other}, -arrays["betas"]),
    ):
        out = tmp_path / "x.bvh"
        convert_motion(take, out, smplx_model=model_path, **kwargs)
        pelvis = read_bvh(out).skeleton.joints[1].offset
        np.testing.assert_allclose(pelvis, model.rest_joints(betas)[0] * 100, atol=1e-5)


def test_the_model_gives_the_pelvis_rest_for_the_stored_shape(model_path, rng, tmp_path):
    """BVH -> npz with a model: trans is measured from the pelvis of the stored betas."""
    model = load_smplx_model(model_path)
    arrays = random_take(rng, 6)
    take = write_take(tmp_path / "a.npz", arrays)
    convert_motion(take, tmp_path / "a.bvh", smplx_model=model_path, neutral_shape=True)
    convert_motion(tmp_path / "a.bvh", tmp_path / "b.npz", smplx_model=model_path, betas_from=take)
    back = read_beat2_npz(tmp_path / "b.npz")
    shift = model.rest_joints()[0] - model.rest_joints(arrays["betas"])[0]
    np.testing.assert_allclose(back.trans, arrays["trans"] + shift, atol=1e-6)


def test_finger_flexion_signs_and_the_mean_hand(rng):
    poses = np.zeros((1, 165))
    poses[0, 3 * 40 + 2] = 0.5  # right index1 about +z: toward the palm
    poses[0, 3 * 25 + 2] = -0.5  # left index1 about -z: toward the palm
    flexion = finger_flexion(poses)
    assert flexion[0, :, 0, 0].tolist() == [0.5, 0.5]
    assert not flexion[0, :, 1:].any()
    mean = np.zeros((2, 15, 3))
    mean[:, :, 2] = [[-0.1], [0.1]]
    np.testing.assert_allclose(finger_flexion(poses, hands_mean=mean)[0, :, 0, 0], [0.6, 0.6])


def test_the_real_takes_hands_are_relative_to_a_flat_hand(samples):
    """docs/beat2.md: the measurement behind flat_hand_mean=True."""
    source = samples / "beat2" / REAL
    if not source.is_file():
        pytest.skip(f"{source} not found")
    flexion = np.degrees(finger_flexion(read_beat2_npz(source).poses))
    curl = flexion.sum(axis=-1)  # (T, hand, finger)
    assert 30 < np.median(curl) < 50  # a relaxed hand
    assert np.percentile(curl, 1, axis=0).min() < 10  # nearly flat at times
    outer = flexion[:, :, [0, 1, 3], 1:]  # the outer joints of index, middle, ring
    assert outer.min() > -1.5  # they stop at straight: the solver's joint limit at 0


# ----------------------------------------------------------------------------------------------
# the command


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


def test_qpg_convert_both_ways(model_path, rng, tmp_path):
    take = write_take(tmp_path / "2_scott_0_1_1.npz", random_take(rng, 15))
    result = invoke("convert", take, "-o", tmp_path / "t.bvh", "--smplx-model", model_path)
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and "15 frames at 30 fps" in result.output
    result = invoke("convert", tmp_path / "t.bvh", "-o", tmp_path / "t.npz", "--betas", take)
    assert result.exit_code == 0, result.output
    _assert_same_motion(read_beat2_npz(take), read_beat2_npz(tmp_path / "t.npz"))


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("{take}", "-o", "{d}/o.bvh"), "no SMPL-X model file was given"),
        (("{take}", "-o", "{d}/o.bvh", "--smplx-model", "{d}/none.npz"), "smpl-x.is.tue.mpg.de"),
        (("{take}", "-o", "{take}"), "destroy that input"),
        (("{take}", "-o", "{d}/o.txt"), "neither a .bvh nor an .npz"),
        (("{take}", "-o", "{d}/o.npz"), "is already an npz"),
        (
            ("{d}/bad.npz", "-o", "{d}/o.bvh", "--smplx-model", "{model}"),
            "neither a BEAT2 motion npz nor a BVH",
        ),
        (("{d}/absent.npz", "-o", "{d}/o.bvh"), "does not exist"),
        (
            ("{take}", "-o", "{d}/o.bvh", "--betas", "{take}", "--neutral-shape"),
            "--neutral-shape and --betas",
        ),
    ],
)
def test_qpg_convert_errors_are_one_line_and_write_nothing(
    model_path, rng, tmp_path, args, expected
):
    take = write_take(tmp_path / "take.npz", random_take(rng, 5))
    (tmp_path / "bad.npz").write_text("not a zip")
    before = sorted(p.name for p in tmp_path.iterdir())
    filled = [a.format(take=take, d=tmp_path, model=model_path) for a in args]
    result = invoke("convert", *filled)
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert read_beat2_npz(take).num_frames == 5  # the input is untouched


def test_qpg_convert_a_beat_bvh_to_npz_names_the_missing_joints(tmp_path):
    skeleton = beat_skeleton()
    path = tmp_path / "beat.bvh"
    write_bvh(path, BvhMotion(skeleton, 1 / 120, np.zeros((2, skeleton.num_channels), np.float32)))
    result = invoke("convert", path, "-o", tmp_path / "out.npz")
    assert result.exit_code == 2
    assert "is not on the SMPL-X skeleton" in result.output and "pelvis" in result.output
    assert not (tmp_path / "out.npz").exists()
