"""The defaults of the scores' parameters (``qpg score``), as plain values.

Standard library only, and no dataclass: the command line builds ``qpg score``'s options from
these when it starts, and creating the 21-field :class:`~qpg_cli.evaluate.params.ScoreParams`
there cost ``qpg --help`` a few milliseconds. The values and where they come from:
docs/metrics.md §8.
"""

from __future__ import annotations

from ..constants import FEATURE_FPS

#: Bone lengths of the scores' forward kinematics (``qpg score --bones``), the default first.
BONES: tuple[str, ...] = ("reference", "own")

#: Every parameter's default, by field name of :class:`~qpg_cli.evaluate.params.ScoreParams`.
SCORE_DEFAULTS: dict[str, float | int | str | bool | None] = {
    "fps": float(FEATURE_FPS),
    "bones": BONES[0],
    "clip_length": 60,
    "clip_stride": 30,
    "min_std": 0.01,
    "bin_width": 1.0,
    "max_speed": 49.0,
    "clip_overflow": False,
    "per_joint": False,
    "sigma": 0.3,
    "order": None,
    "min_speed": 0.1,
    "trim": 2.0,
    "shifts": 20,
    "min_shift": 3.0,
    "seed": 0,
    "fgd_epochs": 50,
    "fgd_batch": 64,
    "fgd_lr": 5e-4,
    "fgd_latent": 32,
    "fgd_train_stride": None,
}
