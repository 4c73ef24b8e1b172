"""The random numbers of a demo take: its seeded streams, and smoothed unit-variance noise.

Each take draws from ``SeedSequence([seed, speaker id, take, stream])``, one stream per part
(plan, audio, motion, hands), so one take can be regenerated alone and gives the same bytes.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d

from .speakers import DemoSpeaker

PLAN_STREAM, AUDIO_STREAM, MOTION_STREAM, HAND_STREAM = 0, 1, 2, 3  # random streams of one take


def take_rng(speaker: DemoSpeaker, take: int, seed: int, stream: int) -> np.random.Generator:
    """The generator of one stream of one take."""
    return np.random.default_rng(np.random.SeedSequence([seed, speaker.id, take, stream]))


def smooth_white(white: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian-smoothed white noise along axis 0, scaled back to unit variance.

    The scale is the analytic one, 1 / std of a unit-variance white noise after a Gaussian of
    ``sigma`` samples, so a short take sways as much as a long one.
    """
    smooth = gaussian_filter1d(white, sigma, axis=0, mode="reflect")
    return smooth * math.sqrt(2.0 * math.sqrt(math.pi) * sigma)


def smooth_noise(
    rng: np.random.Generator, n: int, *, seconds: float, fps: int, channels: int = 1
) -> np.ndarray:
    """Unit-variance noise smoothed by a Gaussian of ``seconds``, shape (n, channels).

    Smoothed on a coarse grid (10 points per ``seconds``) and interpolated by a cubic spline,
    which is much cheaper than a long Gaussian kernel at the frame rate.
    """
    step = seconds / 10.0
    m = int(n / (fps * step)) + 42
    white = rng.standard_normal((m, channels))
    coarse = smooth_white(white, 10.0)[20:-20]
    return CubicSpline(np.arange(coarse.shape[0]) * step, coarse, axis=0)(np.arange(n) / fps)
