"""VRM Animation (``.vrma``) files: read back with pygltflib, their structure as the
VRMC_vrm_animation 1.0 specification asks and their rotations as the BVH's (issue 26).

The file's nodes have identity rest rotations (the VRM T-pose's normalized bones), so a node's
world rotation is the product of the keys down its chain: it must be the BVH joint's world
rotation times a constant rest correction, none where BEAT's rest already is the VRM T-pose.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from qpg_cli.errors import InputError, QpgError
from qpg_cli.features import local_rotations
from qpg_cli.inertialize import quat_to_matrix
from qpg_cli.kinematics import forward_kinematics_rotations
from qpg_cli.retarget import VRM_BONES, humanoid_map, retarget, write_vrma
from qpg_cli.rotations import rotation_angle
from retarget_helpers import mixamo_apose

pytest.importorskip("pygltflib")


@pytest.fixture
def source(beat_motion):
    return beat_motion


def _read_vrma(path):
    import pygltflib as gl

    gltf = gl.GLTF2.load_binary(str(path))
    blob = gltf.binary_blob()
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}

    def data(accessor: int) -> np.ndarray:
        acc = gltf.accessors[accessor]
        view = gltf.bufferViews[acc.bufferView]
        assert acc.componentType == gl.FLOAT
        n = width[acc.type]
        raw = np.frombuffer(
            blob, "<f4", count=acc.count * n, offset=view.byteOffset + acc.byteOffset
        )
        return raw.reshape(acc.count, n)

    return gltf, data


def _quat_matrices(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)[..., [3, 0, 1, 2]]  # (x, y, z, w) -> (w, x, y, z)
    return quat_to_matrix(q / np.linalg.norm(q, axis=-1, keepdims=True))


def _world_rotations(gltf, data) -> dict[str, np.ndarray]:
    """Bone -> world rotation per key (T, 3, 3): rest rotations are identity, so the product of
    the keys down the node chain."""
    anim = gltf.animations[0]
    local = {
        c.target.node: _quat_matrices(data(anim.samplers[c.sampler].output))
        for c in anim.channels
        if c.target.path == "rotation"
    }
    parent = {c: i for i, node in enumerate(gltf.nodes) for c in node.children}
    world: dict[int, np.ndarray] = {}
    for node in sorted(local):  # parents have lower indices
        world[node] = world[parent[node]] @ local[node] if node in parent else local[node]
    return {gltf.nodes[n].name: w for n, w in world.items()}


def test_vrma_structure_and_rotations(source, tmp_path):
    path = write_vrma(tmp_path / "out.vrma", source)
    gltf, data = _read_vrma(path)
    doc = json.loads(gltf.gltf_to_json())
    assert gltf.asset.version == "2.0" and doc["extensionsUsed"] == ["VRMC_vrm_animation"]
    ext = doc["extensions"]["VRMC_vrm_animation"]
    assert ext["specVersion"] == "1.0"
    bones = {b: v["node"] for b, v in ext["humanoid"]["humanBones"].items()}
    required = ["hips", "spine", "head"] + [
        f"{s}{p}"
        for s in ("left", "right")
        for p in ("UpperLeg", "LowerLeg", "Foot", "UpperArm", "LowerArm", "Hand")
    ]
    assert set(required) <= set(bones) and set(bones) <= set(VRM_BONES)
    assert len(bones) == 52  # BEAT has every VRM bone but the eyes (never animated) and jaw
    parent = {c: i for i, node in enumerate(gltf.nodes) for c in node.children}
    for bone, node in bones.items():
        n = gltf.nodes[node]
        assert n.name == bone and n.rotation is None and n.scale is None and n.matrix is None
    assert gltf.nodes[parent[bones["leftUpperArm"]]].name == "leftShoulder"
    assert gltf.nodes[parent[bones["leftThumbMetacarpal"]]].name == "leftHand"
    assert gltf.nodes[parent[bones["neck"]]].name == "upperChest"
    assert gltf.scenes[gltf.scene].nodes == [bones["hips"]]

    anim = gltf.animations[0]
    paths = {(c.target.node, c.target.path): anim.samplers[c.sampler] for c in anim.channels}
    assert [n for n, p in paths if p == "translation"] == [bones["hips"]]
    assert {n for n, p in paths if p == "rotation"} == set(bones.values())
    assert {s.interpolation for s in anim.samplers} == {"LINEAR"}
    times = data(paths[(bones["hips"], "rotation")].input)[:, 0]
    np.testing.assert_allclose(times, np.arange(source.num_frames) / 60.0, atol=1e-6)

    world = _world_rotations(gltf, data)
    smap = humanoid_map(source.skeleton)
    bvh_world = forward_kinematics_rotations(
        parents=source.skeleton.parents, rotations=local_rotations(source)
    )
    unchanged = ["hips", "spine", "chest", "upperChest", "neck", "head"] + [
        f"{s}{p}"
        for s in ("left", "right")
        for p in ("Shoulder", "UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg", "Foot")
    ]
    for bone in bones:
        offset = np.swapaxes(bvh_world[:, smap.bones[bone]], -1, -2) @ world[bone]
        # the file's world rotation is the BVH's times a constant rest correction ...
        assert rotation_angle(offset, offset[:1]).max() < 0.01, bone
        if bone in unchanged:  # ... none where BEAT's rest already is the VRM T-pose
            assert rotation_angle(offset[0], np.eye(3)) < 0.01, bone
    # the hips' translation: the BVH's, in metres, above the standing height
    hips = data(paths[(bones["hips"], "translation")].output)
    moved = (source.values[:, :3] - source.values[0, :3]) * 0.01
    np.testing.assert_allclose(hips - hips[0], moved, atol=1e-6)
    assert hips[0, 1] == pytest.approx(gltf.nodes[bones["hips"]].translation[1], abs=1e-4)


def test_vrma_of_an_a_pose_motion_matches_the_t_pose_one(source, tmp_path):
    """The rig is turned into the VRM T-pose: an A-pose character's motion gives the same arm
    directions as the BEAT original it was retargeted from."""
    arms = {"UpperArm": "LowerArm", "LowerArm": "Hand"}
    directions = []
    for name, motion in (("beat", source), ("apose", retarget(source, mixamo_apose()))):
        gltf, data = _read_vrma(write_vrma(tmp_path / f"{name}.vrma", motion))
        world = _world_rotations(gltf, data)
        node = {n.name: n for n in gltf.nodes}
        out = []
        for side in ("left", "right"):
            for bone, child in arms.items():
                rest = np.array(node[side + child].translation)
                assert abs(abs(rest[0]) - np.linalg.norm(rest)) < 1e-6  # along X at rest
                d = world[side + bone] @ rest
                out.append(d / np.linalg.norm(d, axis=-1, keepdims=True))
        directions.append(np.stack(out, 1))
    a, b = directions[0][::2], directions[1]  # the A-pose character is at 30 fps
    angle = np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))
    assert np.percentile(angle, 95) < 1.0


def test_without_pygltflib_a_vrma_is_one_line_saying_how_to_install(source, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pygltflib", None)  # import fails as if not installed
    with pytest.raises(QpgError, match=r"pip install 'qpg\[vrm\]'"):
        write_vrma(tmp_path / "out.vrma", source)
    assert list(tmp_path.iterdir()) == []


def test_a_motion_without_frames_is_refused(source, tmp_path):
    empty = source.with_values(source.values[:0])
    with pytest.raises(InputError, match="no frames"):
        write_vrma(tmp_path / "out.vrma", empty)
    assert list(tmp_path.iterdir()) == []
