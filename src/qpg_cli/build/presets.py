"""The build presets: the hyper-parameters of every model the build trains, by name.

``qpg build-db --preset`` picks one; ``--epochs`` and ``--audio-tokens`` override fields of it
(:func:`qpg_cli.build.build_database`). Every value is tabulated in docs/method.md §9.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..constants import DEFAULT_AUDIO_TOKENS


@dataclass(frozen=True)
class Preset:
    """Hyper-parameters of one build preset (see :data:`PRESETS`)."""

    vq_width: int
    vq_depth: int
    codebook_size: int
    vq_batch: int
    vq_epochs: int
    vq_lr: float
    vq_betas: tuple[float, float]
    vq_beta: float
    vq_stride: int
    pae_window: int
    pae_batch: int
    pae_epochs: int
    pae_stride: int
    pae_lr: float = 1e-4
    pae_weight_decay: float = 1e-4
    audio_tokens: str = DEFAULT_AUDIO_TOKENS  # constants.AUDIO_TOKENS
    audio_entries: int = 320  # k-means tokens only
    audio_max_frames: int = 200_000  # k-means tokens only
    stroke_epochs: int = 40
    stroke_max_frames: int = 400_000
    mirror: bool = True
    # the paper's decoder and loss unless a preset says otherwise (docs/method.md §2.1, §2.3)
    vq_upsampling: str = "free"  # models.vqvae.UPSAMPLING_BASES, or "free"
    vq_alpha_jerk: float = 0.0
    # Training budgets in windows shown (None: the preset's epochs whatever the corpus size):
    # a corpus too large for them trains fewer epochs, at least one (see :func:`budget_epochs`)
    vq_max_windows: int | None = None
    pae_max_windows: int | None = None

    def vqvae_kwargs(self) -> dict:
        """Keyword arguments of :func:`qpg_cli.models.vqvae.train_vqvae` for this preset."""
        return {
            "width": self.vq_width,
            "depth": self.vq_depth,
            "codebook_size": self.codebook_size,
            "beta": self.vq_beta,
            "lr": self.vq_lr,
            "betas": self.vq_betas,
            "batch_size": self.vq_batch,
            "epochs": self.vq_epochs,
            "upsampling": self.vq_upsampling,
            "alpha_jerk": self.vq_alpha_jerk,
        }

    def pae_kwargs(self) -> dict:
        """Keyword arguments of :func:`qpg_cli.models.pae.train_pae` for this preset."""
        return {
            "window": self.pae_window,
            "phases": 8,
            "lr": self.pae_lr,
            "weight_decay": self.pae_weight_decay,
            "batch_size": self.pae_batch,
            "epochs": self.pae_epochs,
            "stride": self.pae_stride,
        }


#: The presets by name, in the order of ``constants.PRESET_NAMES`` (a test checks it).
PRESETS: dict[str, Preset] = {
    # Seconds on a small demo corpus: for tests and quick looks.
    "tiny": Preset(
        vq_width=32,
        vq_depth=2,
        codebook_size=128,
        vq_batch=32,
        vq_epochs=20,
        vq_lr=5e-3,
        vq_betas=(0.9, 0.99),
        vq_beta=0.1,
        vq_stride=32,
        pae_window=61,
        pae_batch=64,
        pae_epochs=3,
        pae_stride=8,
        pae_lr=1e-3,
        audio_max_frames=40_000,
        stroke_epochs=10,
        stroke_max_frames=80_000,
        mirror=False,
    ),
    # The default: the demo corpus at its defaults builds in a few minutes on 2 cores.
    "cpu": Preset(
        vq_width=64,
        vq_depth=2,
        codebook_size=512,
        vq_batch=32,
        vq_epochs=8,
        vq_lr=3e-3,
        vq_betas=(0.9, 0.99),
        vq_beta=0.1,
        vq_stride=48,
        pae_window=121,
        pae_batch=128,
        pae_epochs=4,
        pae_stride=8,
        pae_lr=1e-3,
        vq_upsampling="linear",  # smooth decoded motion (docs/method.md §2.1, docs/history.md)
        vq_alpha_jerk=1.0,
        # 8 epochs up to about an hour of training motion, then fewer (docs/method.md §9)
        vq_max_windows=72_000,
        pae_max_windows=120_000,
    ),
    # The paper's hyper-parameters (docs/method.md §9): a GPU job.
    "paper": Preset(
        vq_width=512,
        vq_depth=3,
        codebook_size=512,
        vq_batch=128,
        vq_epochs=200,
        vq_lr=1e-4,
        vq_betas=(0.5, 0.98),
        vq_beta=0.1,
        vq_stride=32,
        pae_window=240,
        pae_batch=128,
        pae_epochs=100,
        pae_stride=1,
    ),
}


def budget_epochs(epochs: int, windows: int, budget: int | None) -> int:
    """The epochs a training runs: ``epochs``, or fewer when ``epochs × windows`` would pass
    ``budget``, but at least one.

    A larger corpus shows the model more varied windows per epoch, so it needs fewer passes; the
    budget keeps the build time of the ``cpu`` preset from growing with the epochs × the hours
    (a 4-hour speaker: 2 VQ-VAE epochs instead of 8; docs/method.md §9). Whole epochs, so that
    a resumed build continues from an epoch's checkpoint as before.
    """
    if budget is None or windows <= 0:
        return epochs
    return max(1, min(epochs, budget // windows))
