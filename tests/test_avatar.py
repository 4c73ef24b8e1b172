"""The page's default avatar (``qpg_cli.retarget.avatar``): read back with pygltflib, a VRM 1.0
humanoid whose bones are those of the ``.vrma`` files qpg writes, and a closed body skinned at
rest (issue 26). That three-vrm loads it and plays a ``.vrma`` on it: tests/test_page_browser.py.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from qpg_cli.errors import QpgError
from qpg_cli.retarget import VRM_BONES, write_vrma
from qpg_cli.retarget.avatar import VRM_LICENSE_URL, avatar_bytes, avatar_rig, write_avatar

gl = pytest.importorskip("pygltflib")

#: The bones VRM 1.0 requires of every humanoid (humanoid.md, "Required: Yes").
REQUIRED = ["hips", "spine", "head"] + [
    f"{s}{p}"
    for s in ("left", "right")
    for p in ("UpperLeg", "LowerLeg", "Foot", "UpperArm", "LowerArm", "Hand")
]


@pytest.fixture(scope="module")
def avatar(tmp_path_factory):
    path = write_avatar(tmp_path_factory.mktemp("avatar") / "qpg.vrm")
    return gl.GLTF2.load_binary(str(path))


def _data(gltf, accessor: int) -> np.ndarray:
    acc = gltf.accessors[accessor]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {gl.FLOAT: "<f4", gl.UNSIGNED_BYTE: "u1", gl.UNSIGNED_SHORT: "<u2"}[acc.componentType]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    raw = np.frombuffer(gltf.binary_blob(), dtype, count=acc.count * width, offset=view.byteOffset)
    return raw.reshape(acc.count, width)


def _parents(gltf) -> dict[int, int]:
    return {c: i for i, node in enumerate(gltf.nodes) for c in node.children}


def _world_positions(gltf) -> dict[int, np.ndarray]:
    parent = _parents(gltf)
    out: dict[int, np.ndarray] = {}
    for i, node in enumerate(gltf.nodes):  # parents come first
        if node.translation is None:
            continue
        t = np.array(node.translation)
        out[i] = out[parent[i]] + t if i in parent else t
    return out


def test_the_avatar_is_a_vrm_1_humanoid_with_fingers(avatar):
    doc = json.loads(avatar.gltf_to_json())
    assert avatar.asset.version == "2.0" and doc["extensionsUsed"] == ["VRMC_vrm"]
    vrm = doc["extensions"]["VRMC_vrm"]
    assert vrm["specVersion"] == "1.0"
    meta = vrm["meta"]
    assert meta["name"] and meta["authors"] == ["qpg"] and meta["licenseUrl"] == VRM_LICENSE_URL
    bones = {b: v["node"] for b, v in vrm["humanoid"]["humanBones"].items()}
    assert set(REQUIRED) <= set(bones) <= set(VRM_BONES)
    assert len(bones) == 52  # every VRM bone but the eyes and the jaw: fingers and thumbs too
    assert all(f"{s}{f}Distal" in bones for s in ("left", "right") for f in ("Index", "Little"))
    parent = _parents(avatar)
    rig = avatar_rig().skeleton
    for joint in rig.joints:  # the rig's hierarchy and lengths, in metres
        node = avatar.nodes[bones[joint.name]]
        assert node.name == joint.name
        # identity rest rotations: the raw bones are the normalized ones
        assert node.rotation is None and node.scale is None and node.matrix is None
        np.testing.assert_allclose(node.translation, np.array(joint.offset) * 0.01, atol=1e-9)
        if joint.parent >= 0:
            assert parent[bones[joint.name]] == bones[rig.joints[joint.parent].name]
    assert avatar.scenes[avatar.scene].nodes[0] == bones["hips"]


def test_a_vrma_from_qpg_has_the_avatars_bones_and_hierarchy(avatar, beat_motion, tmp_path):
    """The ``.vrma`` of a motion qpg writes drives exactly the avatar's bones, parent by parent."""
    vrma = gl.GLTF2.load_binary(str(write_vrma(tmp_path / "m.vrma", beat_motion)))

    def tree(gltf) -> dict[str, str | None]:
        parent = _parents(gltf)
        names = {i: n.name for i, n in enumerate(gltf.nodes)}
        ext = json.loads(gltf.gltf_to_json())["extensions"]
        humans = next(v for k, v in ext.items() if k.startswith("VRMC_vrm"))
        nodes = {v["node"] for v in humans["humanoid"]["humanBones"].values()}
        return {names[i]: names.get(parent.get(i)) for i in nodes}

    assert tree(vrma) == tree(avatar)


