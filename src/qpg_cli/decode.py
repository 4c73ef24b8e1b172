"""Search result → motion: the decode modes of ``qpg match --decode``, written into the output
skeleton.

``vqvae`` (the paper's decode): the VQ-VAE decoder's receptive field spans several seconds of
codes, so the whole utterance is decoded in a single call (never code by code or clip by clip,
docs/method.md §7), with a few codes of mirrored context at either end so that the clip starts
and ends as smoothly as its middle (the decoder's zero padding would make its edges twitch).
The decoded features are de-normalised, projected to rotations and written in each joint's
declared channel order into the database's skeleton template (Hips fixed, other joints at their
rest values). ``frames`` plays back the stored motion of every moving joint at the positions the
search chose (:mod:`qpg_cli.playback`); ``hybrid`` is the VQ-VAE's joints (the database's
upper body: BEAT's 15, SMPL-X's 13) with every other stored joint (fingers, say) played back.
"""

from __future__ import annotations

import json
from typing import NoReturn

import h5py
import numpy as np

from .blas import one_blas_thread
from .bvh import BvhMotion
from .constants import FEATURE_FPS, FRAMES_PER_CODE, frame_count
from .database import GestureDatabase
from .errors import DatabaseError
from .features import features_to_motion, resample_rotations
from .inertialize import (
    continuous_euler,
    ease_edge_rotations,
)
from .models.vqvae_numpy import NumpyDecoder, decoder_shapes
from .options import DecodeMode
from .playback import play_motion
from .rotations import rotation_project

#: Codes of mirrored context decoded before and after the codes of a clip, then cut away: the
#: decoder's zero padding then lies outside the clip (docs/method.md §7).
EDGE_CONTEXT_CODES = 8
#: Seconds over which every decode mode eases its clip in from rest and out to rest, so that
#: it starts and ends as smoothly as its middle (docs/method.md §7).
EDGE_SECONDS = 0.4


def load_vqvae(db: GestureDatabase) -> NumpyDecoder:
    """The decoder and codebook of the database's gesture VQ-VAE, from its plain-array weights,
    evaluated with numpy (:mod:`qpg_cli.models.vqvae_numpy`): matching never imports torch.

    Raises
    ------
    DatabaseError
        When ``/models/vqvae`` holds no valid configuration, another class, or decoder weights
        that are missing, of another shape, or not finite.
    """
    group = db.h5["models/vqvae"]

    def fail(what: str) -> NoReturn:
        raise DatabaseError(
            f"/models/vqvae {what}", path=db.path, hint="rebuild it with qpg build-db"
        )

    saved_class = group.attrs.get("class")
    if saved_class is not None and str(saved_class) != "GestureVQVAE":
        fail(f"holds a {saved_class}, expected a GestureVQVAE")
    try:
        config = json.loads(group.attrs["config"])
        if not isinstance(config, dict):
            raise TypeError("not a JSON object")
        shapes = decoder_shapes(config)
    except (KeyError, TypeError, ValueError) as exc:
        fail(f"holds an invalid model configuration ({type(exc).__name__}: {exc})")
    arrays = {}
    for name in shapes:
        dataset = group.get(name)  # the reader checked at open that weights are float32/int64
        if not isinstance(dataset, h5py.Dataset):
            fail(f"lacks the weights '{name}' (the file is truncated)")
        try:
            arrays[name] = np.asarray(dataset[()])
        except (OSError, ValueError) as exc:
            fail(f"weights '{name}' cannot be read: {exc}")
        if arrays[name].dtype != np.float32 or not np.isfinite(arrays[name]).all():
            fail(f"weights '{name}' are not finite float32 values")
    try:
        return NumpyDecoder(config, arrays)
    except ValueError as exc:
        fail(str(exc))


def decode_features(
    db: GestureDatabase, codes: np.ndarray, *, n_frames: int, model: NumpyDecoder | None = None
) -> np.ndarray:
    """De-normalised 60 fps features of a code sequence, trimmed to ``n_frames``.

    Parameters
    ----------
    codes : (L,) int
    n_frames : int
        Frames wanted at 60 fps (at most 8·L).

    Returns
    -------
    np.ndarray, shape (n_frames, F), float32
        F = 9 × the database's upper-body joints (135 for BEAT's 15).
    """
    model = model if model is not None else load_vqvae(db)
    # one BLAS thread: the same codes give the same bytes on any machine (tested)
    with one_blas_thread():
        x = model.decode(np.asarray(codes, dtype=np.int64))[:n_frames]
    return (x * db.norm_std + db.norm_mean).astype(np.float32)


