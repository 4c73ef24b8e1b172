"""The FGD feature extractor: a motion autoencoder trained on ground-truth motion.

It is trained on the database's training motion (GENEA 2022's recipe, fixed seed, one thread)
and stored with its z-score statistics and the joints' mean speeds as plain HDF5 arrays (nothing
pickled), e.g. ``OUT/fgd_extractor.h5``; it is reused while its training data and parameters
match (docs/metrics.md §3).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..atomic import atomic_path, check_writable
from ..constants import UPPER_BODY_JOINTS
from ..errors import DatabaseError, InputError
from ..metrics import clip_windows, joint_mean_speed, pose_stats
from ..models.motion_ae import MotionAE, embed_windows, train_motion_ae
from ..models.training import torch_threads
from ..models.weights import load_module, save_module
from .motion import Motion, train_positions
from .params import ScoreParams
from .plan import EvalPlan

log = logging.getLogger("qpg")

EXTRACTOR_FORMAT = "qpg-fgd-extractor"
EXTRACTOR_VERSION = 1


def extractor_params(params: ScoreParams, *, joints: Sequence[str]) -> dict:
    """What the FGD extractor of positions of ``joints`` depends on: a stored extractor is
    reused only if equal."""
    return {
        "joints": list(joints),
        "fps": params.fps,
        "clip_length": params.clip_length,
        "train_stride": params.fgd_train_stride or params.clip_stride,
        "min_std": params.min_std,
        "epochs": params.fgd_epochs,
        "batch_size": params.fgd_batch,
        "lr": params.fgd_lr,
        "latent": params.fgd_latent,
        "seed": params.seed,
    }


@dataclass
class FgdExtractor:
    """The FGD feature space: a trained motion autoencoder and its z-score statistics.

    Attributes
    ----------
    model : MotionAE
    mean, std : ndarray, shape (3·J,)
        z-score of the clips (training motion, ``std`` floored at ``min_std``).
    mean_speed : ndarray, shape (J,)
        Per-joint mean speed of the training motion (cm/s), BeatAlign's normaliser.
    params : dict
        :func:`extractor_params` it was trained with.
    fingerprint : str
        Of its training data (the database fingerprint, or a hash of the reference motion).
    source : str
        Its training data in words.
    n_clips : int
        Training clips.
    loss : float
        Final training loss.
    """

    model: object
    mean: np.ndarray
    std: np.ndarray
    mean_speed: np.ndarray
    params: dict
    fingerprint: str
    source: str
    n_clips: int
    loss: float

    def embed(self, clips: np.ndarray) -> np.ndarray:
        """Features ``(N, latent)`` of z-scored flattened clips ``(N, L·D)``."""
        length = int(self.params["clip_length"])
        return embed_windows(self.model, clips.reshape(len(clips), length, -1))


def train_extractor(
    positions: Sequence[np.ndarray],
    *,
    params: ScoreParams,
    fingerprint: str,
    source: str,
    joints: Sequence[str] = UPPER_BODY_JOINTS,
) -> FgdExtractor:
    """Train the FGD autoencoder on ground-truth motion (GENEA 2022 recipe, fixed seed).

    Parameters
    ----------
    positions : sequence of ndarray, each (T_i, J, 3)
        Training motion in cm at ``params.fps``.
    params : ScoreParams
    fingerprint, source : str
        Recorded with the extractor (see :class:`FgdExtractor`).
    joints : sequence of str
        The J joints, in order (default BEAT's 15 upper-body joints).

    Returns
    -------
    FgdExtractor
    """
    p = extractor_params(params, joints=joints)
    mean, std = pose_stats(positions, min_std=params.min_std)
    clips = clip_windows(
        positions, length=params.clip_length, stride=p["train_stride"], mean=mean, std=std
    )
    if len(clips) < 2:
        raise InputError(
            f"the FGD extractor's training motion gives {len(clips)} clip(s) of "
            f"{params.clip_length} frames; it needs at least 2",
            hint="use more training motion or a shorter --clip-length",
        )
    with torch_threads(1, flush_denormal=True):
        model, history = train_motion_ae(
            clips.reshape(len(clips), params.clip_length, -1).astype(np.float32),
            epochs=params.fgd_epochs,
            batch_size=params.fgd_batch,
            lr=params.fgd_lr,
            seed=params.seed,
            latent=params.fgd_latent,
        )
    return FgdExtractor(
        model=model,
        mean=mean,
        std=std,
        mean_speed=joint_mean_speed(positions, fps=params.fps),
        params=p,
        fingerprint=fingerprint,
        source=source,
        n_clips=len(clips),
        loss=float(history["loss"][-1]),
    )


def save_extractor(path: str | os.PathLike[str], extractor: FgdExtractor) -> Path:
    """Write an extractor as plain HDF5 arrays (weights included; nothing pickled), atomically."""
    path = check_writable(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w", track_order=True) as h5:
        h5.attrs["format"] = EXTRACTOR_FORMAT
        h5.attrs["format_version"] = EXTRACTOR_VERSION
        h5.attrs["qpg_version"] = __version__
        h5.attrs["params"] = json.dumps(extractor.params, sort_keys=True)
        h5.attrs["fingerprint"] = extractor.fingerprint
        h5.attrs["source"] = extractor.source
        h5.attrs["n_clips"] = int(extractor.n_clips)
        h5.attrs["loss"] = float(extractor.loss)
        for name in ("mean", "std", "mean_speed"):
            h5.create_dataset(name, data=np.asarray(getattr(extractor, name)), track_times=False)
        save_module(h5.create_group("model"), extractor.model, config=extractor.model.config)
    return path


def load_extractor(path: str | os.PathLike[str]) -> FgdExtractor:
    """Read an extractor written by :func:`save_extractor`.

    Raises
    ------
    InputError
        If the file is not an extractor (or is damaged).
    """
    path = Path(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError:
        raise InputError(
            "cannot be opened as an FGD extractor (HDF5)", path=path, hint="delete it to retrain"
        ) from None
    with h5:
        if h5.attrs.get("format") != EXTRACTOR_FORMAT:
            raise InputError("is not an FGD extractor", path=path, hint="delete it to retrain")
        try:
            model = load_module(h5["model"], MotionAE)
            return FgdExtractor(
                model=model,
                mean=h5["mean"][()].astype(np.float64),
                std=h5["std"][()].astype(np.float64),
                mean_speed=h5["mean_speed"][()].astype(np.float64),
                params=json.loads(h5.attrs["params"]),
                fingerprint=str(h5.attrs["fingerprint"]),
                source=str(h5.attrs["source"]),
                n_clips=int(h5.attrs["n_clips"]),
                loss=float(h5.attrs["loss"]),
            )
        except (KeyError, ValueError, DatabaseError) as exc:
            raise InputError(
                f"is a damaged FGD extractor ({exc})", path=path, hint="delete it to retrain"
            ) from None


def _positions_hash(positions: Iterable[np.ndarray]) -> str:
    h = hashlib.sha256()
    for p in positions:
        h.update(np.ascontiguousarray(p, dtype=np.float64).tobytes())
    return "reference:" + h.hexdigest()[:16]


def get_extractor(
    path: Path | None,
    *,
    params: ScoreParams,
    plan: EvalPlan | None,
    reference: dict[str, Motion],
    joints: Sequence[str],
) -> FgdExtractor:
    """The extractor stored at ``path`` if it fits, else one trained now (and stored there).

    With a plan it is trained on the database's training takes; without one, on the reference
    motion itself (and says so). ``joints`` are the scored joints (the reference's layout).
    """
    wanted = extractor_params(params, joints=joints)
    if plan is not None:
        fingerprint = plan.fingerprint
        source = f"the {len(plan.train)} training takes of {Path(plan.database).name}"
    else:
        fingerprint = _positions_hash(m.positions for m in reference.values())
        source = "the reference folder itself (no training set given: score with --plan)"
    if path is not None and path.is_file():
        ex = load_extractor(path)
        if ex.params == wanted and ex.fingerprint == fingerprint:
            log.info("FGD extractor %s reused (%s)", path, ex.source)
            return ex
        log.info("FGD extractor %s is for other data or parameters: training a new one", path)
    if plan is not None:
        if not plan.train:
            raise InputError(
                "the database has no training takes to train the FGD extractor on",
                path=plan.path,
            )
        log.info("reading the %d training takes for the FGD extractor", len(plan.train))
        train = train_positions(plan, fps=params.fps, joints=joints)
    else:
        log.warning("no training set given: the FGD extractor is trained on the reference")
        train = [m.positions for m in reference.values()]
    log.info("training the FGD extractor (%d epochs)", params.fgd_epochs)
    ex = train_extractor(
        train, params=params, fingerprint=fingerprint, source=source, joints=joints
    )
    if path is not None:
        save_extractor(path, ex)
    return ex
