"""Objective metrics: FGD, Hellinger, beat alignment, diversity, jerk/acceleration."""

from __future__ import annotations

import librosa
import numpy as np
import pytest
import scipy.linalg

from qpg_cli.errors import InputError
from qpg_cli.metrics import (
    audio_onsets,
    beat_align,
    beat_align_null,
    beat_align_z,
    boundary_jerk,
    channel_moments,
    clip_windows,
    frechet_distance,
    hellinger_distance,
    jerk_and_acceleration,
    jerk_magnitude,
    joint_mean_speed,
    l1_diversity,
    moving_channels,
    pose_stats,
    rotation_speed,
    rotation_speed_histogram,
    speed_histogram,
)
from qpg_cli.rotations import euler_to_matrix


def _fd_sqrtm(a, b):
    """The pytorch-fid formula with a direct matrix square root (reference, tests only)."""
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    covmean = scipy.linalg.sqrtm(s1 @ s2).real
    d = a.mean(axis=0) - b.mean(axis=0)
    return float(d @ d + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(covmean))


def _correlated(rng, n, d, mix, *, scale=1.0, shift=0.0):
    return (rng.standard_normal((n, d)) @ mix) * scale + shift


# ------------------------------------------------------------------------------------------ FGD


@pytest.mark.parametrize(("n", "d"), [(400, 16), (40, 64)])  # full rank, and rank-deficient N < D
def test_frechet_identical_sets_give_zero(rng, n, d):
    a = rng.standard_normal((n, d)) * 3.0 + 5.0
    assert abs(frechet_distance(a, a)) < 1e-8
    # The row order does not matter either.
    assert abs(frechet_distance(a, a[::-1])) < 1e-8


@pytest.mark.parametrize(("n", "m", "d"), [(500, 400, 24), (300, 350, 40), (30, 50, 40)])
def test_frechet_matches_direct_matrix_square_root(rng, n, m, d):
    mix = np.eye(d) + rng.standard_normal((d, d)) / np.sqrt(d)
    a = _correlated(rng, n, d, mix)
    b = _correlated(rng, m, d, mix, scale=1.2, shift=0.4)
    ours, ref = frechet_distance(a, b), _fd_sqrtm(a, b)
    assert ours > 1.0
    assert abs(ours - ref) <= 1e-6 * abs(ref)


def test_frechet_closed_form_for_shifted_and_scaled_sets(rng):
    # b = 2a + c: μb − μa = μa + c and Σb = 4Σa, so FD = ‖μa + c‖² + tr Σa (1 + 4 − 2·2).
    a = rng.standard_normal((200, 6)) * np.arange(1, 7)
    c = np.array([1.0, -2.0, 0.5, 0.0, 3.0, 1.0])
    shift = a.mean(axis=0) + c
    expected = float(shift @ shift) + np.trace(np.cov(a, rowvar=False))
    assert frechet_distance(a, 2.0 * a + c) == pytest.approx(expected, rel=1e-10)


def test_frechet_bias_shrinks_with_sample_size():
    # Two samples of one Gaussian: the estimate is biased by about D²/(2N) and must shrink.
    d = 8
    means = []
    for n in (100, 2000):
        vals = []
        for seed in range(3):
            r = np.random.default_rng(seed)
            vals.append(frechet_distance(r.standard_normal((n, d)), r.standard_normal((n, d))))
        means.append(np.mean(vals))
    assert means[0] > 0 and means[1] > 0
    assert means[1] < means[0] / 8
    assert means[1] == pytest.approx(d * d / (2 * 2000), rel=0.6)


def test_frechet_needs_two_clips(rng):
    with pytest.raises(InputError, match="at least 2"):
        frechet_distance(rng.standard_normal((1, 4)), rng.standard_normal((5, 4)))
    with pytest.raises(InputError, match="non-finite"):
        frechet_distance(np.full((3, 2), np.nan), rng.standard_normal((5, 2)))


