"""Motion features: rotations from BVH channels, resampling, mirror, statistics and the inverse."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from qpg_cli.bvh import BvhMotion, Joint, Skeleton, read_bvh, write_bvh
from qpg_cli.constants import FEATURE_DIM, FEATURE_FPS, UPPER_BODY_JOINTS
from qpg_cli.errors import BvhError
from qpg_cli.features import (
    features_to_motion,
    fps_round,
    joint_positions,
    local_rotations,
    mirror_features,
    motion_features,
    motion_fps,
    normalization_stats,
    resample_rotations,
)

# A small BEAT-like skeleton in file (depth-first) order: (name, parent, offset, end site).
# Left/right symmetric about x = 0 (the character's right is -X), as BEAT is.
_TREE = [
    ("Hips", None, (0.0, 0.0, 0.0), None),
    ("Spine", "Hips", (0.0, 6.3, -2.3), None),
    ("Spine1", "Spine", (0.0, 12.5, -2.2), None),
    ("Spine2", "Spine1", (0.0, 12.6, -1.1), None),
    ("Spine3", "Spine2", (0.0, 12.7, 0.0), None),
    ("Neck", "Spine3", (0.0, 16.3, 1.6), None),
    ("Neck1", "Neck", (0.0, 3.5, 0.3), None),
    ("Head", "Neck1", (0.0, 3.4, 0.6), (0.0, 9.7, 0.0)),
    ("RightShoulder", "Spine3", (-3.0, 11.6, 5.9), None),
    ("RightArm", "RightShoulder", (-19.6, 0.0, 0.0), None),
    ("RightForeArm", "RightArm", (-30.6, 0.0, 0.0), None),
    ("RightHand", "RightForeArm", (-25.5, 0.0, 0.0), (-9.3, 0.0, 0.0)),
    ("LeftShoulder", "Spine3", (3.0, 11.6, 5.9), None),
    ("LeftArm", "LeftShoulder", (19.6, 0.0, 0.0), None),
    ("LeftForeArm", "LeftArm", (30.6, 0.0, 0.0), None),
    ("LeftHand", "LeftForeArm", (25.5, 0.0, 0.0), (9.3, 0.0, 0.0)),
    ("RightUpLeg", "Hips", (-8.2, 0.0, 0.0), None),
    ("RightLeg", "RightUpLeg", (0.0, -42.8, 0.0), (0.0, -43.2, 0.0)),
    ("LeftUpLeg", "Hips", (8.2, 0.0, 0.0), None),
    ("LeftLeg", "LeftUpLeg", (0.0, -42.8, 0.0), (0.0, -43.2, 0.0)),
]


def _skeleton(order: str = "XYZ", *, rename: dict[str, str] | None = None) -> Skeleton:
    rename = rename or {}
    names = [t[0] for t in _TREE]
    rot = tuple(f"{a}rotation" for a in order)
    joints = []
    for name, parent, offset, site in _TREE:
        channels = ("Xposition", "Yposition", "Zposition", *rot) if parent is None else rot
        joints.append(
            Joint(
                rename.get(name, name),
                -1 if parent is None else names.index(parent),
                offset,
                channels,
                site,
            )
        )
    return Skeleton(tuple(joints))


def _synthetic_bvh(
    tmp_path: Path,
    rng: np.random.Generator,
    *,
    order: str = "XYZ",
    frames: int = 11,
    fps: int = 120,
    rename: dict[str, str] | None = None,
    name: str = "take.bvh",
) -> BvhMotion:
    """Random smooth-ish motion written to a real file and read back."""
    skel = _skeleton(order, rename=rename)
    values = rng.uniform(-60.0, 60.0, (frames, skel.num_channels))
    values[:, :3] = rng.normal(0.0, 5.0, (frames, 3)) + np.array([0.0, 90.0, 0.0])
    motion = BvhMotion(skel, 1.0 / fps, values.astype(np.float32))
    path = tmp_path / name
    write_bvh(path, motion)
    return read_bvh(path)


def _scipy_rotations(motion: BvhMotion, joint: str, order: str) -> np.ndarray:
    cols = motion.skeleton.rotation_columns(joint)
    return Rotation.from_euler(order, motion.values[:, cols], degrees=True).as_matrix()


def _orthonormal(features: np.ndarray, atol: float) -> None:
    m = features.reshape(-1, 3, 3).astype(np.float64)
    np.testing.assert_allclose(
        m @ np.swapaxes(m, 1, 2), np.broadcast_to(np.eye(3), m.shape), atol=atol
    )
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=atol)


def test_constants() -> None:
    assert len(UPPER_BODY_JOINTS) == 15
    assert UPPER_BODY_JOINTS[7:11] == ("RightShoulder", "RightArm", "RightForeArm", "RightHand")
    assert FEATURE_DIM == 135
    assert FEATURE_FPS == 60


def test_fps_rounding() -> None:
    assert fps_round(1 / 0.008333) == 120.0
    assert fps_round(1 / 0.0333333) == 30.0
    assert fps_round(1 / 0.004167) == 240.0
    ntsc = 30000 / 1001  # a real rate, 0.1 % below 30: kept, or audio sync would drift
    assert fps_round(ntsc) == ntsc


@pytest.mark.parametrize("order", ["XYZ", "ZYX", "YZX"])
def test_features_shape_fps_and_values(
    order: str, tmp_path: Path, rng: np.random.Generator
) -> None:
    motion = _synthetic_bvh(tmp_path, rng, order=order, frames=11)
    assert motion_fps(motion) == 120.0
    feats = motion_features(motion)
    assert feats.dtype == np.float32
    assert feats.shape == (6, 135)  # frames 0, 2, …, 10: the last frame is kept
    blocks = feats.reshape(6, 15, 3, 3)
    for k, joint in enumerate(UPPER_BODY_JOINTS):
        want = _scipy_rotations(motion, joint, order)[::2]
        np.testing.assert_allclose(blocks[:, k], want, atol=1e-6)
    # Local rotations of every joint, root included, come from the same declared order.
    rots = local_rotations(motion)
    assert rots.shape == (11, len(_TREE), 3, 3)
    np.testing.assert_allclose(rots[:, 0], _scipy_rotations(motion, "Hips", order), atol=1e-12)


def test_compat_euler_reads_file_columns_as_zxy(tmp_path: Path, rng: np.random.Generator) -> None:
    motion = _synthetic_bvh(tmp_path, rng, order="XYZ", frames=4)
    correct = motion_features(motion, fps=120)
    compat = motion_features(motion, fps=120, compat_euler=True)
    assert np.abs(compat - correct).max() > 0.1
    blocks = compat.reshape(4, 15, 3, 3)
    for k, joint in enumerate(UPPER_BODY_JOINTS):
        np.testing.assert_allclose(blocks[:, k], _scipy_rotations(motion, joint, "ZXY"), atol=1e-6)


def test_missing_joints_are_all_named(tmp_path: Path, rng: np.random.Generator) -> None:
    motion = _synthetic_bvh(
        tmp_path, rng, rename={"Neck1": "NeckTwist", "LeftHand": "LeftWrist"}, frames=2
    )
    with pytest.raises(BvhError) as info:
        motion_features(motion, path=tmp_path / "take.bvh")
    text = str(info.value)
    assert "needed for gesture features: Neck1, LeftHand" in text  # all missing, only those
    assert str(tmp_path / "take.bvh") in text
    assert "\n" not in text
    with pytest.raises(BvhError, match="LeftHand"):
        joint_positions(motion)
    with pytest.raises(BvhError, match="Neck1"):
        features_to_motion(np.zeros((1, 135)), template=motion)


def _euler_mirror(motion: BvhMotion) -> BvhMotion:
    """The reference's mirror on Euler channels: swap Left/Right, negate Y and Z angles and X."""
    skel = motion.skeleton
    old = np.asarray(motion.values, dtype=np.float64)
    new = old.copy()
    for joint in skel.joints:
        other = joint.name.replace("Right", "\0").replace("Left", "Right").replace("\0", "Left")
        src = skel.channel_columns(other)
        dst = skel.channel_columns(joint.name)
        for d, s, ch in zip(dst, src, joint.channels, strict=True):
            sign = -1.0 if ch in ("Yrotation", "Zrotation", "Xposition") else 1.0
            new[:, d] = sign * old[:, s]
    return motion.with_values(new)


