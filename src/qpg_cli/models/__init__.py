"""Learned motion models (torch): the gesture VQ-VAE, the phase autoencoder, the FGD extractor.

- :mod:`.vqvae`: motion ↔ integer codes (8 frames per code), training, whole-take encoding and
  one-pass decoding, per-code signatures;
- :mod:`.pae`: per-frame phase, frequency, amplitude and offset of motion;
- :mod:`.motion_ae`: the FGD feature extractor;
- :mod:`.training`: the epoch loop the trainers share (shuffled batches, best-epoch pick);
- :mod:`.weights`: every parameter and buffer as a plain array in an HDF5 group.

The audio tokenizers are in :mod:`qpg_cli.tokens`. Import the submodules themselves.
"""
