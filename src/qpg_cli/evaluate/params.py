"""The parameters of the scores (``qpg score``): one frozen dataclass holding every default.

Standard library only (with qpg's constants and errors), so that the scores' light paths import
no numpy or torch. The defaults themselves are in :mod:`qpg_cli.constants`, which the command
line reads; the values and where they come from: docs/metrics.md §8.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..constants import BONES, SCORE_DEFAULTS
from ..errors import InputError, check_seed


@dataclass(frozen=True)
class ScoreParams:
    """Every parameter of the scores (defaults: docs/metrics.md §8), written into the results.

    Attributes
    ----------
    fps : float
        Frame rate every motion is resampled to before any metric (BEAT / QPGesture: 60).
    bones : {"reference", "own"}
        Skeleton of the forward kinematics. ``"reference"`` (default): a prediction's rotations
        are put on the bone lengths of its reference take, so that the positions compare motion,
        not anatomy (qpg writes every take on the database's one template skeleton, whose bones
        are another speaker's). ``"own"``: each file's own skeleton.
    clip_length, clip_stride : int
        FGD windows ``range(0, T − L, stride)`` in frames (GENEA: L = 60 at 60 fps, stride L/2).
    min_std : float
        Floor of the per-dimension standard deviation (cm) of the FGD z-score. Joints fixed
        relative to the hips (Spine) have none; QPGesture floors its own data at 0.01.
    bin_width, max_speed : float
        Speed histogram bins in cm/s (GENEA 2022: width 1, edges 0…49).
    clip_overflow, per_joint : bool
        Fold speeds above ``max_speed`` into the last bin; per-joint-mean Hellinger.
    sigma, min_speed, trim : float
        BeatAlign tolerance (s), minimum normalised speed of a motion beat, seconds ignored at
        both ends.
    order : int or None
        Half-width of the speed-minimum test in frames (default ``round(7·fps/30)``).
    shifts, min_shift : int, float
        BeatAlign null: number of random circular time shifts per take, and their minimum (s).
    seed : int
        Seed of the null's shifts (take k uses ``seed + k``, the same for every system) and of
        the extractor's training.
    fgd_epochs, fgd_batch, fgd_lr, fgd_latent : int, int, float, int
        Training of the FGD autoencoder (GENEA 2022: 50 epochs, batch 64, lr 5e-4, 32-d).
    fgd_train_stride : int or None
        Window stride of the extractor's training clips (default ``clip_stride``).
    """

    fps: float = SCORE_DEFAULTS["fps"]
    bones: str = SCORE_DEFAULTS["bones"]
    clip_length: int = SCORE_DEFAULTS["clip_length"]
    clip_stride: int = SCORE_DEFAULTS["clip_stride"]
    min_std: float = SCORE_DEFAULTS["min_std"]
    bin_width: float = SCORE_DEFAULTS["bin_width"]
    max_speed: float = SCORE_DEFAULTS["max_speed"]
    clip_overflow: bool = SCORE_DEFAULTS["clip_overflow"]
    per_joint: bool = SCORE_DEFAULTS["per_joint"]
    sigma: float = SCORE_DEFAULTS["sigma"]
    order: int | None = SCORE_DEFAULTS["order"]
    min_speed: float = SCORE_DEFAULTS["min_speed"]
    trim: float = SCORE_DEFAULTS["trim"]
    shifts: int = SCORE_DEFAULTS["shifts"]
    min_shift: float = SCORE_DEFAULTS["min_shift"]
    seed: int = SCORE_DEFAULTS["seed"]
    fgd_epochs: int = SCORE_DEFAULTS["fgd_epochs"]
    fgd_batch: int = SCORE_DEFAULTS["fgd_batch"]
    fgd_lr: float = SCORE_DEFAULTS["fgd_lr"]
    fgd_latent: int = SCORE_DEFAULTS["fgd_latent"]
    fgd_train_stride: int | None = SCORE_DEFAULTS["fgd_train_stride"]

    def __post_init__(self) -> None:
        if self.bones not in BONES:
            raise InputError(f"unknown bones {self.bones!r}", hint=f"use {' or '.join(BONES)}")
        check_seed(self.seed)
        checks = {
            "fps": 1 <= self.fps <= 1000,  # every take is resampled to it: 1e9 would exhaust memory
            "clip_length": self.clip_length >= 12,
            "clip_stride": self.clip_stride >= 1,
            "min_std": self.min_std > 0,
            "bin_width": self.bin_width > 0,
            "max_speed": self.max_speed > 0,
            "sigma": self.sigma > 0,
            "trim": self.trim >= 0,
            "shifts": self.shifts >= 2,
            "min_shift": self.min_shift > 0,
            "fgd_epochs": self.fgd_epochs >= 1,
            "fgd_batch": self.fgd_batch >= 2,
            "fgd_lr": self.fgd_lr > 0,
            "fgd_latent": self.fgd_latent >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if self.order is not None and self.order < 1:
            bad.append("order")
        if self.fgd_train_stride is not None and self.fgd_train_stride < 1:
            bad.append("fgd_train_stride")
        if bad:
            values = ", ".join(f"{k} = {getattr(self, k)}" for k in bad)
            raise InputError(
                f"invalid score parameter(s): {values}",
                hint="fps 1 to 1000, clip length ≥ 12 frames, at least 2 shifts, positive sizes",
            )
