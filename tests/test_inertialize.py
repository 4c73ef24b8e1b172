"""The math of playback: quaternions, decaying transition offsets, continuous Euler angles and
eased clip edges (``qpg_cli.inertialize``), on synthetic rotations."""

from __future__ import annotations

import numpy as np
import pytest

from qpg_cli.inertialize import (
    continuous_euler,
    decay_offset,
    ease_times,
    euler_alternate,
    inertialize_clips,
    quat_exp,
    quat_from_matrix,
    quat_inv,
    quat_log,
    quat_mul,
    quat_to_matrix,
    sample_rotations,
)
from qpg_cli.rotations import EULER_ORDERS, euler_to_matrix, matrix_to_euler, rotation_angle


@pytest.mark.parametrize("order", EULER_ORDERS)
def test_quaternions_and_the_other_euler_triple_are_the_same_rotations(rng, order):
    angles = rng.uniform(-180, 180, (500, 3))
    matrices = euler_to_matrix(angles, order)
    q = quat_from_matrix(matrices)
    assert np.allclose(quat_to_matrix(q), matrices, atol=1e-12)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0) and (q[:, 0] >= 0).all()
    assert np.allclose(euler_to_matrix(euler_alternate(angles), order), matrices, atol=1e-12)
    # products and inverses agree with the matrices'
    p = quat_from_matrix(euler_to_matrix(angles[::-1], order))
    assert np.allclose(quat_to_matrix(quat_mul(q, p)), matrices @ quat_to_matrix(p), atol=1e-12)
    assert np.allclose(quat_to_matrix(quat_mul(q, quat_inv(q))), np.eye(3), atol=1e-12)


def test_log_and_exp_are_inverse_down_to_tiny_angles(rng):
    for scale in (1.0, 1e-4, 1e-12):
        v = rng.normal(size=(200, 3))
        v *= scale * rng.uniform(0, np.pi, (200, 1)) / np.linalg.norm(v, axis=-1, keepdims=True)
        assert np.allclose(quat_log(quat_exp(v)), v, rtol=1e-9, atol=1e-18)
    assert np.allclose(quat_log(quat_exp(np.zeros(3))), 0.0)


