"""Euler angles <-> rotation matrices in the BVH convention, and projection onto rotations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qpg_cli.rotations import (
    EULER_ORDERS,
    elementary_matrix,
    euler_to_matrix,
    matrix_to_euler,
    rotation_lerp,
    rotation_project,
)


def _random_angles(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Angles in degrees with the middle one away from ±90, so they are the unique solution."""
    a = rng.uniform(-179.0, 179.0, (*shape, 3))
    a[..., 1] = rng.uniform(-89.0, 89.0, shape)
    return a


def _hand_matrix(axis: str, deg: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(deg)), np.sin(np.deg2rad(deg))
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_euler_to_matrix_matches_scipy_intrinsic(order: str, rng: np.random.Generator) -> None:
    angles = _random_angles(rng, (4, 5))
    got = euler_to_matrix(angles, order)
    want = Rotation.from_euler(order, angles.reshape(-1, 3), degrees=True).as_matrix()
    assert got.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(got.reshape(-1, 3, 3), want, atol=1e-12)


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_euler_to_matrix_is_product_of_elementary_matrices(order: str) -> None:
    angles = np.array([31.0, -47.0, 118.0])
    want = (
        _hand_matrix(order[0], angles[0])
        @ _hand_matrix(order[1], angles[1])
        @ _hand_matrix(order[2], angles[2])
    )
    np.testing.assert_allclose(euler_to_matrix(angles, order), want, atol=1e-12)


