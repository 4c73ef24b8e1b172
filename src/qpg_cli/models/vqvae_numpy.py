"""The gesture VQ-VAE's decoder in numpy: codes to motion at match time, without torch.

:class:`~qpg_cli.models.vqvae.Decoder` (torch) is trained with the rest of the VQ-VAE; once
trained, decoding is a fixed graph of 1-D convolutions that numpy evaluates as well, so
``qpg match`` need not import torch (about 2 s of its start-up). :class:`NumpyDecoder` is that
graph, layer for layer: the codebook lookup, Conv1d(k3), ``downsample`` × [a residual stack of
``depth`` units with dilations ``growth**(depth-1) .. 1``, each
``x + Conv1x1(ReLU(Conv3_dilated(ReLU(x))))``; ConvTranspose1d(k4, stride 2, padding 1)], and
Conv1d(k3) to the output, every convolution zero-padded to keep its length. Sizes come from the
stored configuration (``width``, ``depth``, ``dilation_growth``, ``downsample``, ``code_dim``,
``in_dim``), weights from the plain arrays :func:`~qpg_cli.models.weights.save_module` wrote,
named as in the torch module's state dict.

Arrays in, arrays out: reading them from a database is :func:`qpg_cli.decode.load_vqvae`'s
part. Results agree with the torch module to float32 rounding (tested), not bit for bit: the
sums run in another order.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["DECODER_CONFIG_KEYS", "NumpyDecoder", "check_codes", "decoder_shapes"]

#: Configuration keys of a stored GestureVQVAE; those of the encoder and the training alone
#: (``mu``) are read for nothing here, but a key outside this set is a graph this version does
#: not know.
DECODER_CONFIG_KEYS = frozenset(
    {"in_dim", "width", "depth", "dilation_growth", "downsample", "codebook_size", "code_dim", "mu"}
)
_UP_KERNEL, _UP_STRIDE, _UP_PADDING = 4, 2, 1  # every ConvTranspose1d of the decoder


def _dilations(depth: int, growth: int) -> list[int]:
    """A decoder stack's dilations: the encoder's ``1, g, g², …`` reversed."""
    return [growth**i for i in range(depth)][::-1]


def decoder_shapes(config: Mapping[str, int]) -> dict[str, tuple[int, ...]]:
    """The arrays the decoder reads and their shapes, by state-dict name.

    Parameters
    ----------
    config : mapping
        A stored GestureVQVAE configuration (``in_dim``, ``width``, ``depth``,
        ``dilation_growth``, ``downsample``, ``codebook_size``, ``code_dim``).

    Returns
    -------
    dict of str to tuple of int
        Conv1d weights are ``(out, in, kernel)``, ConvTranspose1d weights ``(in, out, kernel)``.
    """
    width, code_dim, out_dim = int(config["width"]), int(config["code_dim"]), int(config["in_dim"])
    shapes: dict[str, tuple[int, ...]] = {
        "quantizer.codebook": (int(config["codebook_size"]), code_dim),
        "decoder.inp.weight": (width, code_dim, 3),
        "decoder.inp.bias": (width,),
    }
    depth = int(config["depth"])
    for i in range(int(config["downsample"])):
        for j in range(depth):
            unit = f"decoder.blocks.{i}.0.units.{j}"
            shapes[f"{unit}.conv.weight"] = (width, width, 3)
            shapes[f"{unit}.conv.bias"] = (width,)
            shapes[f"{unit}.proj.weight"] = (width, width, 1)
            shapes[f"{unit}.proj.bias"] = (width,)
        shapes[f"decoder.blocks.{i}.1.weight"] = (width, width, _UP_KERNEL)
        shapes[f"decoder.blocks.{i}.1.bias"] = (width,)
    shapes["decoder.out.weight"] = (out_dim, width, 3)
    shapes["decoder.out.bias"] = (out_dim,)
    return shapes


class _Conv:
    """Conv1d, stride 1, zero padding that keeps the length: ``(C_in, T) -> (C_out, T)``."""

    def __init__(self, weight: np.ndarray, bias: np.ndarray, *, dilation: int = 1) -> None:
        # one contiguous (C_out, C_in) matrix per tap: k products summed in tap order
        self.taps = [np.ascontiguousarray(weight[:, :, j]) for j in range(weight.shape[2])]
        self.bias = bias[:, None]
        self.dilation = dilation
        self.pad = dilation * (weight.shape[2] - 1) // 2

    def __call__(self, x: np.ndarray) -> np.ndarray:
        n = x.shape[1]
        xp = np.pad(x, ((0, 0), (self.pad, self.pad))) if self.pad else x
        out = self.taps[0] @ xp[:, :n]
        for j, w in enumerate(self.taps[1:], start=1):
            out += w @ xp[:, j * self.dilation : j * self.dilation + n]
        out += self.bias
        return out


class _ConvTranspose:
    """ConvTranspose1d(k, stride s, padding p): ``(C_in, T) -> (C_out, s·(T-1) + k - 2p)``."""

    def __init__(self, weight: np.ndarray, bias: np.ndarray) -> None:
        # (C_in, C_out, k) -> one (k·C_out, C_in) matrix: every tap's product in one call
        c_in, c_out, k = weight.shape
        self.stacked = np.ascontiguousarray(weight.transpose(2, 1, 0).reshape(k * c_out, c_in))
        self.c_out, self.k = c_out, k
        self.bias = bias[:, None]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        n = x.shape[1]
        taps = (self.stacked @ x).reshape(self.k, self.c_out, n)
        full = np.zeros((self.c_out, _UP_STRIDE * (n - 1) + self.k), dtype=x.dtype)
        for j in range(self.k):  # input step i lands at output step s·i + j
            full[:, j : j + _UP_STRIDE * (n - 1) + 1 : _UP_STRIDE] += taps[j]
        out = full[:, _UP_PADDING : full.shape[1] - _UP_PADDING]
        out += self.bias
        return out


def check_codes(codes: np.ndarray, *, codebook_size: int) -> np.ndarray:
    """``codes`` as an array, checked: non-empty, 1-D, integers in ``[0, codebook_size)`` (for
    both decoders, the numpy one here and :func:`~qpg_cli.models.vqvae.decode_codes`)."""
    codes = np.asarray(codes)
    if codes.ndim != 1 or len(codes) == 0:
        raise ValueError(f"expected a non-empty (L,) code array, got shape {codes.shape}")
    if not np.issubdtype(codes.dtype, np.integer):
        raise ValueError(f"codes must be integers, got {codes.dtype}")
    if codes.min() < 0 or codes.max() >= codebook_size:
        raise ValueError(f"codes must lie in [0, {codebook_size})")
    return codes


def _relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0.0, dtype=x.dtype)


class NumpyDecoder:
    """The VQ-VAE decoder and codebook of a stored GestureVQVAE, evaluated with numpy.

    Parameters
    ----------
    config : mapping
        The stored configuration (see :data:`DECODER_CONFIG_KEYS`).
    arrays : mapping of str to np.ndarray
        At least the arrays of :func:`decoder_shapes`, float32, of those shapes.

    Raises
    ------
    ValueError
        For an unknown configuration key, a missing array or one of another shape (the loader
        turns it into a database error that names the file).

    Attributes
    ----------
    codebook_size, frames_per_code, in_dim : int
    """

    def __init__(self, config: Mapping[str, int], arrays: Mapping[str, np.ndarray]) -> None:
        unknown = sorted(set(config) - DECODER_CONFIG_KEYS)
        if unknown:
            raise ValueError(f"configuration key {unknown[0]!r} is unknown to this decoder")
        shapes = decoder_shapes(config)
        for name, shape in shapes.items():
            if name not in arrays:
                raise ValueError(f"lacks the weights '{name}'")
            if tuple(arrays[name].shape) != shape:
                raise ValueError(
                    f"weights '{name}' have shape {tuple(arrays[name].shape)}, expected {shape}"
                )
        w = {k: np.asarray(arrays[k], dtype=np.float32) for k in shapes}
        self.codebook = w["quantizer.codebook"]
        self.codebook_size = int(config["codebook_size"])
        self.in_dim = int(config["in_dim"])
        self.frames_per_code = _UP_STRIDE ** int(config["downsample"])
        self.inp = _Conv(w["decoder.inp.weight"], w["decoder.inp.bias"])
        dilations = _dilations(int(config["depth"]), int(config["dilation_growth"]))
        self.blocks = []
        for i in range(int(config["downsample"])):
            units = []
            for j, d in enumerate(dilations):
                unit = f"decoder.blocks.{i}.0.units.{j}"
                conv = _Conv(w[f"{unit}.conv.weight"], w[f"{unit}.conv.bias"], dilation=d)
                proj = _Conv(w[f"{unit}.proj.weight"], w[f"{unit}.proj.bias"])
                units.append((conv, proj))
            up = _ConvTranspose(w[f"decoder.blocks.{i}.1.weight"], w[f"decoder.blocks.{i}.1.bias"])
            self.blocks.append((units, up))
        self.out = _Conv(w["decoder.out.weight"], w["decoder.out.bias"])

    def decode(self, codes: np.ndarray) -> np.ndarray:
        """Normalised motion of a code sequence, decoded in one pass.

        Parameters
        ----------
        codes : np.ndarray, shape (L,), int, values in [0, codebook_size)

        Returns
        -------
        np.ndarray, shape (L · frames_per_code, in_dim), float32
        """
        codes = check_codes(codes, codebook_size=self.codebook_size)
        x = self.inp(np.ascontiguousarray(self.codebook[codes].T))  # (width, L)
        for units, up in self.blocks:
            for conv, proj in units:
                x = x + proj(_relu(conv(_relu(x))))
            x = up(x)
        return np.ascontiguousarray(self.out(x).T)
