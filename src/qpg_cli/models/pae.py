"""Periodic autoencoder (PAE): per-frame phase, frequency, amplitude and offset of motion.

The network is the DeepPhase variant of the reference (docs/method.md §5.2). A window of pose
velocities centred on a frame, ``(channels, window)``, goes through two convolutions whose kernels
span the whole window into ``phases`` latent curves; each curve is described by a sinusoid:
frequency (power-weighted mean FFT bin), amplitude, offset (FFT) and phase (a learnt Linear +
BatchNorm giving a 2-D vector, then ``atan2``). The decoder rebuilds the velocity window from those
sinusoids alone, which forces the parameters to mean what they say.

Conventions, the same in training and inference (the reference mixes them, docs/method.md §11,
item 17):

- velocity of frame t is ``x_t - x_{t-1}``, and 0 for the first frame of a take;
- the window of frame i holds the velocities of frames ``i - window//2 … i - window//2 + window-1``
  (zeros outside the take), so frame i sits at index ``window//2``;
- the sinusoid's time axis is ``τ_j = (j - window//2) / fps`` seconds, so the phase is the phase
  at frame i itself (the reference's ``linspace(-2, 2, 240)`` has no sample at 0);
- phase is ``atan2(v, u) / 2π`` in (-0.5, 0.5].

Cost: both encoder convolutions have a kernel as long as the window, so computed directly the
cost per frame grows with the square of the window (≈ 1.2e8 multiply-adds at 240 frames, see
:func:`pae_macs_per_frame`). The four window-long convolutions are therefore computed through the
FFT (:class:`SpectralConv1d`, same weights and results as ``nn.Conv1d``), about 10× faster on a
CPU for inference and training alike.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import nn

from ..errors import CorpusError
from .checkpoint import TrainingCheckpoint
from .training import ProgressFn, fit_epochs

__all__ = [
    "LOSS_SCALE",
    "PhaseAutoencoder",
    "SpectralConv1d",
    "compute_phase",
    "pae_macs_per_frame",
    "train_pae",
    "velocity_windows",
]

#: Weight of the velocity-window MSE (the reference's 300). Adam is nearly blind to it; it keeps
#: the gradients well above Adam's epsilon and the logged losses comparable with the reference's.
LOSS_SCALE = 300.0


def _fast_length(n: int) -> int:
    """Smallest 2·3·5-smooth integer ≥ n (an FFT size pocketfft handles fast)."""
    best = n
    while True:
        m = best
        for p in (2, 3, 5):
            while m % p == 0:
                m //= p
        if m == 1:
            return best
        best += 1


class SpectralConv1d(nn.Conv1d):
    """:class:`torch.nn.Conv1d` (stride 1, no dilation, symmetric zero padding) computed by FFT.

    Same parameters, same state-dict keys and the same result as ``nn.Conv1d`` up to float
    rounding (relative error ~1e-6), but the cost of a kernel as long as the input drops from
    ``C_in·C_out·K·L`` multiply-adds to about ``2·C_in·C_out·n`` plus the FFTs (n ≈ L + pad): the
    PAE's window-long kernels get ~50× fewer operations, its backward pass likewise.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        plain = self.stride == (1,) and self.dilation == (1,) and self.groups == 1
        if not plain or isinstance(self.padding, str) or self.padding_mode != "zeros":
            raise ValueError("SpectralConv1d supports stride 1, dilation 1, one group, int padding")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pad, kernel, length = self.padding[0], self.kernel_size[0], x.shape[-1]
        n_out = length + 2 * pad - kernel + 1
        # y[j] = Σ_k w[k]·x[j+k-pad] reads x at [-pad, length+pad): with a period n ≥ length+pad
        # the circular correlation c[m] = Σ_k w[k]·x[(m+k) mod n] finds zeros wherever the zero
        # padding would be, so y[j] = c[(j - pad) mod n] with no explicit padding.
        n = _fast_length(max(length + pad, kernel))
        xf = torch.fft.rfft(x, n=n).permute(2, 0, 1).contiguous()  # (F, B, C_in)
        wf = torch.fft.rfft(self.weight, n=n).conj().permute(2, 1, 0).contiguous()  # (F, Ci, Co)
        c = torch.fft.irfft(torch.bmm(xf, wf).permute(1, 2, 0), n=n)
        y = torch.roll(c, pad, dims=-1)[..., :n_out]
        return y if self.bias is None else y + self.bias[:, None]