@pytest.mark.parametrize("order", ["XYZ", "ZYX"])
def test_mirror_is_an_involution_and_matches_euler_mirror(
    order: str, tmp_path: Path, rng: np.random.Generator
) -> None:
    motion = _synthetic_bvh(tmp_path, rng, order=order, frames=6)
    feats = motion_features(motion)
    mirrored = mirror_features(feats)
    assert mirrored.dtype == feats.dtype
    np.testing.assert_array_equal(mirror_features(mirrored), feats)
    assert np.abs(mirrored - feats).max() > 0.1
    np.testing.assert_allclose(mirrored, motion_features(_euler_mirror(motion)), atol=1e-6)


def test_mirror_under_compat_reading(tmp_path: Path, rng: np.random.Generator) -> None:
    motion = _synthetic_bvh(tmp_path, rng, order="XYZ", frames=6)
    feats = motion_features(motion, compat_euler=True)
    np.testing.assert_allclose(
        mirror_features(feats, compat_euler=True),
        motion_features(_euler_mirror(motion), compat_euler=True),
        atol=1e-6,
    )


def test_mirror_reflects_joint_positions(tmp_path: Path, rng: np.random.Generator) -> None:
    motion = _synthetic_bvh(tmp_path, rng, frames=6)
    feats = motion_features(motion)
    pos = joint_positions(features_to_motion(feats, template=motion))
    pos_m = joint_positions(features_to_motion(mirror_features(feats), template=motion))
    swap = [
        UPPER_BODY_JOINTS.index(
            n.replace("Right", "\0").replace("Left", "Right").replace("\0", "Left")
        )
        for n in UPPER_BODY_JOINTS
    ]
    np.testing.assert_allclose(pos_m, pos[:, swap] * [-1.0, 1.0, 1.0], atol=1e-3)