def decode_motion(
    db: GestureDatabase,
    codes: np.ndarray,
    *,
    duration: float,
    fps: float = FEATURE_FPS,
    model: NumpyDecoder | None = None,
    template: BvhMotion | None = None,
    mode: DecodeMode | str,
    positions: np.ndarray | None = None,
    ease_edges: bool = True,
) -> BvhMotion:
    """Decode a search result to BVH motion of ``round(duration · fps)`` frames.

    Parameters
    ----------
    db : GestureDatabase
    codes : np.ndarray, shape (L,), int
        The gesture codes (``vqvae`` and ``hybrid``).
    duration : float
        Seconds of output.
    fps : float
        Output frame rate (resampled in rotation space from 60 fps).
    model : NumpyDecoder, optional
        The database's VQ-VAE decoder (:func:`load_vqvae`), if already loaded (``vqvae`` and
        ``hybrid``).
    template : BvhMotion, optional
        The output skeleton, e.g. a speaker's :meth:`GestureDatabase.speaker_template`;
        None: the database's :attr:`~GestureDatabase.template`.
    mode : DecodeMode or its name
        See the module docstring.
    positions : np.ndarray, shape (S,), int, optional
        Database position of every search step: needed by ``frames`` and ``hybrid``.
    ease_edges : bool
        Ease the clip in from rest and out to rest over :data:`EDGE_SECONDS` at either end;
        False: ``frames`` gives a contiguous run's stored frames up to its edges.

    Returns
    -------
    BvhMotion
    """
    mode = DecodeMode(mode)
    template = template if template is not None else db.template
    if mode.plays_frames and positions is None:
        raise ValueError(f"--decode {mode} plays database frames: give the steps' positions")
    edges = EDGE_SECONDS if ease_edges else 0.0
    motion = None
    if mode.needs_vqvae:
        motion = _decode_vqvae(
            db, codes, duration=duration, fps=fps, model=model, template=template, edges=edges
        )
    if mode.plays_frames:
        played = mode.played_joints(db.motion_joints, decoded=db.upper_body_joints)
        motion = play_motion(
            db,
            positions,
            duration=duration,
            fps=fps,
            template=template,
            base=motion,
            joints=None if motion is None else played,
            edge_seconds=edges,
        )
    return motion


def _decode_vqvae(
    db: GestureDatabase,
    codes: np.ndarray,
    *,
    duration: float,
    fps: float,
    model: NumpyDecoder | None,
    template: BvhMotion,
    edges: float,
) -> BvhMotion:
    """The VQ-VAE's decode of ``codes`` (the database's upper-body joints; the rest at rest),
    eased in and out over ``edges`` seconds."""
    joints = db.upper_body_joints
    n_out = frame_count(duration, fps)
    n60 = frame_count(duration)
    codes = np.asarray(codes, dtype=np.int64)
    context = EDGE_CONTEXT_CODES
    padded = np.pad(codes, context, mode="reflect" if len(codes) > 1 else "edge")
    feats = decode_features(db, padded, n_frames=FRAMES_PER_CODE * len(padded), model=model)
    feats = feats[FRAMES_PER_CODE * context : FRAMES_PER_CODE * context + n60]
    moved, eased = ease_edge_rotations(
        len(feats),
        window=edges * FEATURE_FPS,
        matrices_at=lambda rows: rotation_project(
            feats[rows].reshape(-1, len(joints), 3, 3).astype(np.float64)
        ),
    )
    if len(moved):
        feats[moved] = eased.reshape(len(moved), -1).astype(np.float32)
    if fps != FEATURE_FPS:
        rot = rotation_project(feats.reshape(-1, len(joints), 3, 3).astype(np.float64))
        rot = resample_rotations(rot, src_fps=FEATURE_FPS, dst_fps=fps)
        feats = rot.reshape(len(rot), 9 * len(joints)).astype(np.float32)
    if len(feats) < n_out:  # resampling rounding: hold the last pose
        feats = np.concatenate([feats, np.repeat(feats[-1:], n_out - len(feats), axis=0)])
    compat = bool(db.config.get("compat_euler", False))
    motion = features_to_motion(
        feats[:n_out], template=template, fps=fps, compat_euler=compat, joints=joints
    )
    # Euler angles continuous in time (no ±180° jumps where the rotation moves smoothly)
    skeleton = motion.skeleton
    columns = np.concatenate([skeleton.rotation_columns(name) for name in joints])
    values = np.array(motion.values, dtype=np.float32)
    angles = values[:, columns].reshape(len(values), len(joints), 3)
    values[:, columns] = continuous_euler(angles).reshape(len(values), -1).astype(np.float32)
    return motion.with_values(values)
