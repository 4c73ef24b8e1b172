"""BEAT2 motion files (``smplxflame_30/<id>.npz``): a validating reader and an exact writer.

The dataset's files hold seven keys (checked on the real take ``2_scott_0_1_1``):

=====================  =================  ==================================================
key                    shape, dtype       meaning
=====================  =================  ==================================================
``betas``              (300,) float32     body shape of the neutral 2020 model
``poses``              (T, 165) float32   55 joints × axis-angle (radians), SMPL-X order
``expressions``        (T, 100) float64   face expression coefficients
``trans``              (T, 3) float64     root translation, metres, y up (not centred)
``model``              () <U9             ``'smplx2020'``
``gender``             () <U7             ``'neutral'``
``mocap_frame_rate``   () int32           ``30``
=====================  =================  ==================================================

The reader needs ``poses``, ``trans``, ``betas`` and ``mocap_frame_rate``; ``expressions``,
``model`` and ``gender`` are checked when present. Every problem is one
:class:`~qpg_cli.errors.Beat2Error` naming the file and what is wrong, as the BVH reader does. The
writer writes all seven keys with exactly these dtypes, in this order, uncompressed as the dataset
is, and through :func:`~qpg_cli.atomic.atomic_path`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..errors import Beat2Error
from ..features import fps_round
from .joints import NUM_JOINTS
from .npzfile import NpzReader

#: BEAT2's motion frame rate.
BEAT2_FPS = 30
#: Length of BEAT2's ``betas``.
BETAS_SIZE = 300
#: Length of BEAT2's ``expressions`` rows.
EXPRESSIONS_SIZE = 100
#: Values per ``poses`` row: 55 joints × 3.
POSE_SIZE = 3 * NUM_JOINTS
#: The ``model`` and ``gender`` strings of the dataset's files.
MODEL_NAME = "smplx2020"
GENDER = "neutral"

_REQUIRED = ("poses", "trans", "betas", "mocap_frame_rate")
_WHAT = "a BEAT2 motion file (SMPL-X npz with poses, trans, betas, mocap_frame_rate)"


@dataclass(frozen=True)
class Beat2Motion:
    """One BEAT2 take's motion, at :data:`BEAT2_FPS`.

    Attributes
    ----------
    poses : np.ndarray, shape (T, 165), float32
        Axis-angle rotation of each of the 55 SMPL-X joints relative to its parent.
    trans : np.ndarray, shape (T, 3), float64
        Root translation in metres (the pelvis sits at ``trans + J_pelvis(betas)``).
    betas : np.ndarray, shape (N,), float32
        Body shape coefficients (300 in the dataset).
    expressions : np.ndarray, shape (T, E), float64, or None
        Face expression coefficients (None: zeros are written).
    model, gender : str
        As stored (``'smplx2020'``, ``'neutral'``).
    """

    poses: np.ndarray
    trans: np.ndarray
    betas: np.ndarray
    expressions: np.ndarray | None = None
    model: str = MODEL_NAME
    gender: str = GENDER

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    @property
    def duration(self) -> float:
        """Seconds: frames / 30."""
        return self.num_frames / BEAT2_FPS

    def rotations(self) -> np.ndarray:
        """``poses`` as (T, 55, 3) float64 axis-angle vectors."""
        return np.asarray(self.poses, dtype=np.float64).reshape(self.num_frames, NUM_JOINTS, 3)


def _fail(path: Path, message: str, hint: str | None = None) -> Beat2Error:
    return Beat2Error(message, path=path, hint=hint)


def _check_float(reader: NpzReader, key: str, shape: tuple[int | None, ...]) -> tuple[int, ...]:
    """The header of array ``key``, checked for a floating dtype and the shape (None: any
    size)."""
    got, dtype = reader.header(key)
    want = "(" + ", ".join("T" if s is None else str(s) for s in shape) + ")"
    if len(got) != len(shape) or any(
        s is not None and g != s for g, s in zip(got, shape, strict=True)
    ):
        raise _fail(reader.path, f"{key} has shape {got}, expected {want}")
    if dtype.kind != "f":
        raise _fail(reader.path, f"{key} is {dtype}, expected floating point numbers")
    return got


def _finite(reader: NpzReader, key: str) -> np.ndarray:
    """Array ``key``, checked for finite values."""
    a = reader.array(key)
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        where = f"frame {bad[0]}" if a.ndim == 2 else f"index {bad[0]}"
        raise _fail(reader.path, f"{key} holds a non-finite value ({where})")
    return a


def _check_string(reader: NpzReader, key: str) -> bool:
    """Whether the file has string ``key``; an error when it is not one string."""
    if key not in reader.keys:
        return False
    shape, dtype = reader.header(key)
    if dtype.kind not in "US" or shape != ():
        raise _fail(reader.path, f"{key} is {dtype} of shape {shape}, expected one string")
    return True


def _string(reader: NpzReader, key: str) -> str:
    value = reader.array(key)[()]
    return value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)


def _check_layout(reader: NpzReader) -> int:
    """Every check that needs no motion data (keys, shapes, dtypes, the frame rate); the number
    of frames."""
    path = reader.path
    missing = [k for k in _REQUIRED if k not in reader.keys]
    if missing:
        found = ", ".join(sorted(reader.keys)) or "nothing"
        raise _fail(
            path, f"lacks {', '.join(missing)} (it holds {found}), so it is not a BEAT2 motion file"
        )
    shape, dtype = reader.header("mocap_frame_rate")
    if shape not in ((), (1,)) or dtype.kind not in "iuf":
        raise _fail(path, f"mocap_frame_rate is {dtype} of shape {shape}, expected one number")
    rate = reader.array("mocap_frame_rate").reshape(-1)[0]
    if not (np.isfinite(rate) and fps_round(float(rate)) == BEAT2_FPS):
        raise _fail(
            path,
            f"is at {float(rate):g} fps; BEAT2 motion is {BEAT2_FPS} fps",
            hint="resample it to 30 fps first",
        )
    frames = _check_float(reader, "poses", (None, POSE_SIZE))[0]
    if frames == 0:
        raise _fail(path, "has no motion frame (poses is empty)")
    _check_float(reader, "trans", (frames, 3))
    if _check_float(reader, "betas", (None,))[0] == 0:
        raise _fail(path, "betas is empty, expected the body shape (300 numbers)")
    if "expressions" in reader.keys:
        _check_float(reader, "expressions", (frames, None))
    for key in ("model", "gender"):
        _check_string(reader, key)
    return frames


def beat2_frames(path: str | os.PathLike[str]) -> int:
    """The number of frames of a BEAT2 motion file, from its headers: every check of
    :func:`read_beat2_npz` but the finite values, without reading the motion (fast).

    Raises
    ------
    Beat2Error
        As :func:`read_beat2_npz`.
    """
    with NpzReader(path, error=Beat2Error, what=_WHAT) as reader:
        return _check_layout(reader)


def read_beat2_betas(path: str | os.PathLike[str]) -> np.ndarray:
    """The body shape of a BEAT2 motion file, after every check of :func:`beat2_frames`, without
    reading the motion (fast).

    Returns
    -------
    np.ndarray, shape (N,), float32
        As stored (300 in the dataset), checked to be finite.

    Raises
    ------
    Beat2Error
        As :func:`read_beat2_npz`.
    """
    with NpzReader(path, error=Beat2Error, what=_WHAT) as reader:
        _check_layout(reader)
        return _finite(reader, "betas").astype(np.float32, copy=False)


def read_beat2_npz(path: str | os.PathLike[str]) -> Beat2Motion:
    """Read and validate a BEAT2 motion file.

    Parameters
    ----------
    path : str or PathLike

    Returns
    -------
    Beat2Motion
        ``poses`` float32, ``trans`` float64, ``betas`` float32, ``expressions`` float64 (or None
        when the file has none), as the dataset stores them.

    Raises
    ------
    Beat2Error
        One line naming the file: not an npz, a missing key, a wrong shape or dtype, a non-finite
        value, a frame rate other than 30 fps, or an object array (never unpickled).
    """
    path = Path(path)
    with NpzReader(path, error=Beat2Error, what=_WHAT) as reader:
        _check_layout(reader)
        poses, trans, betas = (_finite(reader, k) for k in ("poses", "trans", "betas"))
        has = reader.keys
        expressions = _finite(reader, "expressions") if "expressions" in has else None
        model = _string(reader, "model") if "model" in has else MODEL_NAME
        gender = _string(reader, "gender") if "gender" in has else GENDER
    return Beat2Motion(
        poses=poses.astype(np.float32, copy=False),
        trans=trans.astype(np.float64, copy=False),
        betas=betas.astype(np.float32, copy=False),
        expressions=None if expressions is None else expressions.astype(np.float64, copy=False),
        model=model,
        gender=gender,
    )


def beat2_arrays(motion: Beat2Motion) -> dict[str, np.ndarray]:
    """The seven arrays of a BEAT2 file, in the dataset's order and dtypes.

    ``betas`` is padded with zeros (or cut) to 300; missing ``expressions`` are zeros (T, 100).
    """
    frames = motion.num_frames
    poses = np.asarray(motion.poses, dtype=np.float32)
    trans = np.asarray(motion.trans, dtype=np.float64)
    if poses.shape != (frames, POSE_SIZE) or trans.shape != (frames, 3):
        raise ValueError(f"poses {poses.shape} and trans {trans.shape} do not match")
    betas = np.zeros(BETAS_SIZE, dtype=np.float32)
    given = np.asarray(motion.betas, dtype=np.float32).reshape(-1)[:BETAS_SIZE]
    betas[: given.size] = given
    if motion.expressions is None:
        expressions = np.zeros((frames, EXPRESSIONS_SIZE), dtype=np.float64)
    else:
        expressions = np.asarray(motion.expressions, dtype=np.float64)
        if expressions.ndim != 2 or expressions.shape[0] != frames:
            raise ValueError(f"expressions {expressions.shape} do not match {frames} frames")
    return {
        "betas": betas,
        "poses": poses,
        "expressions": expressions,
        "trans": trans,
        "model": np.array(motion.model),
        "gender": np.array(motion.gender),
        "mocap_frame_rate": np.array(BEAT2_FPS, dtype=np.int32),
    }


def write_beat2_npz(path: str | os.PathLike[str], motion: Beat2Motion) -> Path:
    """Write ``motion`` as a BEAT2 npz atomically (temporary name, then rename).

    The file has the dataset's seven keys, dtypes and key order (:func:`beat2_arrays`),
    uncompressed. Returns the path written.
    """
    arrays = beat2_arrays(motion)
    path = Path(path)
    # an open file, not a name: np.savez would add ".npz" to the temporary name
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    return path
