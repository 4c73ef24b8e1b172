"""Forward kinematics on small hand-made trees with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qpg_cli.kinematics import (
    end_site_positions,
    forward_kinematics,
    forward_kinematics_rotations,
)
from qpg_cli.rotations import euler_to_matrix


def _rz(deg: float) -> np.ndarray:
    return euler_to_matrix(np.array([0.0, 0.0, deg]), "XYZ")


def _rx(deg: float) -> np.ndarray:
    return euler_to_matrix(np.array([deg, 0.0, 0.0]), "XYZ")


PARENTS = np.array([-1, 0, 1])
OFFSETS = np.array([[0.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 5.0, 0.0]])


def test_three_joint_chain_known_positions() -> None:
    # Frame 0: rest pose; frame 1: root turned +90° about Z, middle joint +90° about X.
    rest = np.broadcast_to(np.eye(3), (3, 3, 3))
    bent = np.stack([_rz(90.0), _rx(90.0), np.eye(3)])
    rotations = np.stack([rest, bent])
    root = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    pos = forward_kinematics(
        parents=PARENTS, offsets=OFFSETS, rotations=rotations, root_positions=root
    )
    assert pos.shape == (2, 3, 3)
    np.testing.assert_allclose(pos[0], [[0, 0, 0], [0, 10, 0], [0, 15, 0]], atol=1e-12)
    # Rz(90) takes the child offset (0, 10, 0) to (-10, 0, 0); Rz(90) Rx(90) takes (0, 5, 0) to
    # (0, 0, 5).
    np.testing.assert_allclose(pos[1], [[1, 2, 3], [-9, 2, 3], [-9, 2, 8]], atol=1e-12)


def test_global_rotations_compose_parent_first() -> None:
    local = Rotation.random(12, random_state=5).as_matrix().reshape(4, 3, 3, 3)
    glob = forward_kinematics_rotations(parents=PARENTS, rotations=local)
    np.testing.assert_allclose(glob[:, 0], local[:, 0])
    np.testing.assert_allclose(glob[:, 1], local[:, 0] @ local[:, 1], atol=1e-12)
    np.testing.assert_allclose(glob[:, 2], local[:, 0] @ local[:, 1] @ local[:, 2], atol=1e-12)


def test_root_without_translation_sits_at_its_offset_and_branches() -> None:
    parents = np.array([-1, 0, 0, 2])
    offsets = np.array([[0.0, 90.0, 0.0], [-8.0, 0.0, 0.0], [8.0, 0.0, 0.0], [0.0, -40.0, 0.0]])
    rot = np.broadcast_to(np.eye(3), (1, 4, 3, 3)).copy()
    rot[0, 2] = _rx(90.0)  # +90° about X takes the thigh (0, -40, 0) to (0, 0, -40)
    pos = forward_kinematics(parents=parents, offsets=offsets, rotations=rot)
    np.testing.assert_allclose(
        pos[0], [[0, 90, 0], [-8, 90, 0], [8, 90, 0], [8, 90, -40]], atol=1e-12
    )


def test_bone_lengths_are_preserved(rng: np.random.Generator) -> None:
    rot = Rotation.random(30, random_state=11).as_matrix().reshape(10, 3, 3, 3)
    pos = forward_kinematics(
        parents=PARENTS, offsets=OFFSETS, rotations=rot, root_positions=rng.normal(size=(10, 3))
    )
    np.testing.assert_allclose(np.linalg.norm(pos[:, 1] - pos[:, 0], axis=-1), 10.0)
    np.testing.assert_allclose(np.linalg.norm(pos[:, 2] - pos[:, 1], axis=-1), 5.0)


def test_end_sites_follow_their_joint() -> None:
    rot = np.stack([_rz(90.0), np.eye(3), np.eye(3)])[None]
    pos = forward_kinematics(parents=PARENTS, offsets=OFFSETS, rotations=rot)
    glob = forward_kinematics_rotations(parents=PARENTS, rotations=rot)
    sites = end_site_positions(
        positions=pos, global_rotations=glob, site_parents=[2], site_offsets=[[0.0, 2.0, 0.0]]
    )
    np.testing.assert_allclose(sites, [[[-17.0, 0.0, 0.0]]], atol=1e-12)


def test_parent_after_child_is_rejected() -> None:
    with pytest.raises(ValueError, match="parent"):
        forward_kinematics(
            parents=np.array([-1, 2, 0]),
            offsets=OFFSETS,
            rotations=np.broadcast_to(np.eye(3), (1, 3, 3, 3)),
        )
    with pytest.raises(ValueError, match="shape"):
        forward_kinematics(parents=PARENTS, offsets=OFFSETS, rotations=np.zeros((1, 2, 3, 3)))