def test_resample_120_to_60_keeps_even_frames(rng: np.random.Generator) -> None:
    rot = Rotation.random(9 * 2, random_state=1).as_matrix().reshape(9, 2, 3, 3)
    out = resample_rotations(rot, src_fps=120.0, dst_fps=60.0)
    assert out.shape == (5, 2, 3, 3)  # ceil(9 / 2): frame 8 is kept
    np.testing.assert_array_equal(out, rot[::2])
    # BEAT's "Frame Time: 0.008333" is 120.005 fps: still an exact 2:1 decimation.
    np.testing.assert_array_equal(resample_rotations(rot, src_fps=1 / 0.008333, dst_fps=60), out)
    np.testing.assert_array_equal(resample_rotations(rot, src_fps=60, dst_fps=60), rot)


def test_resample_30_to_60_interpolates_on_the_geodesic() -> None:
    # Small steps, as in real mocap.
    eul = np.cumsum(np.full((5, 3), 7.0), axis=0) * [1.0, -0.5, 2.0]
    rot = Rotation.from_euler("XYZ", eul, degrees=True)
    mats = rot.as_matrix()[:, None]
    out = resample_rotations(mats, src_fps=30, dst_fps=60)
    assert out.shape == (10, 1, 3, 3)  # every 1/60 s inside the 5/30 s of input
    np.testing.assert_allclose(out[0:10:2, 0], mats[:, 0], atol=1e-12)
    mid = Slerp(np.arange(5.0), rot)(np.arange(4) + 0.5).as_matrix()
    np.testing.assert_allclose(out[1:9:2, 0], mid, atol=1e-12)
    np.testing.assert_allclose(out[9, 0], mats[4, 0], atol=1e-12)  # past the end: held
    _orthonormal(out.reshape(-1, 9), atol=1e-12)