def _derivatives(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One-sided first and second derivatives at the first sample (5-point stencils)."""
    d1 = (-25 * x[0] + 48 * x[1] - 36 * x[2] + 16 * x[3] - 3 * x[4]) / (12 * dt)
    d2 = (35 * x[0] - 104 * x[1] + 114 * x[2] - 56 * x[3] + 11 * x[4]) / (12 * dt * dt)
    return d1, d2


@pytest.mark.parametrize("acceleration", [None, np.array([30.0, -12.0, 4.0])])
def test_an_offset_starts_with_its_pose_velocity_and_acceleration_and_vanishes(acceleration):
    x0, v0 = np.array([0.3, -0.2, 0.1]), np.array([-2.0, 1.5, 0.5])
    dt = 1e-4
    x = decay_offset(
        offset=x0,
        offset_velocity=v0,
        offset_acceleration=acceleration,
        times=np.arange(5) * dt,
        halflife=0.15,
    )
    d1, d2 = _derivatives(x, dt)
    assert np.allclose(x[0], x0) and np.allclose(d1, v0, atol=1e-5)
    if acceleration is not None:
        assert np.allclose(d2, acceleration, rtol=1e-3, atol=1e-3)
    late = decay_offset(
        offset=x0,
        offset_velocity=v0,
        offset_acceleration=acceleration,
        times=np.array([3.0]),
        halflife=0.15,
    )
    assert np.abs(late).max() < 1e-4 * np.abs(x0).max()


def _clips(rng: np.random.Generator) -> tuple[np.ndarray, list[int], np.ndarray]:
    """Three smooth clips of 2 joints, 40 frames each, that do not fit together."""
    t = np.arange(43) / 60.0
    clips = []
    for _ in range(3):
        phase, amp = rng.uniform(0, 6, (2, 3)), rng.uniform(0.2, 0.8, (2, 3))
        clips.append(quat_exp(amp * np.sin(4 * t[:, None, None] + phase)))
    # the clips are played 40 frames each; their frames 40-42 are each one's next frames
    rotations = np.concatenate([c[:40] for c in clips])
    following = np.stack([c[1:3] for c in clips[1:]])
    return rotations, [40, 80], following


@pytest.mark.parametrize("acceleration", [True, False])
def test_clips_join_without_a_pop_and_the_first_clip_is_untouched(rng, acceleration):
    rotations, starts, following = _clips(rng)
    out = inertialize_clips(
        rotations=rotations,
        starts=starts,
        following=following,
        dt=1 / 60,
        halflife=0.15,
        match_acceleration=acceleration,
    )
    assert np.array_equal(out[:40], rotations[:40])
    step = rotation_angle(quat_to_matrix(out[1:]), quat_to_matrix(out[:-1]))
    raw = rotation_angle(quat_to_matrix(rotations[1:]), quat_to_matrix(rotations[:-1]))
    inside = np.delete(raw, [s - 1 for s in starts], axis=0).max()
    assert raw[[s - 1 for s in starts]].max() > 5 * inside  # the raw joins pop
    assert step.max() < 1.2 * inside  # the inertialized ones do not
    # the velocity is continuous: it changes no more at a join than while the offset decays
    velocity = quat_log(quat_mul(out[1:], quat_inv(out[:-1])))
    accel = np.linalg.norm(np.diff(velocity, axis=0), axis=-1).max(axis=1)
    raw_velocity = quat_log(quat_mul(rotations[1:], quat_inv(rotations[:-1])))
    raw_accel = np.linalg.norm(np.diff(raw_velocity, axis=0), axis=-1).max(axis=1)
    for s in starts:
        assert accel[s - 2 : s].max() < 0.1 * raw_accel[s - 2 : s].max()
        assert accel[s - 2 : s].max() <= 1.5 * accel[s : s + 20].max()
    # the offset fades: 0.65 s after the switch under a fifth of what it was at the switch
    at_switch = rotation_angle(quat_to_matrix(out[40]), quat_to_matrix(rotations[40]))
    later = rotation_angle(quat_to_matrix(out[79]), quat_to_matrix(rotations[79]))
    assert np.all(later < 0.2 * at_switch)


def test_euler_angles_are_made_continuous_without_changing_the_rotations():
    t = np.linspace(0, 20, 2000)
    angles = np.stack([170 * np.sin(t) + 40, 95 * np.sin(0.7 * t), 200 * np.cos(0.3 * t)], -1)
    matrices = euler_to_matrix(angles, "XYZ")
    canonical = matrix_to_euler(matrices, "XYZ")
    assert np.abs(np.diff(canonical, axis=0)).max() > 300  # jumps of ±360° and family flips
    smooth = continuous_euler(canonical)
    assert np.abs(np.diff(smooth, axis=0)).max() == pytest.approx(
        np.abs(np.diff(angles, axis=0)).max(), abs=1e-9
    )
    assert np.allclose(euler_to_matrix(smooth, "XYZ"), matrices, atol=1e-12)
    # anchored to the frame before: the input's own triples back
    assert np.allclose(continuous_euler(canonical, start=angles[0]), angles, atol=1e-9)


def test_ease_times_start_and_end_at_rest_and_leave_the_inside_alone():
    times = ease_times(200, window=24)
    speed = np.diff(times)
    assert times[0] > 0 and times[-1] < 199 and np.all(speed > 0)
    assert speed[0] < 0.05 and speed[-1] < 0.05
    assert np.array_equal(times[24:175], np.arange(24, 175))
    assert np.abs(np.diff(speed)).max() < 0.09  # no kink where a window meets the inside
    assert np.array_equal(ease_times(1, window=24), [0.0])
    short = ease_times(10, window=24)
    assert np.all(np.diff(short) > 0) and short[0] >= 0 and short[-1] <= 9


def test_sampled_rotations_interpolate_and_hit_whole_frames_exactly(rng):
    q = quat_exp(rng.normal(scale=0.5, size=(10, 3, 3)))
    assert np.array_equal(sample_rotations(q, np.arange(10.0)), q)
    half = sample_rotations(q, np.array([3.5]))[0]
    a, b = quat_to_matrix(q[3]), quat_to_matrix(q[4])
    m = quat_to_matrix(half)
    assert np.allclose(rotation_angle(a, m), rotation_angle(m, b), atol=1e-9)