def test_the_body_is_skinned_at_rest_and_closed(avatar):
    skin = avatar.skins[0]
    bones = json.loads(avatar.gltf_to_json())["extensions"]["VRMC_vrm"]["humanoid"]["humanBones"]
    assert sorted(skin.joints) == sorted(v["node"] for v in bones.values())
    world = _world_positions(avatar)
    ibm = _data(avatar, skin.inverseBindMatrices).reshape(-1, 4, 4)  # column-major rows
    for k, node in enumerate(skin.joints):  # the inverse of each bone's rest transform
        expected = np.eye(4)
        expected[3, :3] = -world[node]
        np.testing.assert_allclose(ibm[k], expected, atol=1e-6)
    mesh_node = next(n for n in avatar.nodes if n.mesh is not None)
    assert mesh_node.skin == 0
    carried = set()
    lowest, highest = np.inf, -np.inf
    for prim in avatar.meshes[mesh_node.mesh].primitives:
        pos = _data(avatar, prim.attributes.POSITION)
        nrm = _data(avatar, prim.attributes.NORMAL)
        joints = _data(avatar, prim.attributes.JOINTS_0)
        weights = _data(avatar, prim.attributes.WEIGHTS_0) / 255.0
        tris = _data(avatar, prim.indices).reshape(-1, 3)
        np.testing.assert_allclose(weights.sum(1), 1.0)
        assert joints.max() < len(skin.joints)
        carried |= set(joints[weights > 0].tolist())
        np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
        # every triangle faces outward: its winding agrees with its corners' normals
        a, b, c = pos[tris[:, 0]], pos[tris[:, 1]], pos[tris[:, 2]]
        face = np.cross(b - a, c - a)
        big = np.linalg.norm(face, axis=1) > 1e-12
        assert (np.einsum("ij,ij->i", face, nrm[tris].sum(1))[big] > 0).all()
        # closed: every edge is shared by exactly two triangles, in opposite directions
        edges = np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]])
        forward = {tuple(e) for e in edges.tolist()}
        assert len(forward) == len(edges) and {(b, a) for a, b in forward} == forward
        lowest, highest = min(lowest, pos[:, 1].min()), max(highest, pos[:, 1].max())
    names = {k: avatar.nodes[n].name for k, n in enumerate(skin.joints)}
    # every bone carries a part of the body but the toes (the shoe rides on the foot)
    assert {names[k] for k in set(range(len(skin.joints))) - carried} == {"leftToes", "rightToes"}
    assert 0.0 <= lowest < 0.01 and 1.6 < highest < 1.9  # stands on the floor, 1.6-1.9 m tall


def test_the_avatar_is_the_same_bytes_every_time(tmp_path):
    first = avatar_bytes()
    avatar_bytes.cache_clear()
    assert avatar_bytes() == first
    assert write_avatar(tmp_path / "a.vrm").read_bytes() == first
    assert [p.name for p in tmp_path.iterdir()] == ["a.vrm"]  # nothing else left behind


def test_without_pygltflib_the_avatar_is_one_line_saying_how_to_install(monkeypatch, tmp_path):
    avatar_bytes.cache_clear()
    monkeypatch.setitem(sys.modules, "pygltflib", None)  # import fails as if not installed
    try:
        with pytest.raises(QpgError, match=r"pip install 'qpg\[vrm\]'"):
            write_avatar(tmp_path / "a.vrm")
    finally:
        avatar_bytes.cache_clear()
    assert list(tmp_path.iterdir()) == []
