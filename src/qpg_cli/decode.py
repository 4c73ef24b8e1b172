"""Codes → motion: decode a code sequence in one pass and write it into the output skeleton.

The VQ-VAE decoder's receptive field spans several seconds of codes, so the whole utterance is
decoded in a single call (never code by code or clip by clip, docs/method.md §7). The decoded
features are de-normalised, projected to rotations and written in each joint's declared channel
order into the database's skeleton template (Hips fixed, other joints at their rest values).
"""

from __future__ import annotations

import numpy as np

from .bvh import BvhMotion
from .database import GestureDatabase
from .features import FEATURE_FPS, features_to_motion, resample_rotations
from .models.training import torch_threads
from .models.vqvae import GestureVQVAE, decode_codes
from .models.weights import load_module
from .rotations import rotation_project


def load_vqvae(db: GestureDatabase) -> GestureVQVAE:
    """The database's gesture VQ-VAE, in eval mode, from its plain-array weights."""
    return load_module(db.h5["models/vqvae"], GestureVQVAE).eval()


def decode_features(
    db: GestureDatabase, codes: np.ndarray, *, n_frames: int, model: GestureVQVAE | None = None
) -> np.ndarray:
    """De-normalised 60 fps features of a code sequence, trimmed to ``n_frames``.

    Parameters
    ----------
    codes : (L,) int
    n_frames : int
        Frames wanted at 60 fps (at most 8·L).

    Returns
    -------
    np.ndarray, shape (n_frames, 135), float32
    """
    model = model if model is not None else load_vqvae(db)
    # one thread: the same codes give the same bytes on any machine (tested)
    with torch_threads(1):
        x = decode_codes(model, np.asarray(codes, dtype=np.int64))[:n_frames]
    return (x * db.norm_std + db.norm_mean).astype(np.float32)


def decode_motion(
    db: GestureDatabase,
    codes: np.ndarray,
    *,
    duration: float,
    fps: float = FEATURE_FPS,
    model: GestureVQVAE | None = None,
    template: BvhMotion | None = None,
) -> BvhMotion:
    """Decode codes to BVH motion of ``round(duration · fps)`` frames on the database skeleton
    (``template``, e.g. a speaker's :meth:`GestureDatabase.speaker_template`; None: the database's
    :attr:`~GestureDatabase.template`)."""
    n_out = max(1, int(round(duration * fps)))
    n60 = max(1, int(round(duration * FEATURE_FPS)))
    feats = decode_features(db, codes, n_frames=n60, model=model)
    if fps != FEATURE_FPS:
        rot = rotation_project(feats.reshape(-1, 15, 3, 3).astype(np.float64))
        rot = resample_rotations(rot, src_fps=FEATURE_FPS, dst_fps=fps)
        feats = rot.reshape(len(rot), 135).astype(np.float32)
    if len(feats) < n_out:  # resampling rounding: hold the last pose
        feats = np.concatenate([feats, np.repeat(feats[-1:], n_out - len(feats), axis=0)])
    compat = bool(db.config.get("compat_euler", False))
    template = template if template is not None else db.template
    return features_to_motion(feats[:n_out], template=template, fps=fps, compat_euler=compat)