def test_clip_windows_use_genea_starts_and_layout(rng):
    x = rng.standard_normal((120, 5, 3))
    w = clip_windows([x], length=60, stride=30)
    # range(0, 120 − 60, 30) = [0, 30]: the window ending exactly at frame 120 is not used.
    assert w.shape == (2, 60 * 15)
    np.testing.assert_array_equal(w[1].reshape(60, 15), x[30:90].reshape(60, 15))
    # Sequences are pooled in order; one of exactly L frames gives no clip.
    pooled = clip_windows([x, x[:61], x[:60]], length=60, stride=30)
    assert pooled.shape == (3, 900)
    np.testing.assert_array_equal(pooled[2], x[:60].reshape(-1))
    assert clip_windows(x[:60], length=60, stride=30).shape == (0, 900)


def test_clip_windows_zscore_with_pose_stats(rng):
    seqs = [rng.standard_normal((90, 4, 3)) * 7 + 3, rng.standard_normal((70, 4, 3)) * 7 + 3]
    for s in seqs:
        s[:, 0, 1] = 2.5  # a constant dimension must not divide by zero
    mean, std = pose_stats(seqs)
    assert mean.shape == std.shape == (12,)
    assert std[1] == 1e-8
    w = clip_windows(seqs, length=20, stride=10, mean=mean, std=std)
    raw = clip_windows(seqs, length=20, stride=10)
    np.testing.assert_allclose(w.reshape(-1, 20, 12), (raw.reshape(-1, 20, 12) - mean) / std)
    assert np.isfinite(w).all()


# ------------------------------------------------------------------------------------ Hellinger


def _constant_speed_motion(speed_cm_s, *, fps, frames=50, joints=3):
    t = np.arange(frames)[:, None] / fps
    x = np.zeros((frames, joints, 3))
    x[:, :, 0] = speed_cm_s * t
    return x


def test_hellinger_identical_and_disjoint_histograms(rng):
    x = np.cumsum(rng.standard_normal((300, 5, 3)) * 0.3, axis=0)
    p, _ = speed_histogram(x, fps=60)
    assert p.shape == (49,) and p.sum() == pytest.approx(1.0)
    assert hellinger_distance(p, p) == 0.0
    slow, _ = speed_histogram(_constant_speed_motion(5.5, fps=60), fps=60)
    fast, _ = speed_histogram(_constant_speed_motion(30.5, fps=60), fps=60)
    assert np.argmax(slow) == 5 and np.argmax(fast) == 30
    assert hellinger_distance(slow, fast) == pytest.approx(1.0)
    # Partial overlap lies strictly in between.
    assert 0.0 < hellinger_distance(p, slow) < 1.0


def test_speed_histogram_uses_fps_and_reports_overflow():
    x = _constant_speed_motion(0.5, fps=1)  # 0.5 cm per frame
    h30, o30 = speed_histogram(x, fps=30)  # 15 cm/s
    h60, o60 = speed_histogram(x, fps=60)  # 30 cm/s
    assert np.argmax(h30) == 15 and np.argmax(h60) == 30
    assert o30 == o60 == 0.0
    h, over = speed_histogram(x, fps=120)  # 60 cm/s: above the 49 cm/s top edge
    assert over == 1.0 and h.sum() == 0.0
    with pytest.raises(InputError, match="empty"):
        hellinger_distance(h, h30)
    folded, over = speed_histogram(x, fps=120, clip_overflow=True)
    assert over == 1.0 and folded[-1] == 1.0
    fine, _ = speed_histogram(x, fps=30, bin_width=0.05, max_speed=49.0)
    assert fine.shape == (980,)


def test_speed_histogram_pools_sequences_and_per_joint_variant():
    a = _constant_speed_motion(10.5, fps=60, joints=2)
    b = _constant_speed_motion(20.5, fps=60, joints=2)
    pooled, _ = speed_histogram([a, b], fps=60)
    assert pooled[10] == pytest.approx(0.5) and pooled[20] == pytest.approx(0.5)
    # No speed is taken across the boundary between two sequences.
    assert np.count_nonzero(pooled) == 2
    # Per joint: a frozen second joint is caught by the per-joint mean, diluted when pooled.
    gt = _constant_speed_motion(10.5, fps=60, joints=2)
    gen = gt.copy()
    gen[:, 1] = 0.0
    hg, _ = speed_histogram(gt, fps=60, per_joint=True)
    hs, _ = speed_histogram(gen, fps=60, per_joint=True)
    assert hg.shape == (2, 49)
    assert hellinger_distance(hg, hs) == pytest.approx(0.5)  # (0 + 1) / 2
    pg, _ = speed_histogram(gt, fps=60)
    ps, _ = speed_histogram(gen, fps=60)
    assert hellinger_distance(pg, ps) == pytest.approx(np.sqrt(1 - np.sqrt(0.5)))


