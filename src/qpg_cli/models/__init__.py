"""Learned motion models: the gesture VQ-VAE, the phase autoencoder, and their HDF5 weights.

- :mod:`.vqvae`: motion ↔ integer codes (8 frames per code), training, whole-take encoding and
  one-pass decoding, per-code signatures;
- :mod:`.pae`: per-frame phase, frequency, amplitude and offset of motion;
- :mod:`.weights`: every parameter and buffer as a plain array in an HDF5 group.
"""

from .pae import (
    LOSS_SCALE,
    PhaseAutoencoder,
    SpectralConv1d,
    compute_phase,
    pae_macs_per_frame,
    train_pae,
    velocity_windows,
)
from .vqvae import (
    Decoder,
    EMACodebook,
    Encoder,
    GestureVQVAE,
    ResStack,
    code_signatures,
    decode_codes,
    encode_sequence,
    evaluate_vqvae,
    make_windows,
    rotation_error,
    train_vqvae,
)
from .weights import load_module, save_module

__all__ = [
    "LOSS_SCALE",
    "Decoder",
    "EMACodebook",
    "Encoder",
    "GestureVQVAE",
    "PhaseAutoencoder",
    "ResStack",
    "SpectralConv1d",
    "code_signatures",
    "compute_phase",
    "decode_codes",
    "encode_sequence",
    "evaluate_vqvae",
    "load_module",
    "make_windows",
    "pae_macs_per_frame",
    "rotation_error",
    "save_module",
    "train_pae",
    "train_vqvae",
    "velocity_windows",
]
