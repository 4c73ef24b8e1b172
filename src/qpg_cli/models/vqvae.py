"""Gesture VQ-VAE: a one-level temporal VQ-VAE over normalised rotation-matrix motion.

The network follows the Jukebox/Bailando layout of the reference (docs/method.md §2.1): 1-D
convolutions over time, channels first, ``downsample`` stride-2 stages of 2× each, so one code
covers ``2**downsample`` frames (8 by default, 133 ms at 60 fps). The bottleneck is an EMA codebook
with a dead-code restart (docs/method.md §2.2) whose running sums and counts are registered buffers,
so a saved state resumes training exactly where it stopped.

Inputs are normalised motion features, shape ``(T, in_dim)`` per take (``(B, T, in_dim)`` batched),
``in_dim = 135`` = 15 joints × a row-major 3×3 rotation matrix.

Differences from the reference, on purpose:

- the loss defaults to the paper's commitment weight β = 0.1 (the reference code uses 0.02);
- model selection evaluates the validation set *after* each epoch's training pass
  (docs/method.md §11, item 22), so the untrained model is never chosen;
- a restarted dead code also restarts its EMA statistics (sum = the new vector, count = 1), so it
  is not pulled back towards the stale mean it had before;
- :func:`encode_sequence` encodes a whole take in one pass (overlapping chunks whose margins cover
  the encoder's receptive field), not clip by clip with zero padding at every 4-s boundary;
- optionally (the ``cpu`` preset) the decoder's transposed convolutions are trained tied to a
  smooth upsampling (:func:`tie_upsampling`) and the loss has a jerk term, which removes the
  code-period ripple that made decoded motion jerkier than the corpus (docs/method.md §2.1).
"""

from __future__ import annotations

import copy
import functools
import math
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import CorpusError
from .checkpoint import TrainingCheckpoint
from .training import ProgressFn, fit_epochs
from .vqvae_numpy import check_codes

__all__ = [
    "UPSAMPLING_BASES",
    "Decoder",
    "EMACodebook",
    "Encoder",
    "GestureVQVAE",
    "ResStack",
    "code_signatures",
    "decode_codes",
    "encode_sequence",
    "evaluate_vqvae",
    "make_windows",
    "rotation_error",
    "tie_upsampling",
    "train_vqvae",
]