# ---------------------------------------------------------------------------- beat alignment


def _periodic_beats_motion(*, fps, seconds, period, phase, joints=4):
    """Speed 1 + 0.5·cos(2π(t − phase)/period) along a line: minima at phase + P/2 + kP."""
    t = np.arange(int(round(seconds * fps)))[:, None] / fps
    w = 2 * np.pi / period
    arc = t + 0.5 / w * np.sin(w * (t - phase))  # its derivative is the speed above
    x = np.zeros((t.shape[0], joints, 3))
    for j in range(joints):
        direction = np.array([1.0, 0.5 * j, -0.2 * j])
        x[:, j] = arc * (3.0 + j) * direction / np.linalg.norm(direction)
    return x


def _locked_motion(onsets, *, fps, seconds, joints=3):
    """Speed 1 − 0.6·cos over each onset-to-onset interval: minima exactly at the onsets."""
    knots = np.concatenate([[0.0], onsets, [seconds + 1.0]])
    t = np.arange(int(round(seconds * fps))) / fps
    k = np.searchsorted(knots, t, side="right") - 1
    start, width = knots[k], knots[k + 1] - knots[k]
    # Arc length, the integral of the speed: the cosine integrates to 0 over a whole interval,
    # so each interval starts at the sum of the earlier widths.
    base = np.concatenate([[0.0], np.cumsum(np.diff(knots))])[k]
    arc = base + (t - start) - 0.6 * width / (2 * np.pi) * np.sin(2 * np.pi * (t - start) / width)
    x = np.zeros((t.size, joints, 3))
    for j in range(joints):
        x[:, j, j % 3] = arc * (2.0 + j)
    return x


@pytest.mark.parametrize("fps", [30, 60])
def test_beat_align_is_one_when_minima_sit_on_onsets(fps):
    period, phase = 1.0, 0.1  # minima at 0.6, 1.6, …: on a frame at both rates
    x = _periodic_beats_motion(fps=fps, seconds=12, period=period, phase=phase)
    onsets = phase + period / 2 + np.arange(12) * period
    assert beat_align(onsets, x, fps=fps) == pytest.approx(1.0, abs=1e-12)
    # Beats half a period away from every minimum score exp(−0.5²/(2·0.3²)).
    off = beat_align(onsets + 0.5, x, fps=fps)
    assert off == pytest.approx(np.exp(-(0.5**2) / (2 * 0.3**2)), rel=1e-9)


def test_beat_align_empty_beat_sets():
    fps = 30
    still = np.zeros((300, 3, 3))
    onsets = np.array([3.0, 4.0, 5.0])
    assert beat_align(onsets, still, fps=fps) == 0.0  # no motion beats: nothing aligns
    x = _periodic_beats_motion(fps=fps, seconds=10, period=1.0, phase=0.0)
    # Onsets only in the trimmed 2 s at either end: undefined.
    assert np.isnan(beat_align(np.array([0.5, 1.5, 9.5]), x, fps=fps))
    assert np.isnan(beat_align(np.array([]), x, fps=fps))
    # Minima with normalised speed below min_speed (rest) are not beats.
    assert beat_align(np.arange(3, 8) + 0.5, x, fps=fps, min_speed=0.6) == 0.0


def test_beat_align_uses_dataset_mean_speed_for_threshold():
    fps = 30
    x = _periodic_beats_motion(fps=fps, seconds=10, period=1.0, phase=0.0, joints=2)
    onsets = np.arange(3, 8) + 0.5
    own = joint_mean_speed(x, fps=fps)
    assert own.shape == (2,)
    assert beat_align(onsets, x, fps=fps, mean_speed=own) == beat_align(onsets, x, fps=fps)
    # Against a dataset that moves 10× faster, these minima count as rest and are dropped.
    assert beat_align(onsets, x, fps=fps, mean_speed=own * 10) == 0.0