def test_elementary_rotation_is_right_handed() -> None:
    # +90° about Z takes the X axis to the Y axis.
    np.testing.assert_allclose(elementary_matrix(90.0, "Z") @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(
        elementary_matrix(np.pi / 2, "X", degrees=False) @ [0, 1, 0], [0, 0, 1], atol=1e-12
    )


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_matrix_to_euler_round_trip(order: str, rng: np.random.Generator) -> None:
    angles = _random_angles(rng, (200,))
    back = matrix_to_euler(euler_to_matrix(angles, order), order)
    np.testing.assert_allclose(back, angles, atol=1e-9)
    rad = matrix_to_euler(
        euler_to_matrix(np.deg2rad(angles), order, degrees=False), order, degrees=False
    )
    np.testing.assert_allclose(rad, np.deg2rad(angles), atol=1e-11)


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_matrix_to_euler_inverts_scipy_matrices(order: str, rng: np.random.Generator) -> None:
    mats = Rotation.random(300, random_state=7).as_matrix()
    angles = matrix_to_euler(mats, order)
    np.testing.assert_allclose(
        Rotation.from_euler(order, angles, degrees=True).as_matrix(), mats, atol=1e-12
    )
    assert np.all(np.abs(angles[:, 1]) <= 90.0)
    assert np.all(np.abs(angles) <= 180.0)


@pytest.mark.parametrize("order", EULER_ORDERS)
@pytest.mark.parametrize("middle", [90.0, -90.0, 90.0 - 1e-7, -90.0 + 1e-5, 89.9])
def test_gimbal_lock_gives_finite_angles_that_reproduce_the_matrix(
    order: str, middle: float, rng: np.random.Generator
) -> None:
    angles = _random_angles(rng, (50,))
    angles[:, 1] = middle
    mats = euler_to_matrix(angles, order)
    back = matrix_to_euler(mats, order)
    assert np.all(np.isfinite(back))
    np.testing.assert_allclose(euler_to_matrix(back, order), mats, atol=1e-12)


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_near_gimbal_lock_with_noise_stays_accurate(order: str, rng: np.random.Generator) -> None:
    # Near lock the first and last angles are ill-conditioned separately; with slightly
    # non-orthogonal input (decoded features) the angles must still rebuild the matrix to about
    # the noise level, not to noise / cos(middle angle).
    angles = _random_angles(rng, (100,))
    angles[:, 1] = 90.0 - rng.uniform(0.0, 1e-3, 100)
    mats = euler_to_matrix(angles, order) + rng.normal(0.0, 1e-6, (100, 3, 3))
    back = matrix_to_euler(mats, order)
    np.testing.assert_allclose(euler_to_matrix(back, order), mats, atol=2e-5)
    projected = matrix_to_euler(rotation_project(mats), order)
    np.testing.assert_allclose(euler_to_matrix(projected, order), mats, atol=2e-5)


def test_exact_gimbal_lock_sets_last_angle_to_zero() -> None:
    mats = euler_to_matrix(np.array([30.0, 90.0, 20.0]), "XYZ")
    a, b, c = matrix_to_euler(mats, "XYZ")
    assert b == pytest.approx(90.0)
    assert c == pytest.approx(0.0, abs=1e-9)
    assert a == pytest.approx(50.0)  # about the common axis only the sum x + z is defined


def test_bad_order_is_rejected() -> None:
    with pytest.raises(ValueError, match="order"):
        euler_to_matrix(np.zeros(3), "XYX")
    with pytest.raises(ValueError, match="order"):
        matrix_to_euler(np.eye(3), "xyz")


def test_rotation_project_of_noisy_matrix(rng: np.random.Generator) -> None:
    clean = Rotation.random(500, random_state=3).as_matrix()
    noisy = clean + rng.normal(0.0, 0.02, clean.shape)
    proj = rotation_project(noisy)
    eye = np.broadcast_to(np.eye(3), proj.shape)
    np.testing.assert_allclose(proj @ np.swapaxes(proj, -1, -2), eye, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(proj), 1.0, atol=1e-12)
    # Closer to the clean rotation than the noisy input was.
    err_proj = np.linalg.norm(proj - clean, axis=(-2, -1))
    err_noisy = np.linalg.norm(noisy - clean, axis=(-2, -1))
    assert np.all(err_proj < err_noisy)
    assert err_proj.max() < 0.1


def test_rotation_project_keeps_rotations_and_fixes_reflections() -> None:
    rot = Rotation.from_euler("XYZ", [10, 20, 30], degrees=True).as_matrix()
    np.testing.assert_allclose(rotation_project(rot), rot, atol=1e-14)
    reflected = rot @ np.diag([1.0, 1.0, -1.0])
    proj = rotation_project(reflected)
    assert np.linalg.det(proj) == pytest.approx(1.0)
    np.testing.assert_allclose(proj @ proj.T, np.eye(3), atol=1e-12)
    assert np.all(np.isfinite(rotation_project(np.zeros((2, 3, 3)))))


def _svd_lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    wm = np.asarray(w)[..., None, None]
    return rotation_project((1.0 - wm) * a + wm * b)


@pytest.mark.parametrize("step", [1e-6, 0.05, 0.5, 1.5, 2.5])
def test_rotation_lerp_is_the_svd_projection_of_the_mix(rng: np.random.Generator, step) -> None:
    """The closed form gives the nearest rotation of (1 − w) a + w b, as the SVD does, for
    neighbours near and far (up to 2.5 rad apart, where the SVD takes over past c < 0.25)."""
    a = Rotation.random(400, random_state=1).as_matrix()
    turn = Rotation.from_rotvec(rng.normal(size=(400, 3)) * step).as_matrix()
    b = a @ turn
    w = np.concatenate([[0.0, 1.0, 0.5], rng.uniform(size=397)])
    got = rotation_lerp(a, b, w)
    np.testing.assert_allclose(got, _svd_lerp(a, b, w), atol=1e-13)
    eye = np.broadcast_to(np.eye(3), got.shape)
    np.testing.assert_allclose(got @ np.swapaxes(got, -1, -2), eye, atol=1e-14)
    np.testing.assert_array_equal(got[0], a[0])  # w = 0: a itself
    np.testing.assert_allclose(got[1], b[1], atol=1e-14)


def test_rotation_lerp_near_half_a_turn_is_the_svd_projection() -> None:
    a = np.broadcast_to(np.eye(3), (3, 3, 3))
    b = Rotation.from_rotvec([[0.0, 0.0, np.pi - 1e-3]] * 3).as_matrix()
    w = np.array([0.3, 0.5, 0.7])  # the closed form, then the SVD twice
    np.testing.assert_allclose(rotation_lerp(a, b, w), _svd_lerp(a, b, w), atol=1e-13)
    # leading axes are kept, and w broadcasts over them
    stack = rotation_lerp(np.stack([b, b]), np.stack([b, b]), 0.25)
    assert stack.shape == (2, 3, 3, 3)
    np.testing.assert_allclose(stack, np.stack([b, b]), atol=1e-14)
    with pytest.raises(ValueError, match="one shape"):
        rotation_lerp(np.eye(3)[None], np.eye(3), 0.5)
