"""Motion autoencoder whose latents are the feature space of FGD (GENEA 2022 design).

A convolutional autoencoder over z-scored clips of joint positions: the encoder maps a clip
``(L, D)`` to a ``latent``-dimensional vector, the decoder maps it back. Feature-space FGD is the
Fréchet distance (:func:`qpg_cli.metrics.frechet_distance`) between encoder outputs of generated
and ground-truth clips (:func:`qpg_cli.metrics.clip_windows`).

No checkpoint of the GENEA 2022 extractor was ever published, so the tool trains its own with a
fixed seed and stores it as plain arrays next to the numbers it produced.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray
from torch import nn
from torch.nn import functional as F

from ..errors import InputError

__all__ = ["MotionAE", "embed_windows", "motion_ae_loss", "train_motion_ae"]


def _encoded_length(length: int) -> int:
    # conv k3 → k3 → k4/s2 → k3 without padding: L → L−2 → L−4 → ⌊(L−8)/2⌋+1 → −2.
    return (length - 8) // 2 - 1


def _conv_block(c_in: int, c_out: int, *, downsample: bool = False) -> nn.Sequential:
    conv = nn.Conv1d(c_in, c_out, 4, stride=2) if downsample else nn.Conv1d(c_in, c_out, 3)
    return nn.Sequential(conv, nn.BatchNorm1d(c_out), nn.LeakyReLU(0.2))


class MotionAE(nn.Module):
    """GENEA-2022-style convolutional motion autoencoder.

    Encoder: Conv1d(D→128, k3)–BN–LReLU(0.2), Conv1d(128→64, k3)–BN–LReLU,
    Conv1d(64→64, k4, stride 2)–BN–LReLU, Conv1d(64→32, k3); flatten (32·L′ with
    ``L′ = ⌊(L − 8)/2⌋ − 1``, 800 for L = 60), then Linear→256–BN–act, Linear→128–BN–act,
    Linear→``latent``. Decoder: Linear(latent→64)–BN–act, Linear(64→4·L), reshape (4, L),
    ConvTranspose1d(4→32, k3)–BN–LReLU(0.2), ConvTranspose1d(32→32, k3)–BN–LReLU(0.2),
    Conv1d(32→32, k3), Conv1d(32→D, k3).

    Parameters
    ----------
    dim : int
        Pose dimension D (3 × joints: 45 for the 15 upper-body joints).
    length : int
        Clip length L in frames, at least 12.
    latent : int
        Size of the feature vector (32 in GENEA).
    fix_leaky : bool
        The reference code writes ``nn.LeakyReLU(True)`` for the MLP activations ("act" above),
        which sets ``negative_slope = 1.0`` and so makes them the identity: its MLPs are
        linear. ``True`` (default) uses a real ``LeakyReLU(0.2)`` there, as intended;
        ``False`` reproduces the reference network, needed only to load one of its checkpoints.

    Notes
    -----
    The constructor takes only JSON-able keyword arguments (:attr:`config`), so the model can be
    rebuilt from its stored configuration and plain weight arrays.
    """

    def __init__(self, *, dim: int, length: int = 60, latent: int = 32, fix_leaky: bool = True):
        super().__init__()
        dim, length, latent = int(dim), int(length), int(latent)
        if dim < 1 or latent < 1:
            raise ValueError(f"dim and latent must be positive, got {dim} and {latent}")
        if _encoded_length(length) < 1:
            raise ValueError(f"clip length must be at least 12 frames, got {length}")
        self.dim, self.length, self.latent, self.fix_leaky = dim, length, latent, bool(fix_leaky)

        def act() -> nn.Module:
            return nn.LeakyReLU(0.2) if self.fix_leaky else nn.LeakyReLU(1.0)

        self.encoder_conv = nn.Sequential(
            _conv_block(dim, 128),
            _conv_block(128, 64),
            _conv_block(64, 64, downsample=True),
            nn.Conv1d(64, 32, 3),
        )
        self.encoder_mlp = nn.Sequential(
            nn.Linear(32 * _encoded_length(length), 256),
            nn.BatchNorm1d(256),
            act(),
            nn.Linear(256, 128),
            nn.BatchNorm1d(128),
            act(),
            nn.Linear(128, latent),
        )
        self.decoder_mlp = nn.Sequential(
            nn.Linear(latent, 64),
            nn.BatchNorm1d(64),
            act(),
            nn.Linear(64, 4 * length),
        )
        self.decoder_conv = nn.Sequential(
            nn.ConvTranspose1d(4, 32, 3),
            nn.BatchNorm1d(32),
            nn.LeakyReLU(0.2),
            nn.ConvTranspose1d(32, 32, 3),
            nn.BatchNorm1d(32),
            nn.LeakyReLU(0.2),
            nn.Conv1d(32, 32, 3),
            nn.Conv1d(32, dim, 3),
        )

    @property
    def config(self) -> dict[str, Any]:
        """The constructor's keyword arguments: ``MotionAE(**model.config)`` rebuilds it."""
        return {
            "dim": self.dim,
            "length": self.length,
            "latent": self.latent,
            "fix_leaky": self.fix_leaky,
        }

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Clips ``(N, L, D)`` → features ``(N, latent)``."""
        h = self.encoder_conv(x.transpose(1, 2))
        return self.encoder_mlp(h.flatten(1))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Features ``(N, latent)`` → clips ``(N, L, D)``."""
        h = self.decoder_mlp(z).view(-1, 4, self.length)
        return self.decoder_conv(h).transpose(1, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Reconstruct clips ``(N, L, D)``."""
        return self.decode(self.encode(x))


def motion_ae_loss(recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """GENEA's training loss: L1 on poses plus L1 on frame-to-frame differences.

    Parameters
    ----------
    recon, target : Tensor, shape (N, L, D)

    Returns
    -------
    Tensor, shape ()
        Mean over the batch of the per-clip sum of the two mean absolute errors. (The reference
        sums over the batch instead; with Adam the scale makes no difference.)
    """
    pose = F.l1_loss(recon, target)
    vel = F.l1_loss(recon[:, 1:] - recon[:, :-1], target[:, 1:] - target[:, :-1])
    return pose + vel


def _as_windows(windows: ArrayLike, *, what: str) -> NDArray[np.float32]:
    x = np.asarray(windows, dtype=np.float32)
    if x.ndim != 3:
        raise ValueError(f"{what}: expected clips of shape (N, L, D), got {x.shape}")
    if not np.isfinite(x).all():
        raise InputError(f"{what} contain non-finite values (NaN or inf)")
    return x


def train_motion_ae(
    train_windows: ArrayLike,
    *,
    epochs: int = 50,
    batch_size: int = 64,
    lr: float = 5e-4,
    seed: int = 0,
    device: str = "cpu",
    latent: int = 32,
    fix_leaky: bool = True,
    progress: Callable[[int, float], None] | None = None,
) -> tuple[MotionAE, dict[str, list[float]]]:
    """Train the FGD feature extractor on z-scored ground-truth clips.

    Parameters
    ----------
    train_windows : array_like, shape (N, L, D)
        z-scored clips (``clip_windows(..., mean=, std=).reshape(N, L, D)``), N ≥ 2.
    epochs : int
        Passes over the data (GENEA 2022: 50).
    batch_size : int
        Clips per step (GENEA 2022: 64). A final batch of a single clip is skipped, because
        BatchNorm cannot train on one sample.
    lr : float
        Adam learning rate, betas (0.5, 0.999) as in the references.
    seed : int
        Seeds the weight initialisation and the shuffling. On the CPU the same inputs and seed
        give bit-identical weights; the global torch random state is left untouched.
    device : str
        Torch device to train on; the model is returned on it.
    latent : int
        Feature size.
    fix_leaky : bool
        See :class:`MotionAE`.
    progress : callable, optional
        Called as ``progress(epoch, loss)`` after each epoch (epochs count from 1).

    Returns
    -------
    model : MotionAE
        In eval mode.
    history : dict
        ``"loss"``: the mean training loss (:func:`motion_ae_loss`) of each epoch, in train mode.
    """
    x = _as_windows(train_windows, what="training clips")
    n, length, dim = x.shape
    if n < 2:
        raise InputError(
            f"{n} training clip(s): the FGD autoencoder needs at least 2",
            hint="use more or longer ground-truth motion, or a shorter clip length",
        )
    if epochs < 1 or batch_size < 2:
        raise ValueError("epochs must be ≥ 1 and batch_size ≥ 2")
    dev = torch.device(device)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MotionAE(dim=dim, length=length, latent=latent, fix_leaky=fix_leaky)
    model = model.to(dev)
    data = torch.from_numpy(x).to(dev)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr, betas=(0.5, 0.999))
    history: dict[str, list[float]] = {"loss": []}
    model.train()
    for epoch in range(1, int(epochs) + 1):
        order = torch.randperm(n, generator=gen).to(dev)
        total, seen = 0.0, 0
        for start in range(0, n, batch_size):
            idx = order[start : start + batch_size]
            if idx.numel() < 2:
                continue
            batch = data[idx]
            loss = motion_ae_loss(model(batch), batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += float(loss.detach()) * idx.numel()
            seen += idx.numel()
        history["loss"].append(total / seen)
        if progress is not None:
            progress(epoch, history["loss"][-1])
    model.eval()
    return model, history


def embed_windows(
    model: MotionAE, windows: ArrayLike, *, batch_size: int = 256
) -> NDArray[np.float64]:
    """Encode clips into FGD features, in eval mode.

    BatchNorm then uses its running statistics, so a clip's feature does not depend on which
    other clips share its batch (forgetting this makes FGD depend on batch composition). The
    model's train/eval mode is restored afterwards.

    Parameters
    ----------
    model : MotionAE
        A trained extractor.
    windows : array_like, shape (N, L, D)
        z-scored clips with the model's L and D.
    batch_size : int
        Clips per forward pass (memory only; results do not depend on it beyond float rounding).

    Returns
    -------
    ndarray, shape (N, latent)
        float64 features (cast from the float32 network before any covariance is taken).
    """
    x = _as_windows(windows, what="clips")
    if x.shape[1:] != (model.length, model.dim):
        raise ValueError(
            f"clips of shape (L, D) = {x.shape[1:]} do not fit the model's "
            f"({model.length}, {model.dim})"
        )
    if x.shape[0] == 0:
        return np.zeros((0, model.latent), dtype=np.float64)
    dev = next(model.parameters()).device
    was_training = model.training
    model.eval()
    out = []
    try:
        with torch.inference_mode():
            for start in range(0, x.shape[0], batch_size):
                batch = torch.from_numpy(x[start : start + batch_size]).to(dev)
                out.append(model.encode(batch).to("cpu", torch.float64).numpy())
    finally:
        model.train(was_training)
    return np.concatenate(out, axis=0)
