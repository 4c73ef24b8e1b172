"""Learned motion models: the gesture VQ-VAE, the phase autoencoder, and their HDF5 weights.

- :mod:`.vqvae`: motion ↔ integer codes (8 frames per code), training, whole-take encoding and
  one-pass decoding, per-code signatures;
- :mod:`.pae`: per-frame phase, frequency, amplitude and offset of motion;
- :mod:`.weights`: every parameter and buffer as a plain array in an HDF5 group;
- :mod:`.stroke_tokens`: the default audio tokenizer, a prosody classifier taught by the
  corpus's hand strokes;
- :mod:`.audio_tokens`: audio frame features, the k-means tokenizer and the per-code token
  windows;
- :mod:`.motion_ae`: the FGD feature extractor.

Import the submodules themselves: this package imports nothing, so that code needing only the
token windows (the search) does not load torch.
"""