def test_beat_align_null_gives_positive_z_for_locked_beats(rng):
    fps, seconds = 30, 40
    onsets = np.cumsum(rng.uniform(0.6, 1.4, size=60))
    onsets = np.round(onsets[onsets < seconds - 0.5] * fps) / fps  # on frames
    x = _locked_motion(onsets, fps=fps, seconds=seconds)
    raw = beat_align(onsets, x, fps=fps)
    assert raw > 0.99
    mean, std, values = beat_align_null(onsets, x, fps=fps, shifts=12, seed=3)
    assert values.shape == (12,)
    assert mean < 0.9 and std > 0
    assert beat_align_z(raw, mean, std) > 3.0
    # Motion unrelated to the audio scores high raw (many minima) but sits at its baseline.
    walk = np.cumsum(rng.standard_normal(x.shape), axis=0)
    walk_raw = beat_align(onsets, walk, fps=fps)
    walk_mean, walk_std, _ = beat_align_null(onsets, walk, fps=fps, shifts=12, seed=3)
    assert walk_raw > 0.5
    assert abs(beat_align_z(walk_raw, walk_mean, walk_std)) < 2.5
    # Deterministic for a seed, different for another.
    again = beat_align_null(onsets, x, fps=fps, shifts=12, seed=3)[2]
    np.testing.assert_array_equal(values, again)
    assert not np.array_equal(values, beat_align_null(onsets, x, fps=fps, shifts=12, seed=4)[2])
    assert np.isnan(beat_align_z(raw, mean, 0.0))
    with pytest.raises(InputError, match="too short"):
        beat_align_null(onsets, x[:150], fps=fps)  # 5 s < 2 × 3 s


@pytest.mark.parametrize("sr", [16000, 22050])
def test_audio_onsets_finds_clicks_in_seconds(sr):
    clicks = np.array([0.5, 1.3, 2.0, 2.9, 3.55, 4.2])
    y = librosa.clicks(times=clicks, sr=sr, length=5 * sr, click_duration=0.02)
    found = audio_onsets(y, sr=sr)
    assert found.ndim == 1 and np.all(np.diff(found) > 0)
    # Every click is found within one 32 ms hop, and nothing is found away from the clicks.
    assert np.abs(found[:, None] - clicks[None, :]).min(axis=0).max() < 0.05
    assert np.abs(found[:, None] - clicks[None, :]).min(axis=1).max() < 0.08
    assert audio_onsets(np.zeros(sr), sr=sr).size == 0


# ---------------------------------------------------------------------- diversity and jerk


def test_l1_diversity(rng):
    still = np.ones((40, 5, 3)) * 4.0
    assert l1_diversity([still]) == 0.0
    # One coordinate alternating ±a around its mean: |x − mean| = a on every frame.
    x = np.zeros((40, 5, 3))
    x[:, 2, 1] = np.where(np.arange(40) % 2 == 0, 3.0, -3.0)
    assert l1_diversity(x) == pytest.approx(3.0)
    # Sums and frame counts pool over sequences.
    assert l1_diversity([x, still, still]) == pytest.approx(1.0)
    assert l1_diversity(rng.standard_normal((50, 5, 3)) * 10) > l1_diversity(x)


def test_jerk_and_acceleration_of_polynomials():
    fps = 20.0
    t = np.arange(30) / fps
    u = np.array([3.0, 4.0, 0.0])  # |u| = 5
    quad = (1.5 * t**2)[:, None, None] * u[None, None, :] * np.ones((1, 2, 1))
    aj, aa = jerk_and_acceleration(quad, fps=fps)
    assert aa == pytest.approx(2 * 1.5 * 5)  # p'' = 2c
    assert aj == pytest.approx(0.0, abs=1e-6)
    cube = (0.5 * t**3)[:, None, None] * u[None, None, :]
    aj, aa = jerk_and_acceleration(cube, fps=fps)
    assert aj == pytest.approx(6 * 0.5 * 5)  # p''' = 6a
    # Δ²p[k]·fps² = 6a (t_k + h), and t_k = k·h averages h (T−3)/2 over k = 0..T−3.
    h = 1 / fps
    assert aa == pytest.approx(6 * 0.5 * 5 * (h * (30 - 3) / 2 + h))
    with pytest.raises(InputError, match="at least 4"):
        jerk_and_acceleration(cube[:3], fps=fps)