class _ResUnit(nn.Module):
    """``y = x + Conv1x1(ReLU(Conv3_dilated(ReLU(x))))``, width kept, zero padding at the ends."""

    def __init__(self, *, width: int, dilation: int) -> None:
        super().__init__()
        self.conv = nn.Conv1d(width, width, 3, padding=dilation, dilation=dilation)
        self.proj = nn.Conv1d(width, width, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.proj(F.relu(self.conv(F.relu(x))))


class ResStack(nn.Module):
    """A stack of ``depth`` dilated residual units, dilations ``1, g, g², …`` (reversed on request).

    Parameters
    ----------
    width : int
        Channels in and out.
    depth : int
        Number of residual units.
    dilation_growth : int
        Ratio between successive dilations.
    reverse : bool
        Largest dilation first (the decoder's order).

    Input and output shape ``(B, width, L)``.
    """

    def __init__(
        self, *, width: int = 512, depth: int = 3, dilation_growth: int = 3, reverse: bool = False
    ) -> None:
        super().__init__()
        dilations = [dilation_growth**i for i in range(depth)]
        if reverse:
            dilations.reverse()
        self.dilations = tuple(dilations)
        self.units = nn.ModuleList(_ResUnit(width=width, dilation=d) for d in dilations)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for unit in self.units:
            x = unit(x)
        return x


class Encoder(nn.Module):
    """``downsample`` × [Conv1d(k4, s2, p1); ResStack], then Conv1d(k3) to the code dimension.

    Input ``(B, in_dim, T)`` with T a multiple of ``2**downsample``; output
    ``(B, code_dim, T / 2**downsample)``.
    """

    def __init__(
        self,
        *,
        in_dim: int = 135,
        width: int = 512,
        depth: int = 3,
        dilation_growth: int = 3,
        downsample: int = 3,
        code_dim: int | None = None,
    ) -> None:
        super().__init__()
        code_dim = width if code_dim is None else code_dim
        self.blocks = nn.ModuleList(
            nn.Sequential(
                nn.Conv1d(in_dim if i == 0 else width, width, 4, stride=2, padding=1),
                ResStack(width=width, depth=depth, dilation_growth=dilation_growth),
            )
            for i in range(downsample)
        )
        self.out = nn.Conv1d(width, code_dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for block in self.blocks:
            x = block(x)
        return self.out(x)


class Decoder(nn.Module):
    """Conv1d(k3), ``downsample`` × [ResStack (reversed dilations); ConvTranspose1d(k4, s2, p1)],
    Conv1d(k3) to the output dimension. No output activation.

    Input ``(B, code_dim, L)``; output ``(B, out_dim, L · 2**downsample)``.
    """

    def __init__(
        self,
        *,
        out_dim: int = 135,
        width: int = 512,
        depth: int = 3,
        dilation_growth: int = 3,
        upsample: int = 3,
        code_dim: int | None = None,
    ) -> None:
        super().__init__()
        code_dim = width if code_dim is None else code_dim
        self.inp = nn.Conv1d(code_dim, width, 3, padding=1)
        self.blocks = nn.ModuleList(
            nn.Sequential(
                ResStack(width=width, depth=depth, dilation_growth=dilation_growth, reverse=True),
                nn.ConvTranspose1d(width, width, 4, stride=2, padding=1),
            )
            for _ in range(upsample)
        )
        self.out = nn.Conv1d(width, out_dim, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.inp(z)
        for block in self.blocks:
            x = block(x)
        return self.out(x)


class EMACodebook(nn.Module):
    """Vector quantiser whose codebook follows an exponential moving average of its assignments.

    Training-mode call, per batch (docs/method.md §2.2):

    1. on the very first training call, fill the codebook with random encoder outputs of the batch
       (tiled, plus Gaussian noise of std ``0.01/sqrt(code_dim)``, when the batch has fewer rows
       than codes);
    2. assign every vector to its nearest code (squared Euclidean distance, first index on ties);
    3. update the EMA sums and counts with decay ``mu``; codes whose EMA count is ≥
       ``dead_threshold`` move to ``sum / count``, the others ("dead") are restarted on random rows
       of the batch, with their EMA sum and count restarted too;
    4. return the commitment loss ``mean((x - sg(x_q))²)`` and the straight-through output
       ``x + sg(x_q - x)`` (the quantised values, with the gradient of the identity).

    In eval mode steps 1 and 3 are skipped: the codebook never changes. Random draws use torch's
    global generator, so :func:`torch.manual_seed` makes training reproducible.

    Parameters
    ----------
    codebook_size : int
        Number of codes K.
    code_dim : int
        Dimension D of each code.
    mu : float
        EMA decay.
    dead_threshold : float
        EMA count under which a code is restarted.

    Buffers (all saved in the state dict): ``codebook`` (K, D), ``ema_sum`` (K, D), ``ema_count``
    (K,), ``initialised`` (int64 scalar, 0 or 1).
    """

    def __init__(
        self,
        *,
        codebook_size: int = 512,
        code_dim: int = 512,
        mu: float = 0.99,
        dead_threshold: float = 1.0,
    ) -> None:
        super().__init__()
        self.codebook_size = codebook_size
        self.code_dim = code_dim
        self.mu = mu
        self.dead_threshold = dead_threshold
        self.register_buffer("codebook", torch.zeros(codebook_size, code_dim))
        self.register_buffer("ema_sum", torch.zeros(codebook_size, code_dim))
        self.register_buffer("ema_count", torch.zeros(codebook_size))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.int64))

    def _random_rows(self, flat: torch.Tensor) -> torch.Tensor:
        """``codebook_size`` random rows of ``flat`` (N, D), tiled and noised if N is too small."""
        n = flat.shape[0]
        if n < self.codebook_size:
            reps = math.ceil(self.codebook_size / n)
            flat = flat.repeat(reps, 1)
            flat = flat + torch.randn_like(flat) * (0.01 / math.sqrt(self.code_dim))
        order = torch.randperm(flat.shape[0]).to(flat.device)
        return flat[order[: self.codebook_size]]

    def assign(self, flat: torch.Tensor) -> torch.Tensor:
        """Nearest code of each row of ``flat`` (N, D) → (N,) int64."""
        dist = (
            flat.pow(2).sum(1, keepdim=True)
            - 2.0 * flat @ self.codebook.t()
            + self.codebook.pow(2).sum(1)[None, :]
        )
        return dist.argmin(dim=1)

    @torch.no_grad()
    def _update(self, flat: torch.Tensor, indices: torch.Tensor) -> None:
        onehot = F.one_hot(indices, self.codebook_size).to(flat.dtype)  # (N, K)
        batch_sum = onehot.t() @ flat  # (K, D)
        batch_count = onehot.sum(0)  # (K,)
        self.ema_sum.mul_(self.mu).add_(batch_sum, alpha=1.0 - self.mu)
        self.ema_count.mul_(self.mu).add_(batch_count, alpha=1.0 - self.mu)
        alive = self.ema_count >= self.dead_threshold
        random_rows = self._random_rows(flat)
        centres = self.ema_sum / self.ema_count.clamp_min(1e-12)[:, None]
        self.codebook.copy_(torch.where(alive[:, None], centres, random_rows))
        # A restarted code starts a fresh average at its new place (count 1, sum = the code).
        self.ema_sum.copy_(torch.where(alive[:, None], self.ema_sum, random_rows))
        self.ema_count.copy_(torch.where(alive, self.ema_count, torch.ones_like(self.ema_count)))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Quantise encoder outputs.

        Parameters
        ----------
        x : torch.Tensor, shape (B, D, L)
            Encoder outputs, channels first.

        Returns
        -------
        quantized : torch.Tensor, shape (B, D, L)
            Codebook vectors (straight-through: gradients flow to ``x`` unchanged).
        indices : torch.Tensor, shape (B, L), int64
        commit_loss : torch.Tensor, scalar
            ``mean((x - sg(quantized))²)``.
        """
        b, d, length = x.shape
        if d != self.code_dim:
            raise ValueError(f"expected {self.code_dim} channels, got {d}")
        flat = x.permute(0, 2, 1).reshape(-1, d)
        if self.training and not bool(self.initialised):
            with torch.no_grad():
                rows = self._random_rows(flat.detach())
                self.codebook.copy_(rows)
                self.ema_sum.copy_(rows)
                self.ema_count.fill_(1.0)
                self.initialised.fill_(1)
        indices = self.assign(flat.detach())
        quantized = self.codebook[indices]  # the codebook before this step's update
        if self.training:
            self._update(flat.detach(), indices)
        commit_loss = F.mse_loss(flat, quantized.detach())
        quantized = flat + (quantized - flat).detach()
        quantized = quantized.reshape(b, length, d).permute(0, 2, 1)
        return quantized, indices.reshape(b, length), commit_loss


class GestureVQVAE(nn.Module):
    """Temporal VQ-VAE of motion: T frames ↔ T / 2**downsample integer codes.

    Parameters
    ----------
    in_dim : int
        Feature channels per frame (135).
    width : int
        Channels of every hidden convolution.
    depth : int
        Residual units per stack.
    dilation_growth : int
        Dilation ratio inside a stack.
    downsample : int
        Number of stride-2 stages; frames per code = ``2**downsample``.
    codebook_size : int
        Number of codes K.
    code_dim : int or None
        Code dimension; ``None`` means ``width``.
    mu : float
        EMA decay of the codebook.

    Attributes
    ----------
    config : dict
        The constructor keyword arguments (``code_dim`` resolved), for
        :func:`qpg_cli.models.weights.save_module`.
    """

    def __init__(
        self,
        *,
        in_dim: int = 135,
        width: int = 512,
        depth: int = 3,
        dilation_growth: int = 3,
        downsample: int = 3,
        codebook_size: int = 512,
        code_dim: int | None = None,
        mu: float = 0.99,
    ) -> None:
        super().__init__()
        code_dim = width if code_dim is None else code_dim
        self.config = {
            "in_dim": in_dim,
            "width": width,
            "depth": depth,
            "dilation_growth": dilation_growth,
            "downsample": downsample,
            "codebook_size": codebook_size,
            "code_dim": code_dim,
            "mu": mu,
        }
        self.in_dim = in_dim
        self.codebook_size = codebook_size
        self.frames_per_code = 2**downsample
        arch = {"width": width, "depth": depth, "dilation_growth": dilation_growth}
        self.encoder = Encoder(in_dim=in_dim, downsample=downsample, code_dim=code_dim, **arch)
        self.quantizer = EMACodebook(codebook_size=codebook_size, code_dim=code_dim, mu=mu)
        self.decoder = Decoder(out_dim=in_dim, upsample=downsample, code_dim=code_dim, **arch)

    # -- receptive fields (exact, from the layer arithmetic) ------------------------------------

    def encoder_reach(self) -> tuple[int, int]:
        """Frames before and after ``r·q`` that code ``q`` depends on (r = frames per code).

        Code q sees frames ``[r·q - left, r·q + right]``; 197 and 204 for the default
        (depth 3, growth 3, 3 stages), i.e. a 402-frame receptive field.
        """
        left = right = 0
        stride = 1
        for block in self.encoder.blocks:
            conv, stack = block[0], block[1]
            left += stride * conv.padding[0]
            right += stride * (conv.kernel_size[0] - 1 - conv.padding[0])
            stride *= conv.stride[0]
            reach = stride * sum(stack.dilations)
            left, right = left + reach, right + reach
        left += stride * self.encoder.out.padding[0]
        right += stride * (self.encoder.out.kernel_size[0] - 1 - self.encoder.out.padding[0])
        return left, right

    def decoder_reach(self) -> int:
        """Codes on either side of an output frame's own code that can influence that frame.

        An upper bound from the layer arithmetic: 27 codes for the default model, whose frames
        actually depend on 24–25 codes either side (a ≈ 50-code receptive field, ≈ ±3.3 s). A
        transposed stride-2 convolution with kernel 4 reaches one input step either way, a
        residual stack the sum of its dilations.
        """
        reach = 1.0  # input conv, kernel 3, at code resolution
        scale = 1.0  # codes per step at the current resolution
        for block in self.decoder.blocks:
            reach += scale * (sum(block[0].dilations) + 1)
            scale /= 2.0
        reach += scale  # output conv, kernel 3, at frame resolution
        return math.ceil(reach) + 1

    # -- forward passes --------------------------------------------------------------------------

    def _check(self, x: torch.Tensor) -> None:
        if x.ndim != 3 or x.shape[-1] != self.in_dim:
            raise ValueError(f"expected (B, T, {self.in_dim}), got {tuple(x.shape)}")
        if x.shape[1] % self.frames_per_code:
            raise ValueError(f"T = {x.shape[1]} is not a multiple of {self.frames_per_code}")

    def forward(
        self,
        x: torch.Tensor,
        *,
        beta: float = 0.1,
        alpha_vel: float = 1.0,
        alpha_acc: float = 1.0,
        alpha_jerk: float = 0.0,
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        """Encode, quantise, decode and score a batch of windows.

        Parameters
        ----------
        x : torch.Tensor, shape (B, T, in_dim)
            Normalised motion; T a multiple of ``frames_per_code``.
        beta, alpha_vel, alpha_acc, alpha_jerk : float
            Weights of the commitment, velocity, acceleration and jerk terms (docs/method.md
            §2.3).

        Returns
        -------
        recon : torch.Tensor, shape (B, T, in_dim)
        indices : torch.Tensor, shape (B, T / frames_per_code), int64
        losses : dict of scalar tensors
            ``recon`` (L1), ``commit``, ``velocity`` (L1 of first differences), ``acceleration``
            (L1 of second differences), ``jerk`` (L1 of third differences) and ``total`` =
            recon + beta·commit + alpha_vel·velocity + alpha_acc·acceleration + alpha_jerk·jerk.
        """
        self._check(x)
        z = self.encoder(x.transpose(1, 2))
        zq, indices, commit = self.quantizer(z)
        recon = self.decoder(zq).transpose(1, 2)
        rec = F.l1_loss(recon, x)
        dx, dr = torch.diff(x, dim=1), torch.diff(recon, dim=1)
        vel = F.l1_loss(dr, dx)
        ddx, ddr = torch.diff(dx, dim=1), torch.diff(dr, dim=1)
        acc = F.l1_loss(ddr, ddx)
        jerk = F.l1_loss(torch.diff(ddr, dim=1), torch.diff(ddx, dim=1))
        total = rec + beta * commit + alpha_vel * vel + alpha_acc * acc + alpha_jerk * jerk
        losses = {"recon": rec, "commit": commit, "velocity": vel, "acceleration": acc}
        losses["jerk"] = jerk
        losses["total"] = total
        return recon, indices, losses

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Codes of a batch: ``(B, T, in_dim)`` → ``(B, T / frames_per_code)`` int64.

        Never updates the codebook, whatever the mode.
        """
        self._check(x)
        z = self.encoder(x.transpose(1, 2))
        flat = z.permute(0, 2, 1).reshape(-1, z.shape[1])
        return self.quantizer.assign(flat).reshape(z.shape[0], z.shape[2])

    def decode(self, indices: torch.Tensor) -> torch.Tensor:
        """Motion of a batch of code sequences: ``(B, L)`` → ``(B, L·frames_per_code, in_dim)``."""
        if indices.ndim != 2:
            raise ValueError(f"expected (B, L) codes, got {tuple(indices.shape)}")
        zq = self.quantizer.codebook[indices].permute(0, 2, 1)
        return self.decoder(zq).transpose(1, 2)


#: Weight subspaces of a decoder upsampling ``ConvTranspose1d(k4, s2, p1)`` that
#: :func:`tie_upsampling` projects onto, as 4-tap bases: "nearest" doubles each step then
#: convolves with 3 taps (a constant stays a constant); "linear" interpolates linearly then
#: convolves with 2 taps (a ramp stays a ramp).
UPSAMPLING_BASES: dict[str, tuple[tuple[float, ...], ...]] = {
    "nearest": ((0.0, 0.0, 1.0, 1.0), (0.0, 1.0, 1.0, 0.0), (1.0, 1.0, 0.0, 0.0)),
    "linear": ((0.0, 1.0, 2.0, 1.0), (1.0, 2.0, 1.0, 0.0)),
}


@torch.no_grad()
def tie_upsampling(model: GestureVQVAE, *, mode: str) -> None:
    """Project every decoder upsampling's weights onto a smooth kind of upsampling, in place.

    A ``ConvTranspose1d(k4, s2, p1)`` makes even output steps from taps 1 and 3 and odd ones
    from taps 0 and 2. Unless both pairs sum to the same matrix, a constant input comes out as a
    period-2 pattern, which three stages turn into a ripple with the period of a code (8 frames):
    the checkerboard artefact of transposed convolutions. The projection (orthogonal, tap axis)
    onto :data:`UPSAMPLING_BASES` ``[mode]`` keeps the layer a transposed convolution with the
    same stored weights' shape; training applies it after every step.

    Parameters
    ----------
    model : GestureVQVAE
    mode : {"nearest", "linear"}
    """
    for block in model.decoder.blocks:
        w = block[1].weight  # (in, out, 4)
        w.copy_(w @ _upsampling_projector(mode, w.device, w.dtype))


@functools.cache
def _upsampling_projector(mode: str, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """The (4, 4) orthogonal projector onto :data:`UPSAMPLING_BASES` ``[mode]``, made once per
    device and type (it is applied after every training step)."""
    basis = torch.tensor(UPSAMPLING_BASES[mode], dtype=torch.float64).T  # (4, m)
    projector = basis @ torch.linalg.pinv(basis)  # symmetric
    return projector.to(device=device, dtype=dtype)


# ---------------------------------------------------------------------------------------------
# data


class WindowSet:
    """Training windows as views into whole takes, cut on demand.

    Memory holds each take once instead of every (overlapping) window: with the reference's
    240-frame windows at stride 32 that is 7.5 times less. Indexing with an integer array or a
    slice gives a stacked (n, length, D) float32 array; ``len`` and ``shape`` behave like the
    array :func:`make_windows` would return.
    """

    def __init__(self, sequences: Sequence[np.ndarray], *, length: int, stride: int) -> None:
        self.length = length
        self.sequences = [np.ascontiguousarray(s, dtype=np.float32) for s in sequences]
        starts = [
            (i, t)
            for i, seq in enumerate(self.sequences)
            for t in range(0, len(seq) - length + 1, stride)
        ]
        self.index = np.array(starts, dtype=np.int64).reshape(-1, 2)
        dim = self.sequences[0].shape[1] if self.sequences else 0
        self.shape = (len(self.index), length, dim)
        self.ndim = 3

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, rows: np.ndarray | slice) -> np.ndarray:
        picked = self.index[rows]
        if len(picked) == 0:
            return np.zeros((0, *self.shape[1:]), dtype=np.float32)
        return np.stack([self.sequences[i][t : t + self.length] for i, t in picked])


def make_windows(
    sequences: Sequence[np.ndarray], *, length: int = 240, stride: int = 32, lazy: bool = False
) -> np.ndarray | WindowSet:
    """Cut training windows from whole takes.

    Windows start at frames ``0, stride, 2·stride, …`` while they fit, i.e.
    ``(T - length) // stride + 1`` windows per take (the reference's subdivision). Takes shorter
    than ``length`` give no window: they are skipped with a :class:`UserWarning` that says how many.

    Parameters
    ----------
    sequences : sequence of np.ndarray, each shape (T_i, D)
        Normalised motion of each take (mirrored copies included, if wanted, by the caller).
    length, stride : int
        Window length and hop, in frames.

    lazy : bool
        Return a :class:`WindowSet` (windows cut on demand) instead of an array.

    Returns
    -------
    np.ndarray or WindowSet, shape (N, length, D), float32
        ``N = 0`` when no take is long enough.
    """
    if length < 1 or stride < 1:
        raise ValueError("length and stride must be positive")
    dims = {np.shape(s)[1] for s in sequences if np.ndim(s) == 2}
    if any(np.ndim(s) != 2 for s in sequences) or len(dims) > 1:
        raise ValueError("every sequence must be a (T, D) array with the same D")
    dim = dims.pop() if dims else 0
    windows = []
    skipped = 0
    for seq in sequences:
        seq = np.asarray(seq, dtype=np.float32)
        if len(seq) < length:
            skipped += 1
            continue
        view = np.lib.stride_tricks.sliding_window_view(seq, length, axis=0)  # (T-l+1, D, l)
        windows.append(view[::stride].transpose(0, 2, 1))
    if skipped:
        warnings.warn(
            f"{skipped} of {len(sequences)} sequences are shorter than {length} frames "
            "and give no training window",
            UserWarning,
            stacklevel=2,
        )
    if lazy:
        return WindowSet([s for s in sequences if len(s) >= length], length=length, stride=stride)
    if not windows:
        return np.zeros((0, length, dim), dtype=np.float32)
    return np.ascontiguousarray(np.concatenate(windows), dtype=np.float32)


def rotation_error(
    recon: torch.Tensor, target: torch.Tensor, *, joint_dim: int = 9
) -> torch.Tensor:
    """Mean over (batch, frame, joint) of the Euclidean norm of the per-joint difference.

    With ``joint_dim = 9`` this is the norm of the 3×3 rotation-matrix difference in normalised
    space, the reference's validation metric (docs/method.md §2.4).

    Parameters
    ----------
    recon, target : torch.Tensor, shape (..., D), D a multiple of ``joint_dim``

    Returns
    -------
    torch.Tensor, scalar
    """
    if recon.shape[-1] % joint_dim:
        raise ValueError(f"{recon.shape[-1]} channels are not a multiple of {joint_dim}")
    diff = (recon - target).reshape(*recon.shape[:-1], -1, joint_dim)
    return torch.linalg.vector_norm(diff, dim=-1).mean()


@torch.no_grad()
def evaluate_vqvae(
    model: GestureVQVAE, windows: np.ndarray, *, batch_size: int = 64, device: str = "cpu"
) -> dict[str, float]:
    """Score a model on windows in eval mode (the codebook is not touched).

    Parameters
    ----------
    windows : np.ndarray, shape (N, T, in_dim), N ≥ 1

    Returns
    -------
    dict
        ``rotation_error`` (see :func:`rotation_error`, averaged over all windows), ``codes_used``
        (distinct codes over all windows) and ``perplexity`` (exp of the code-usage entropy).
    """
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    usage = torch.zeros(model.codebook_size, dtype=torch.int64)
    for start in range(0, len(windows), batch_size):
        x = torch.from_numpy(np.ascontiguousarray(windows[start : start + batch_size]))
        x = x.to(device=device, dtype=torch.float32)
        recon, indices, _ = model(x)
        total += float(rotation_error(recon, x)) * len(x)
        count += len(x)
        usage += torch.bincount(indices.flatten().cpu(), minlength=model.codebook_size)
    model.train(was_training)
    return {
        "rotation_error": total / count,
        "codes_used": int((usage > 0).sum()),
        "perplexity": _perplexity(usage),
    }


def _perplexity(usage: torch.Tensor) -> float:
    p = usage.double() / max(int(usage.sum()), 1)
    p = p[p > 0]
    return float(torch.exp(-(p * p.log()).sum()))


# ---------------------------------------------------------------------------------------------
# training


def train_vqvae(
    train_windows: np.ndarray | WindowSet,
    val_windows: np.ndarray | None = None,
    *,
    width: int = 512,
    depth: int = 3,
    codebook_size: int = 512,
    beta: float = 0.1,
    lr: float = 1e-4,
    betas: tuple[float, float] = (0.5, 0.98),
    batch_size: int = 128,
    epochs: int = 200,
    seed: int = 0,
    device: str = "cpu",
    weight_decay: float = 0.0,
    progress: ProgressFn | None = None,
    log: Callable[[str], None] | None = None,
    dilation_growth: int = 3,
    downsample: int = 3,
    code_dim: int | None = None,
    mu: float = 0.99,
    alpha_vel: float = 1.0,
    alpha_acc: float = 1.0,
    alpha_jerk: float = 0.0,
    upsampling: str = "free",
    milestones: Sequence[int] = (),
    gamma: float = 0.1,
    init: GestureVQVAE | None = None,
    checkpoint: TrainingCheckpoint | None = None,
) -> tuple[GestureVQVAE, list[dict]]:
    """Train a :class:`GestureVQVAE` with Adam and keep the best epoch on validation windows.

    Defaults are the paper's (docs/method.md §9, §11 item 19: lr 1e-4, betas (0.5, 0.98), batch 128,
    200 epochs, β 0.1); the reference code's values are lr 3e-5, betas (0.5, 0.999), batch 256, 500
    epochs, β 0.02, ``milestones=(100, 200)``.

    Each epoch shuffles the windows (a generator seeded with ``seed``), runs ``N // batch_size``
    full batches (the last partial batch is dropped, as the reference does, unless it is the only
    one: a tiny batch would restart most codes on a handful of vectors), then scores the model on
    ``val_windows`` (:func:`rotation_error`, eval mode). The state of the lowest score is returned.
    Without validation windows the last epoch is returned, and every history entry says so.

    The same inputs and seed give identical weights on the same CPU and thread count.

    Parameters
    ----------
    train_windows : np.ndarray, shape (N, T, D)
        Normalised windows (see :func:`make_windows`); T a multiple of ``2**downsample``.
    val_windows : np.ndarray, shape (N_val, T_val, D), or None
    width, depth, codebook_size, dilation_growth, downsample, code_dim, mu
        Model size, see :class:`GestureVQVAE`.
    beta, alpha_vel, alpha_acc, alpha_jerk : float
        Loss weights (see :meth:`GestureVQVAE.forward`).
    upsampling : {"free", "nearest", "linear"}
        ``"free"``: the decoder's transposed convolutions train unconstrained (the paper);
        otherwise their weights are projected onto that kind of upsampling at the start and
        after every step (:func:`tie_upsampling`), which removes the code-period ripple of the
        decoded motion (docs/method.md §2.1).
    lr, betas, weight_decay : Adam settings.
    milestones, gamma : optional step schedule (epochs at which lr is multiplied by gamma).
    batch_size, epochs, seed : int
    device : str
        torch device, e.g. ``"cpu"`` or ``"cuda"``; the returned model stays there.
    progress : callable(epoch, step, n_steps), optional
        Called after every training step (epoch from 1, step from 1), e.g. to move a tqdm bar.
    log : callable(str), optional
        Receives a one-line summary after every epoch.
    init : GestureVQVAE, optional
        Resume from this model (e.g. one loaded with :func:`~qpg_cli.models.weights.load_module`):
        its architecture replaces the size arguments, its weights, codebook and EMA statistics
        are copied (``init`` itself is not modified). Adam's moments start afresh.
    checkpoint : TrainingCheckpoint, optional
        Saved after every epoch; an interrupted training given its file continues from its last
        epoch to the same result (:func:`~qpg_cli.models.training.fit_epochs`).

    Returns
    -------
    model : GestureVQVAE
        In eval mode, holding the selected epoch's weights and codebook.
    history : list of dict
        One per epoch: ``epoch``, ``loss``, ``recon``, ``commit``, ``velocity``,
        ``acceleration``, ``jerk`` (training means), ``codes_used`` and ``perplexity`` (training
        assignments of the epoch), ``alive`` (codes with EMA count ≥ 1 at the end), ``val_error``,
        ``val_codes_used`` (None without validation), ``lr``, ``seconds``, ``best`` (whether this
        epoch is the one returned) and ``selection`` (how the returned epoch was chosen).
    """
    # a WindowSet, or another source of windows cut on demand (with shape and indexing), is kept
    if isinstance(train_windows, np.ndarray) or not hasattr(train_windows, "shape"):
        train_windows = np.asarray(train_windows, dtype=np.float32)
    if train_windows.ndim != 3:
        raise ValueError(f"expected (N, T, D) windows, got shape {train_windows.shape}")
    if epochs < 1 or batch_size < 1:
        raise ValueError("epochs and batch_size must be positive")
    if upsampling != "free" and upsampling not in UPSAMPLING_BASES:
        raise ValueError(f"upsampling must be 'free' or one of {', '.join(UPSAMPLING_BASES)}")
    if len(train_windows) == 0:
        raise CorpusError(
            "no VQ-VAE training windows",
            hint="use takes at least one window long, or shorten the training window",
        )
    has_val = val_windows is not None and len(val_windows) > 0
    torch.manual_seed(seed)
    if init is not None:
        model = copy.deepcopy(init).to(device)
        codebook_size = model.codebook_size
    else:
        model = GestureVQVAE(
            in_dim=train_windows.shape[2],
            width=width,
            depth=depth,
            dilation_growth=dilation_growth,
            downsample=downsample,
            codebook_size=codebook_size,
            code_dim=code_dim,
            mu=mu,
        ).to(device)

    def tie(*_: int) -> None:  # after every step, as fit_epochs's after_step
        tie_upsampling(model, mode=upsampling)

    if upsampling != "free":
        tie()
    optimiser = torch.optim.Adam(model.parameters(), lr=lr, betas=betas, weight_decay=weight_decay)
    schedule = torch.optim.lr_scheduler.MultiStepLR(
        optimiser, milestones=list(milestones), gamma=gamma
    )
    sums = dict.fromkeys(("recon", "commit", "velocity", "acceleration", "jerk"), 0.0)
    usage = torch.zeros(codebook_size, dtype=torch.int64)

    def batch_loss(idx: np.ndarray) -> torch.Tensor:
        x = torch.from_numpy(np.asarray(train_windows[idx])).to(device)
        _, indices, losses = model(
            x, beta=beta, alpha_vel=alpha_vel, alpha_acc=alpha_acc, alpha_jerk=alpha_jerk
        )
        for key in sums:
            sums[key] += float(losses[key].detach())
        usage.add_(torch.bincount(indices.flatten().cpu(), minlength=codebook_size))
        return losses["total"]

    def epoch_stats(n_steps: int) -> dict:
        schedule.step()
        stats = {key: value / n_steps for key, value in sums.items()}
        stats["codes_used"] = int((usage > 0).sum())
        stats["perplexity"] = _perplexity(usage)
        stats["alive"] = int((model.quantizer.ema_count >= model.quantizer.dead_threshold).sum())
        for key in sums:
            sums[key] = 0.0
        usage.zero_()
        return stats

    def validate() -> dict:
        if not has_val:
            return {"val_error": None, "val_codes_used": None}
        scores = evaluate_vqvae(model, val_windows, batch_size=batch_size, device=device)
        return {"val_error": scores["rotation_error"], "val_codes_used": scores["codes_used"]}

    def summary(entry: dict) -> str:
        val = "" if not has_val else f" val {entry['val_error']:.4f}"
        return (
            f"loss {entry['loss']:.4f}{val} codes {entry['codes_used']}/{codebook_size} "
            f"perplexity {entry['perplexity']:.1f}"
        )

    history = fit_epochs(
        model,
        optimiser,
        label="vqvae",
        title="VQ-VAE",
        epochs=epochs,
        n_items=len(train_windows),
        batch_size=batch_size,
        generator=torch.Generator().manual_seed(seed),
        batch_loss=batch_loss,
        epoch_stats=epoch_stats,
        validate=validate,
        score="val_error",
        selection="lowest validation rotation error" if has_val else "last epoch (no validation)",
        summary=summary,
        progress=progress,
        log=log,
        schedule=schedule,
        checkpoint=checkpoint,
        data=train_windows,
        after_step=None if upsampling == "free" else tie,
    )
    return model, history


# ---------------------------------------------------------------------------------------------
# whole takes


def _as_tensor(x: np.ndarray, device: torch.device) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32)).to(device)


