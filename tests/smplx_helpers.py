"""A small synthetic SMPL-X model file and BEAT2 takes for the tests (the real model is licensed
and never shipped): the real model's keys and layouts with few vertices and made-up numbers."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from qpg_cli.smplx.joints import JOINT_NAMES, NUM_JOINTS, PARENTS

# A rough standing body in metres (not SMPL-X's numbers): each joint's offset from its parent,
# y up, facing +z, the left side at +x.
_BODY_OFFSETS = {
    "pelvis": (0.0, -0.35, 0.01),
    "left_hip": (0.06, -0.09, 0.0),
    "left_knee": (0.01, -0.38, 0.0),
    "left_ankle": (0.0, -0.40, -0.03),
    "left_foot": (0.0, -0.05, 0.12),
    "spine1": (0.0, 0.11, -0.01),
    "spine2": (0.0, 0.13, 0.01),
    "spine3": (0.0, 0.05, 0.0),
    "neck": (0.0, 0.22, -0.02),
    "head": (0.0, 0.09, 0.04),
    "jaw": (0.0, 0.02, 0.06),
    "left_eye_smplhf": (0.03, 0.07, 0.09),
    "left_collar": (0.07, 0.12, 0.0),
    "left_shoulder": (0.11, 0.03, -0.01),
    "left_elbow": (0.26, -0.01, -0.02),
    "left_wrist": (0.25, 0.01, 0.0),
}
_FINGER_BASES = {
    "index": (0.09, -0.01, 0.03),
    "middle": (0.095, -0.01, 0.005),
    "pinky": (0.075, -0.015, -0.04),
    "ring": (0.09, -0.01, -0.02),
    "thumb": (0.03, -0.02, 0.03),
}


def _offset(name: str) -> np.ndarray:
    side = name.split("_")[0]
    base = name.replace("right_", "left_")
    if base in _BODY_OFFSETS:
        off = np.array(_BODY_OFFSETS[base])
    else:
        finger, k = base.removeprefix("left_")[:-1], int(base[-1])
        off = np.array(_FINGER_BASES[finger]) * (1.0 if k == 1 else 0.35)
    return off * (np.array([-1.0, 1.0, 1.0]) if side == "right" else 1.0)


def rest_joints() -> np.ndarray:
    """The synthetic model's rest joints (mean shape), shape (55, 3), metres."""
    joints = np.zeros((NUM_JOINTS, 3))
    for j, name in enumerate(JOINT_NAMES):
        parent = PARENTS[j]
        joints[j] = _offset(name) + (joints[parent] if parent >= 0 else 0.0)
    return joints


def _record(tag: str) -> str:
    Trap.unpickled.append(tag)
    return tag


class Trap:
    """An object whose unpickling (which qpg must never do) is recorded in :attr:`unpickled`."""

    unpickled: list[str] = []  # noqa: RUF012

    def __reduce__(self) -> tuple:
        return (_record, ("unpickled",))


def write_model(
    path: Path,
    *,
    components: int = 400,
    vertices_per_joint: int = 3,
    seed: int = 0,
    drop: tuple[str, ...] = (),
    objects: bool = True,
    **override: np.ndarray,
) -> Path:
    """Write a synthetic SMPL-X model file with the real file's keys and layouts.

    ``vertices_per_joint`` vertices sit around each rest joint and ``J_regressor`` averages them,
    so the mean shape's rest joints are :func:`rest_joints` exactly; ``shapedirs`` moves them a
    few millimetres per unit of shape. ``objects`` adds object arrays (dicts, a :class:`Trap`) as
    the real file has; ``drop`` leaves keys out, ``override`` replaces them.
    """
    rng = np.random.default_rng(seed)
    joints = rest_joints()
    n = vertices_per_joint
    spread = rng.normal(scale=0.01, size=(NUM_JOINTS, n, 3))
    spread -= spread.mean(axis=1, keepdims=True)
    v_template = (joints[:, None, :] + spread).reshape(-1, 3)
    vertices = len(v_template)
    regressor = np.zeros((NUM_JOINTS, vertices))
    for j in range(NUM_JOINTS):
        regressor[j, j * n : (j + 1) * n] = 1.0 / n
    kintree = np.stack([PARENTS, np.arange(NUM_JOINTS)]).astype(np.int64)
    kintree[0, 0] = 4294967295  # as in the real file: the root's parent is uint32(-1)
    arrays: dict[str, np.ndarray] = {
        "v_template": v_template,
        "shapedirs": rng.normal(scale=0.002, size=(vertices, 3, components)),
        "J_regressor": regressor,
        "kintree_table": kintree,
        "f": rng.integers(0, vertices, size=(2 * vertices, 3)).astype(np.uint32),
        "weights": rng.random((vertices, NUM_JOINTS)),
        "posedirs": rng.normal(scale=1e-3, size=(vertices, 3, 9 * (NUM_JOINTS - 1))),
        "hands_meanl": rng.normal(scale=0.2, size=45),
        "hands_meanr": rng.normal(scale=0.2, size=45),
        "hands_componentsl": np.eye(45),
        "hands_componentsr": np.eye(45),
    }
    if objects:
        arrays["joint2num"] = np.array({"pelvis": 0, "trap": Trap()}, dtype=object)
        arrays["part2num"] = np.array([Trap()], dtype=object)
    for key in drop:
        arrays.pop(key)
    arrays.update(override)
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)  # object arrays are pickled here, as in the real file
    return path


def random_take(rng: np.random.Generator, frames: int = 45) -> dict[str, np.ndarray]:
    """The seven arrays of a plausible BEAT2 take, in the dataset's dtypes."""
    t = np.linspace(0.0, 1.0, frames)[:, None]
    poses = rng.normal(scale=0.4, size=(1, 165)) + 0.3 * np.sin(6.0 * t + rng.random((1, 165)) * 6)
    trans = np.array([0.2, 1.29, -0.37]) + 0.05 * np.sin(3.0 * t + np.arange(3))
    return {
        "betas": rng.normal(size=300).astype(np.float32),
        "poses": poses.astype(np.float32),
        "expressions": rng.normal(size=(frames, 100)),
        "trans": trans.astype(np.float64),
        "model": np.array("smplx2020"),
        "gender": np.array("neutral"),
        "mocap_frame_rate": np.array(30, dtype=np.int32),
    }


def write_take(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    """Write arrays as an npz (uncompressed, as BEAT2's files)."""
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path