def test_resample_non_integer_ratio_frame_count() -> None:
    rot = np.broadcast_to(np.eye(3), (25, 3, 3, 3))
    assert resample_rotations(rot, src_fps=50, dst_fps=60).shape[0] == 30
    assert resample_rotations(rot, src_fps=25, dst_fps=60).shape[0] == 60
    assert resample_rotations(rot[:0], src_fps=25, dst_fps=60).shape[0] == 0


def test_features_from_30_fps_file(tmp_path: Path, rng: np.random.Generator) -> None:
    motion = _synthetic_bvh(tmp_path, rng, fps=30, frames=7, order="ZYX")
    feats = motion_features(motion)
    assert feats.shape == (14, 135)
    np.testing.assert_allclose(feats[::2], motion_features(motion, fps=30), atol=1e-7)
    _orthonormal(feats, atol=1e-5)


@pytest.mark.parametrize("compat", [False, True])
@pytest.mark.parametrize("order", ["XYZ", "ZXY"])
def test_features_to_motion_round_trip(
    order: str, compat: bool, tmp_path: Path, rng: np.random.Generator
) -> None:
    template = _synthetic_bvh(tmp_path, rng, order=order, frames=9)
    feats = motion_features(template, compat_euler=compat)
    motion = features_to_motion(feats, template=template, compat_euler=compat)
    out = tmp_path / "out.bvh"
    write_bvh(out, motion)
    back = read_bvh(out)
    assert back.num_frames == feats.shape[0]
    assert back.frame_time == pytest.approx(1 / 60, abs=1e-6)
    assert motion.frame_time == 1 / 60
    assert back.skeleton.same_topology(template.skeleton)
    np.testing.assert_allclose(motion_features(back, compat_euler=compat), feats, atol=1e-5)
    # Hips zeroed; every other joint keeps the template's first frame.
    np.testing.assert_array_equal(back.values[:, :6], 0.0)
    for name in ("RightUpLeg", "LeftLeg"):
        cols = template.skeleton.channel_columns(name)
        np.testing.assert_allclose(
            back.values[:, cols], template.values[[0] * 5][:, cols], atol=1e-6
        )