class PhaseAutoencoder(nn.Module):
    """DeepPhase-style periodic autoencoder over velocity windows.

    Parameters
    ----------
    channels : int
        Feature channels per frame (135).
    phases : int
        Latent phase channels M (8).
    window : int
        Frames per window (240 = 4 s at 60 fps in the reference); odd or even, ≥ 4.
    hidden : int or None
        Channels between input and latent; ``None`` means ``max(channels // 9, 1)``.
    fps : float
        Frame rate, for frequencies in Hz and the sinusoid's time axis.

    Attributes
    ----------
    config : dict
        The constructor keyword arguments (``hidden`` resolved).
    """

    def __init__(
        self,
        *,
        channels: int = 135,
        phases: int = 8,
        window: int = 240,
        hidden: int | None = None,
        fps: float = 60.0,
    ) -> None:
        super().__init__()
        if window < 4:
            raise ValueError("the PAE window must be at least 4 frames")
        hidden = max(channels // 9, 1) if hidden is None else hidden
        self.config = {
            "channels": channels,
            "phases": phases,
            "window": window,
            "hidden": hidden,
            "fps": fps,
        }
        self.channels, self.phases, self.window, self.fps = channels, phases, window, fps
        # Padding pairs (W//2, (W-1)//2) keep the length W through each two-conv pair, odd or even
        # W: the first conv of a pair gives W + 1 frames for even W, the second brings it back.
        wide, narrow = window // 2, (window - 1) // 2
        self.conv1 = SpectralConv1d(channels, hidden, window, padding=wide)
        self.norm1 = nn.BatchNorm1d(hidden)
        self.conv2 = SpectralConv1d(hidden, phases, window, padding=narrow)
        self.norm2 = nn.BatchNorm1d(phases)
        self.phase_fc = nn.ModuleList(nn.Linear(window, 2) for _ in range(phases))
        self.phase_norm = nn.ModuleList(nn.BatchNorm1d(2) for _ in range(phases))
        self.deconv1 = SpectralConv1d(phases, hidden, window, padding=narrow)
        self.denorm1 = nn.BatchNorm1d(hidden)
        self.deconv2 = SpectralConv1d(hidden, channels, window, padding=wide)
        bins = torch.arange(1, window // 2 + 1, dtype=torch.float32)
        self.register_buffer("bins", bins, persistent=False)
        tau = (torch.arange(window, dtype=torch.float32) - window // 2) / fps
        self.register_buffer("tau", tau, persistent=False)

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Latent curves and their sinusoid parameters.

        Parameters
        ----------
        x : torch.Tensor, shape (B, channels, window)
            Velocity windows.

        Returns
        -------
        latent : torch.Tensor, shape (B, phases, window)
        params : dict of torch.Tensor, each (B, phases)
            ``phase`` in [-0.5, 0.5] (cycles), ``frequency`` (Hz), ``amplitude``, ``offset``.
        """
        if x.ndim != 3 or x.shape[1:] != (self.channels, self.window):
            raise ValueError(
                f"expected (B, {self.channels}, {self.window}) windows, got {tuple(x.shape)}"
            )
        y = torch.tanh(self.norm1(self.conv1(x)))
        y = torch.tanh(self.norm2(self.conv2(y)))
        spectrum = torch.fft.rfft(y, dim=2)
        power = spectrum.real.square() + spectrum.imag.square()
        power = power[:, :, 1:]  # no DC
        total = power.sum(dim=2)
        frequency = (power * self.bins).sum(dim=2) / (total + 1e-12) * (self.fps / self.window)
        amplitude = 2.0 * torch.sqrt(total + 1e-12) / self.window
        offset = spectrum.real[:, :, 0] / self.window
        layers = zip(self.phase_fc, self.phase_norm, strict=True)
        uv = torch.stack([norm(fc(y[:, i])) for i, (fc, norm) in enumerate(layers)], dim=1)
        phase = torch.atan2(uv[..., 1], uv[..., 0]) / (2.0 * math.pi)
        params = {"phase": phase, "frequency": frequency, "amplitude": amplitude, "offset": offset}
        return y, params

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Reconstruct velocity windows from their sinusoid parameters.

        Parameters
        ----------
        x : torch.Tensor, shape (B, channels, window)

        Returns
        -------
        recon : torch.Tensor, shape (B, channels, window)
        params : dict of torch.Tensor, each (B, phases)
            As :meth:`encode`.
        """
        _, params = self.encode(x)
        arg = params["frequency"][..., None] * self.tau + params["phase"][..., None]
        curves = params["amplitude"][..., None] * torch.sin(2.0 * math.pi * arg)
        curves = curves + params["offset"][..., None]
        z = torch.tanh(self.denorm1(self.deconv1(curves)))
        return self.deconv2(z), params


def pae_macs_per_frame(
    *,
    channels: int = 135,
    phases: int = 8,
    window: int = 240,
    hidden: int | None = None,
    decoder: bool = False,
) -> int:
    """Multiply-adds to compute the phase of one frame (one window through the encoder).

    The two encoder convolutions cost ``hidden·channels·W·(W + 1 - W%2)`` and
    ``phases·hidden·W·W``, so the total grows as W²: ≈ 1.24e8 for the reference (W = 240,
    135 channels, hidden 15, 8 phases), ≈ 3.1e7 for W = 121, ≈ 7.9e6 for W = 61. The FFT and the
    phase layers are negligible. ``decoder=True`` adds the decoder (the training forward pass,
    about twice the encoder; a backward pass costs about twice a forward one).

    This counts direct convolutions, the reference's cost. :class:`SpectralConv1d` computes the
    same layers with far fewer operations, about 10× faster measured on a 2-core CPU
    (docs/history.md §4).
    """
    hidden = max(channels // 9, 1) if hidden is None else hidden
    len1 = window + 1 - window % 2  # conv1 output length
    macs = hidden * channels * window * len1 + phases * hidden * window * window
    macs += phases * window * 2  # phase FCs
    if decoder:
        len3 = window - 1 + window % 2
        macs += hidden * phases * window * len3 + channels * hidden * window * window
    return int(macs)


def _velocities(x: np.ndarray) -> np.ndarray:
    """(T, C) poses → (T, C) velocities, ``v_0 = 0``, ``v_t = x_t - x_{t-1}``."""
    v = np.zeros_like(x, dtype=np.float32)
    v[1:] = np.diff(x, axis=0)
    return v


def _padded_velocities(x: np.ndarray, window: int) -> np.ndarray:
    """Velocities with ``window//2`` zeros before and ``window-1-window//2`` after: (T+W-1, C)."""
    x = np.asarray(x, dtype=np.float32)
    left, right = window // 2, window - 1 - window // 2
    v = _velocities(x)
    return np.pad(v, ((left, right), (0, 0)))


def velocity_windows(
    x: np.ndarray, *, window: int, centers: np.ndarray | Sequence[int] | None = None
) -> np.ndarray:
    """Velocity windows centred on frames of one take, the PAE's input.

    Parameters
    ----------
    x : np.ndarray, shape (T, C)
        Normalised motion.
    window : int
        Frames per window; frame i sits at index ``window // 2``.
    centers : array of int, optional
        Frames to centre windows on (default: every frame ``0 … T-1``).

    Returns
    -------
    np.ndarray, shape (N, C, window), float32
        Zero outside the take; the velocity of the take's first frame is 0. This is a copy of
        ``N·C·window`` floats (28 GB for an hour at C = 135, window 240): for whole takes use
        :func:`compute_phase`, which cuts windows batch by batch.
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"expected a (T, C) array, got shape {x.shape}")
    centers = np.arange(len(x)) if centers is None else np.asarray(centers, dtype=np.int64)
    if centers.size and (centers.min() < 0 or centers.max() >= len(x)):
        raise ValueError("window centres must be frames of the take")
    view = np.lib.stride_tricks.sliding_window_view(_padded_velocities(x, window), window, axis=0)
    return np.ascontiguousarray(view[centers], dtype=np.float32)  # (N, C, window)


class _WindowSet:
    """Velocity windows of many takes, cut on demand so memory holds only the velocities."""

    def __init__(self, sequences: Sequence[np.ndarray], *, window: int, stride: int) -> None:
        takes = [s for s in sequences if len(s) > 0]
        self.channels = takes[0].shape[1] if takes else 0
        padded = [_padded_velocities(s, window) for s in takes]
        starts, offset = [], 0
        for seq, pad in zip(takes, padded, strict=True):
            starts.append(offset + np.arange(0, len(seq), stride))  # window of frame c: pad[c:]
            offset += len(pad)
        self.starts = np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)
        data = np.concatenate(padded) if padded else np.zeros((window, 1), dtype=np.float32)
        self.view = np.lib.stride_tricks.sliding_window_view(data, window, axis=0)

    def __len__(self) -> int:
        return len(self.starts)

    def batch(self, rows: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(self.view[self.starts[rows]]))


def _check_sequences(sequences: Sequence[np.ndarray], name: str) -> list[np.ndarray]:
    out = [np.asarray(s, dtype=np.float32) for s in sequences]
    if any(s.ndim != 2 for s in out) or len({s.shape[1] for s in out}) > 1:
        raise ValueError(f"{name}: every sequence must be a (T, C) array with the same C")
    return out


@torch.no_grad()
def _evaluate(model: PhaseAutoencoder, data: _WindowSet, *, batch_size: int, device: str) -> float:
    model.eval()
    total = 0.0
    for start in range(0, len(data), batch_size):
        x = data.batch(np.arange(start, min(start + batch_size, len(data)))).to(device)
        recon, _ = model(x)
        total += float(torch.mean((recon - x) ** 2)) * len(x)
    return LOSS_SCALE * total / len(data)


def train_pae(
    sequences: Sequence[np.ndarray],
    val_sequences: Sequence[np.ndarray] | None = None,
    *,
    window: int = 240,
    phases: int = 8,
    lr: float = 1e-4,
    weight_decay: float = 1e-4,
    batch_size: int = 128,
    epochs: int = 100,
    stride: int = 1,
    seed: int = 0,
    device: str = "cpu",
    progress: ProgressFn | None = None,
    log: Callable[[str], None] | None = None,
    hidden: int | None = None,
    fps: float = 60.0,
    restart_period: int = 10,
    restart_mult: int = 2,
    checkpoint: TrainingCheckpoint | None = None,
) -> tuple[PhaseAutoencoder, list[dict]]:
    """Train a :class:`PhaseAutoencoder` on whole takes; keep the best epoch on validation takes.

    Windows are centred on every ``stride``-th frame of every take (the reference uses every frame
    of 240-frame clips; CPU presets need a larger stride), cut the same way as in inference
    (:func:`velocity_windows`). Optimiser AdamW; learning rate on cosine warm restarts
    (:class:`torch.optim.lr_scheduler.CosineAnnealingWarmRestarts`, first period
    ``restart_period`` epochs, each next one ``restart_mult`` times longer, stepped every batch).
    Loss ``LOSS_SCALE · MSE`` of the reconstructed velocity window. Validation (same stride, eval
    mode) runs after each epoch; the lowest loss is kept. Without validation takes the last epoch
    is returned, and every history entry says so.

    Parameters
    ----------
    sequences : sequence of np.ndarray, each shape (T_i, C)
        Normalised motion of the training takes; or an object that cuts their windows on
        demand (``len``, ``channels``, ``batch(rows)`` giving a (B, C, window) float32 tensor,
        as :func:`velocity_windows` cuts them), ``stride`` then being its own.
    val_sequences : sequence of np.ndarray, each shape (T_i, C), or None
        Or, with such an object for ``sequences``, another one (or None).
    window, phases, hidden, fps
        Model size, see :class:`PhaseAutoencoder`.
    lr, weight_decay : float
        AdamW settings (reference 1e-4, 1e-4).
    batch_size, epochs, stride, seed : int
    restart_period, restart_mult : int
        Cosine warm-restart schedule (reference 10, 2).
    device : str
    progress : callable(epoch, step, n_steps), optional
        Called after every training step.
    log : callable(str), optional
        Receives a one-line summary after every epoch.
    checkpoint : TrainingCheckpoint, optional
        Saved after every epoch; an interrupted training given its file continues from its last
        epoch to the same result (:func:`~qpg_cli.models.training.fit_epochs`).

    Returns
    -------
    model : PhaseAutoencoder
        In eval mode, holding the selected epoch's weights.
    history : list of dict
        One per epoch: ``epoch``, ``loss`` (training mean), ``val_loss`` (None without
        validation), ``lr`` (at the epoch's start), ``seconds``, ``best``, ``selection``.
    """
    if stride < 1 or batch_size < 1 or epochs < 1:
        raise ValueError("stride, batch_size and epochs must be positive")
    if hasattr(sequences, "batch"):  # windows the caller cuts on demand, like _WindowSet's
        train_set, val_set = sequences, val_sequences
    else:
        sequences = _check_sequences(sequences, "training sequences")
        val_sequences = _check_sequences(val_sequences or [], "validation sequences")
        train_set = _WindowSet(sequences, window=window, stride=stride)
        val_set = _WindowSet(val_sequences, window=window, stride=stride)
    if len(train_set) == 0:
        raise CorpusError("no PAE training frames", hint="give at least one non-empty take")
    has_val = val_set is not None and len(val_set) > 0
    torch.manual_seed(seed)
    model = PhaseAutoencoder(
        channels=train_set.channels, phases=phases, window=window, hidden=hidden, fps=fps
    ).to(device)
    optimiser = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(
        optimiser, T_0=restart_period, T_mult=restart_mult
    )

    def batch_loss(idx: np.ndarray) -> torch.Tensor:
        x = train_set.batch(idx).to(device)
        recon, _ = model(x)
        return LOSS_SCALE * torch.mean((recon - x) ** 2)

    def after_step(epoch: int, step: int, n_steps: int) -> None:
        schedule.step(epoch - 1 + step / n_steps)  # warm restarts advance every batch

    def validate() -> dict:
        if not has_val:
            return {"val_loss": None}
        return {"val_loss": _evaluate(model, val_set, batch_size=batch_size, device=device)}

    def summary(entry: dict) -> str:
        val = "" if not has_val else f" val {entry['val_loss']:.4f}"
        return f"loss {entry['loss']:.4f}{val}"

    history = fit_epochs(
        model,
        optimiser,
        label="pae",
        title="PAE",
        epochs=epochs,
        n_items=len(train_set),
        batch_size=batch_size,
        generator=torch.Generator().manual_seed(seed),
        batch_loss=batch_loss,
        after_step=after_step,
        validate=validate,
        score="val_loss",
        selection="lowest validation loss" if has_val else "last epoch (no validation)",
        summary=summary,
        progress=progress,
        log=log,
        schedule=schedule,
        checkpoint=checkpoint,
        data=train_set,
    )
    return model, history


@torch.no_grad()
def compute_phase(
    model: PhaseAutoencoder, x: np.ndarray, *, batch_size: int = 256
) -> dict[str, np.ndarray]:
    """Per-frame phase parameters of one take (eval mode; the decoder is not run).

    Parameters
    ----------
    model : PhaseAutoencoder
    x : np.ndarray, shape (T, channels)
        Normalised motion.
    batch_size : int
        Windows per forward pass; memory is ``batch_size · channels · window`` floats.

    Returns
    -------
    dict of np.ndarray, each shape (T, phases), float32
        ``phase`` in (-0.5, 0.5] cycles, ``frequency`` in Hz, ``amplitude``, ``offset`` (latent
        units), for the window centred on each frame.

    Notes
    -----
    On periodic motion a channel's phase moves monotonically by about ``frequency / fps`` cycles
    per frame, but its direction is the channel's own: with kernels as long as the window the
    decoder is not shift-equivariant over the window and can undo a mirrored phase, so training
    settles on either sign. Matching compares phases of one model only (and its cosine distance
    does not change when a channel's sign is flipped throughout), so this is harmless.

    ``frequency`` is the power-weighted mean FFT bin of the latent curve (the reference's
    definition); spectral leakage over a short window biases it upwards (+5–10 % for a 1.5-Hz
    motion in a 240-frame window after a short training, more for shorter windows). The frame to
    frame phase change is the sharper estimate of the rate.
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != model.channels:
        raise ValueError(f"expected a (T, {model.channels}) array, got shape {x.shape}")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    view = np.lib.stride_tricks.sliding_window_view(
        _padded_velocities(x, model.window), model.window, axis=0
    )
    keys = ("phase", "frequency", "amplitude", "offset")
    out = {key: np.zeros((len(x), model.phases), dtype=np.float32) for key in keys}
    for start in range(0, len(x), batch_size):
        stop = min(start + batch_size, len(x))
        batch = torch.from_numpy(np.ascontiguousarray(view[start:stop])).to(device)
        _, params = model.encode(batch)
        for key in keys:
            out[key][start:stop] = params[key].cpu().numpy()
    model.train(was_training)
    # atan2 gives [-π, π]; -0.5 and 0.5 are the same phase: keep the half-open (-0.5, 0.5].
    out["phase"][out["phase"] <= -0.5] = 0.5
    return out