@torch.no_grad()
def encode_sequence(model: GestureVQVAE, x: np.ndarray, *, chunk: int = 16384) -> np.ndarray:
    """Codes of a whole take, as if encoded in one pass.

    T is padded up to a multiple of ``frames_per_code`` by repeating the last frame. Takes longer
    than ``chunk`` frames are encoded in chunks of ``chunk`` frames plus, on each side, a margin
    that covers the encoder's receptive field (:meth:`GestureVQVAE.encoder_reach`), so each code
    sees exactly the frames it would see in one pass and memory stays bounded; only float rounding
    can differ, which can flip a code only on an exact distance tie.

    Parameters
    ----------
    model : GestureVQVAE
    x : np.ndarray, shape (T, in_dim), T ≥ 1
        Normalised motion of one take.
    chunk : int
        Frames encoded per pass, before margins.

    Returns
    -------
    np.ndarray, shape (ceil(T / frames_per_code),), int64
    """
    x = np.asarray(x, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != model.in_dim or len(x) == 0:
        raise ValueError(f"expected a (T >= 1, {model.in_dim}) array, got shape {x.shape}")
    r = model.frames_per_code
    n_codes = math.ceil(len(x) / r)
    if n_codes * r > len(x):
        x = np.concatenate([x, np.repeat(x[-1:], n_codes * r - len(x), axis=0)])
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    margin = math.ceil(max(model.encoder_reach()) / r) + 1  # in codes
    step = max(chunk // r, 1)
    codes = []
    for start in range(0, n_codes, step):
        stop = min(start + step, n_codes)
        lo, hi = max(start - margin, 0), min(stop + margin, n_codes)
        part = model.encode(_as_tensor(x[lo * r : hi * r], device)[None])[0]
        codes.append(part[start - lo : stop - lo].cpu())
    model.train(was_training)
    return torch.cat(codes).numpy().astype(np.int64)


@torch.no_grad()
def decode_codes(model: GestureVQVAE, codes: np.ndarray, *, chunk: int | None = None) -> np.ndarray:
    """Motion of a code sequence, decoded in one pass (each frame depends on ≈ ±25 codes).

    Parameters
    ----------
    model : GestureVQVAE
    codes : np.ndarray, shape (L,), int, values in [0, codebook_size)
    chunk : int or None
        ``None`` decodes everything at once. A number of codes bounds memory instead: chunks of
        ``chunk`` codes with margins covering the decoder's receptive field
        (:meth:`GestureVQVAE.decoder_reach`), which give the one-pass result up to float rounding.

    Returns
    -------
    np.ndarray, shape (L · frames_per_code, in_dim), float32
        Normalised motion.
    """
    codes = check_codes(codes, codebook_size=model.codebook_size)
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    idx = torch.from_numpy(codes.astype(np.int64)).to(device)
    r = model.frames_per_code
    if chunk is None or len(codes) <= chunk:
        out = model.decode(idx[None])[0].cpu()
    else:
        margin = model.decoder_reach()
        parts = []
        for start in range(0, len(codes), chunk):
            stop = min(start + chunk, len(codes))
            lo, hi = max(start - margin, 0), min(stop + margin, len(codes))
            part = model.decode(idx[lo:hi][None])[0]
            parts.append(part[(start - lo) * r : (stop - lo) * r].cpu())
        out = torch.cat(parts)
    model.train(was_training)
    return out.numpy().astype(np.float32)


@torch.no_grad()
def code_signatures(
    model: GestureVQVAE,
    *,
    codebook_size: int | None = None,
    repeat: int = 30,
    central: bool = False,
    batch_size: int = 64,
) -> np.ndarray:
    """Per-code mean pose: decode ``[c] * repeat`` and average over time (docs/method.md §2.6).

    The reference form (``central=False``) averages all ``repeat · frames_per_code`` frames, the
    decoder's zero-padding edge effects included; it defines the reference's pose ranking.
    ``central=True`` averages only the middle half of the frames, away from those edges.

    Parameters
    ----------
    model : GestureVQVAE
    codebook_size : int or None
        Number of leading codes to describe; ``None`` means all of the model's.
    repeat : int
        Copies of each code decoded together.
    central : bool
    batch_size : int
        Codes decoded per pass.

    Returns
    -------
    np.ndarray, shape (codebook_size, in_dim), float32
        In normalised space.
    """
    k = model.codebook_size if codebook_size is None else codebook_size
    if not 1 <= k <= model.codebook_size or repeat < 1:
        raise ValueError("need 1 <= codebook_size <= the model's and repeat >= 1")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    frames = repeat * model.frames_per_code
    lo, hi = (frames // 4, frames - frames // 4) if central else (0, frames)
    out = []
    for start in range(0, k, batch_size):
        ids = torch.arange(start, min(start + batch_size, k), device=device)
        motion = model.decode(ids[:, None].expand(-1, repeat))
        out.append(motion[:, lo:hi].mean(dim=1).cpu())
    model.train(was_training)
    return torch.cat(out).numpy().astype(np.float32)