# ------------------------------------------------------------------------------ real motion


def test_speed_histogram_suits_real_speech_motion(samples):
    from qpg_cli.bvh import read_bvh
    from qpg_cli.features import joint_positions, motion_fps

    motion = read_bvh(samples / "other" / "zeggs_067_Speech_2_x_1_0_30fps.bvh")
    fps = motion_fps(motion)
    x = joint_positions(motion)  # (T, 15, 3) hip-centric, cm
    first, second = x[:1000], x[1000:2000]
    h1, over1 = speed_histogram(first, fps=fps)
    h2, _ = speed_histogram(second, fps=fps)
    # The 0–49 cm/s bins fit conversational upper-body motion: little overflow, wide spread.
    assert over1 < 0.15
    assert np.count_nonzero(h1) > 30
    # Two halves of one take are close; a frozen pose is far.
    frozen = np.repeat(first[:1], 1000, axis=0)
    frozen += np.random.default_rng(0).normal(0, 0.01, frozen.shape)  # 0.01 cm sensor noise
    hf, _ = speed_histogram(frozen, fps=fps)
    assert hellinger_distance(h1, h2) < 0.25 < hellinger_distance(h1, hf)
    assert 0 < jerk_and_acceleration(first, fps=fps)[1] < 1000  # cm/s²


# ------------------------------------------------------------------------------ whole skeleton


def test_rotation_speed_of_a_steady_turn_is_its_rate():
    t = np.arange(30) / 60.0
    angles = np.zeros((30, 2, 3))
    angles[:, 0, 0] = 90.0 * t  # 90 deg/s about X
    angles[:, 1, 2] = 20.0 + 0.0 * t  # still
    speed = rotation_speed(euler_to_matrix(angles, "XYZ"), fps=60)
    assert speed.shape == (29, 2)
    np.testing.assert_allclose(speed[:, 0], 90.0, rtol=1e-9)
    np.testing.assert_allclose(speed[:, 1], 0.0, atol=1e-6)


def test_rotation_speed_histogram_folds_fast_speeds_into_the_last_bin():
    hist = rotation_speed_histogram([np.array([[1.0], [3.0]]), np.array([[500.0], [3.5]])])
    assert hist.shape == (150,) and hist.sum() == pytest.approx(1.0)
    assert hist[0] == hist[-1] == 0.25 and hist[1] == 0.5


def test_moving_channels_pool_takes_like_one_concatenation(rng):
    takes = [rng.normal(size=(n, 4)) * [0.0, 0.005, 0.02, 5.0] + 100.0 for n in (7, 40, 1)]
    takes[0][:, 0] += 1.0  # a channel still inside every take but set differently per take
    pooled = [channel_moments(t) for t in takes]
    whole = np.concatenate(takes)
    np.testing.assert_array_equal(moving_channels(pooled), whole.std(axis=0) > 0.01)
    assert moving_channels(pooled).tolist() == [True, False, True, True]


def test_boundary_jerk_takes_the_samples_around_each_switch():
    x = np.zeros((40, 1, 3))
    x[20:, 0, 0] = 1.0  # a pop at frame 20: jerk only in the samples that span it
    jerk = jerk_magnitude(x, fps=10)
    assert set(np.flatnonzero(jerk[:, 0])) == {17, 18, 19}
    near = boundary_jerk(x, [20.0], fps=10, radius=2)
    assert len(near) == 4 and near.max() == jerk.max()  # samples 17..20 (centres 18.5..21.5)
    assert boundary_jerk(x, [5.0, 33.0], fps=10).max() == 0.0
    assert boundary_jerk(x, [], fps=10).size == 0