def test_features_to_motion_projects_noisy_matrices(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    template = _synthetic_bvh(tmp_path, rng, frames=4)
    feats = motion_features(template, fps=120)
    noisy = feats + rng.normal(0.0, 0.01, feats.shape).astype(np.float32)
    motion = features_to_motion(noisy, template=template, fps=120)
    assert np.all(np.isfinite(motion.values))
    again = motion_features(motion, fps=120)
    _orthonormal(again, atol=1e-5)
    assert np.abs(again - feats).max() < 0.05
    with pytest.raises(ValueError, match="135"):
        features_to_motion(np.zeros((3, 134)), template=template)


def test_normalization_stats_streams(rng: np.random.Generator) -> None:
    chunks = [rng.normal(3.0, 2.0, (n, 135)) for n in (7, 1, 0, 30)]
    chunks[1][:, 5] = 4.0
    allf = np.concatenate(chunks)
    allf[:, 10] = 1.5  # a constant channel
    chunks = np.split(allf, [7, 8, 8])
    mean, std = normalization_stats(iter(chunks))
    assert mean.shape == std.shape == (135,)
    assert mean.dtype == np.float64
    np.testing.assert_allclose(mean, allf.mean(axis=0), atol=1e-12)
    want = np.maximum(allf.std(axis=0), 0.01)
    np.testing.assert_allclose(std, want, atol=1e-12)
    assert std[10] == 0.01
    _, std5 = normalization_stats(chunks, min_std=5.0)
    assert np.all(std5 == 5.0)
    with pytest.raises(ValueError):
        normalization_stats([])


def test_joint_positions_hip_centric_and_translated(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    motion = _synthetic_bvh(tmp_path, rng, frames=5)
    pos = joint_positions(motion)
    assert pos.shape == (5, 15, 3)
    # Hip-centric: the root is at the origin and unrotated, so Spine sits at its offset.
    np.testing.assert_allclose(pos[:, 0], np.broadcast_to([0.0, 6.3, -2.3], (5, 3)), atol=1e-12)
    # An independent chain for the right hand: sum of offsets rotated by the global rotations.
    chain = [
        "Spine",
        "Spine1",
        "Spine2",
        "Spine3",
        "RightShoulder",
        "RightArm",
        "RightForeArm",
        "RightHand",
    ]
    offsets = {n: np.array(o) for n, _, o, _ in _TREE}
    glob = Rotation.identity(5)
    want = np.zeros((5, 3))
    for name in chain:
        want += glob.apply(offsets[name])
        cols = motion.skeleton.rotation_columns(name)
        glob = glob * Rotation.from_euler("XYZ", motion.values[:, cols], degrees=True)
    np.testing.assert_allclose(pos[:, UPPER_BODY_JOINTS.index("RightHand")], want, atol=1e-9)
    # Not hip-centric: root translation and rotation apply.
    world = joint_positions(motion, joints=["Hips", "Spine"], hip_centric=False)
    root_rot = Rotation.from_euler("XYZ", motion.values[:, 3:6], degrees=True)
    np.testing.assert_allclose(world[:, 0], motion.values[:, :3], atol=1e-9)
    np.testing.assert_allclose(
        world[:, 1], motion.values[:, :3] + root_rot.apply([0.0, 6.3, -2.3]), atol=1e-4
    )
    # Resampled: 120 -> 60 fps keeps frames 0, 2, 4.
    np.testing.assert_allclose(joint_positions(motion, fps=60), pos[::2], atol=1e-12)


def test_beat_sample_features(samples: Path) -> None:
    motion = read_bvh(samples / "beat" / "2_scott_0_1_1.bvh_rot_vis.bvh")
    assert motion_fps(motion) == 120.0
    feats = motion_features(motion)
    assert feats.shape == (479, 135)  # ceil(957 / 2)
    _orthonormal(feats, atol=1e-5)
    first = feats[0].reshape(15, 3, 3)
    k = UPPER_BODY_JOINTS.index("RightForeArm")
    np.testing.assert_allclose(
        first[k], _scipy_rotations(motion, "RightForeArm", "XYZ")[0], atol=1e-6
    )
    back = features_to_motion(feats, template=motion)
    np.testing.assert_allclose(motion_features(back), feats, atol=1e-5)
    pos = joint_positions(motion, fps=60)
    assert pos.shape == (479, 15, 3)
    # The spine chain stays above the hips; bones keep their lengths in cm.
    assert np.all(pos[:, 1:7, 1] > 0)
    forearm = np.linalg.norm(pos[:, 9] - pos[:, 8], axis=-1)
    np.testing.assert_allclose(forearm, np.hypot(30.623638, 0.000011), atol=1e-9)


def test_zeggs_sample_features(samples: Path) -> None:
    motion = read_bvh(samples / "other" / "zeggs_067_Speech_2_x_1_0_30fps.bvh")
    assert motion_fps(motion) == 30.0
    assert motion.num_frames == 2065
    assert motion.skeleton.joints[motion.skeleton.index("RightArm")].rotation_order == "ZYX"
    feats = motion_features(motion)
    assert feats.shape == (4130, 135)
    _orthonormal(feats, atol=1e-5)
    np.testing.assert_allclose(feats[::2], motion_features(motion, fps=30), atol=1e-7)
    assert joint_positions(motion, fps=60).shape == (4130, 15, 3)
