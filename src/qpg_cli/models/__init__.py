"""Learned motion models: the gesture VQ-VAE, the phase autoencoder, and their HDF5 weights.

- :mod:`.vqvae`: motion ↔ integer codes (8 frames per code), training, whole-take encoding and
  one-pass decoding, per-code signatures;
- :mod:`.pae`: per-frame phase, frequency, amplitude and offset of motion;
- :mod:`.weights`: every parameter and buffer as a plain array in an HDF5 group;
- :mod:`.audio_tokens`, :mod:`.motion_ae`: the audio tokenizer and the FGD feature extractor.

Import the submodules themselves: this package imports nothing, so that code needing only the
audio tokenizer (the search, ``qpg match``'s start-up) does not load torch.
"""
