"""The rates and sizes that several modules share, and the names of every choice the CLI offers.

Standard library only, so that the CLI can build its options (``click.Choice`` and defaults)
from here without importing numpy or torch, and a new choice is added in one place. The
modules that implement a choice (``build``, ``search``, ``evaluate``, ``corpus``) take its names
from here too. The values are documented in docs/method.md.
"""

from __future__ import annotations

# Rates and sizes --------------------------------------------------------------------------------

#: The sample rate every feature of qpg is computed at (BEAT's native rate), in Hz.
SAMPLE_RATE = 16000
#: Samples per audio token: 10 ms, so 100 tokens per second.
HOP_LENGTH = 160
#: Audio tokens per second.
TOKEN_RATE = SAMPLE_RATE // HOP_LENGTH
#: Frame rate of the motion features (frames per second).
FEATURE_FPS = 60
#: Motion frames per gesture code (the VQ-VAE's 3 stride-2 stages).
FRAMES_PER_CODE = 8
#: Output frame rates ``qpg match --fps`` takes (a 1e9 fps would exhaust memory).
FPS_RANGE = (1.0, 1000.0)


def frame_count(duration: float, fps: float = FEATURE_FPS) -> int:
    """Frames of ``duration`` seconds at ``fps``: any length in gives ``round(duration · fps)``
    frames out, and at least one."""
    return max(1, int(round(duration * fps)))


#: Seconds of motion one code covers (2/15 s).
CODE_SECONDS = FRAMES_PER_CODE / FEATURE_FPS
#: Audio tokens per gesture code are 40/3 (8 frames at 60 fps, 100 tokens per second): code q
#: starts at token (q * TOKENS_PER_CODE_NUM) // TOKENS_PER_CODE_DEN.
TOKENS_PER_CODE_NUM = 40
TOKENS_PER_CODE_DEN = 3
#: Gesture codes one search step emits (0.533 s).
CODES_PER_STEP = 4
#: The 15 upper-body joints of the gesture features, in feature order (qpg_cli.features).
UPPER_BODY_JOINTS: tuple[str, ...] = (
    "Spine",
    "Spine1",
    "Spine2",
    "Spine3",
    "Neck",
    "Neck1",
    "Head",
    "RightShoulder",
    "RightArm",
    "RightForeArm",
    "RightHand",
    "LeftShoulder",
    "LeftArm",
    "LeftForeArm",
    "LeftHand",
)
#: Values per feature frame: 15 joints × 9 matrix entries.
FEATURE_DIM = 9 * len(UPPER_BODY_JOINTS)
#: Size of a text-context embedding (the sentence model's hidden size, qpg_cli.text).
EMBEDDING_DIM = 384

# Choices ----------------------------------------------------------------------------------------

#: Corpus layouts: BEAT v0.2's (BVH per take) and BEAT2's (SMPL-X npz); ``qpg demo-corpus
#: --layout`` writes either, ``qpg build-db`` recognises a BEAT2 root by its folders.
CORPUS_LAYOUTS: tuple[str, ...] = ("beat", "beat2")
#: Build presets (``qpg build-db --preset``), smallest first; their values are in qpg_cli.build.
PRESET_NAMES: tuple[str, ...] = ("tiny", "cpu", "paper")
DEFAULT_PRESET = "cpu"
#: Audio tokenizer kinds (``qpg build-db --audio-tokens``).
AUDIO_TOKENS: tuple[str, ...] = ("stroke", "kmeans")
DEFAULT_AUDIO_TOKENS = "stroke"
#: Torch devices a build can train on (``qpg build-db --device``; ``auto``: CUDA if present).
DEVICES: tuple[str, ...] = ("cpu", "cuda", "auto")
DEFAULT_DEVICE = "cpu"
#: The named rules that split a corpus's takes (``qpg build-db --split``; a split file also works).
SPLIT_RULES: tuple[str, ...] = ("beat", "qpgesture")
DEFAULT_SPLIT_RULE = "beat"
#: The parts a corpus is split into, in this order.
SPLITS: tuple[str, ...] = ("train", "val", "test")
#: The split ``qpg eval-plan`` evaluates on unless told otherwise.
DEFAULT_EVAL_SPLIT = "test"
#: Search engines (``qpg match --engine``): the fast one, and the plain loop that checks it.
ENGINES: tuple[str, ...] = ("fast", "reference")
DEFAULT_ENGINE = "fast"
#: The decode modes (``qpg match --decode``) are :class:`qpg_cli.options.DecodeMode`, whose
#: members carry their rules.

#: Every system ``qpg eval-take`` can run, in table order (``gt`` is the reference).
SYSTEMS: tuple[str, ...] = (
    "gt",
    "full",
    "full-vqvae",
    "full-hybrid",
    "no-phase",
    "no-text",
    "no-audio",
    "random",
    "reconstructed",
)

# Scores (``qpg score``) ----------------------------------------------------------------------

# Plain values: the command line builds qpg score's options from them at start, which creating
# the ScoreParams dataclass (qpg_cli.evaluate.params) would slow; docs/metrics.md §8.
#: Bone lengths of the scores' forward kinematics (``qpg score --bones``), the default first.
BONES: tuple[str, ...] = ("reference", "own")

#: Every parameter's default, by field name of ``qpg_cli.evaluate.params.ScoreParams``.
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
