"""Motion representation: BVH motion <-> upper-body rotation-matrix features.

A feature frame holds the local rotation matrices of the upper-body joints, by default BEAT's 15
of :data:`UPPER_BODY_JOINTS` (135 values; a database's own are its
:class:`~qpg_cli.layout.BodyLayout`'s, e.g. SMPL-X's 13), each flattened row-major (``r00 r01
r02 r10 … r22``), joint-major, at :data:`FEATURE_FPS` frames per second. The Hips (root) is not
part of it: the gestures are hip-centric.

Matrices are built from each joint's *declared* channel order (``Xrotation Yrotation Zrotation``
gives R = Rx · Ry · Rz). The reference implementation instead reads every joint's three rotation
columns, in file order, as ``"ZXY"`` angles, which on BEAT files (declared XYZ) yields matrices
about permuted axes; ``compat_euler=True`` reproduces that reading, for bit-compatibility with
statistics or checkpoints computed that way only.

This module knows files only through :class:`~qpg_cli.bvh.BvhMotion` objects.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence

import numpy as np

from .bvh import BvhMotion, Skeleton
from .constants import FEATURE_FPS, UPPER_BODY_JOINTS
from .errors import BvhError
from .kinematics import forward_kinematics
from .layout import HAND_JOINTS, mirror_name
from .rotations import (
    EULER_ORDERS,
    elementary_matrix,
    euler_to_matrix,
    matrix_to_euler,
    rotation_lerp,
    rotation_project,
)

# The reference's reading of a joint's three rotation columns (file order), see the module doc.
_COMPAT_ORDER = "ZXY"

# Conjugation R -> S R S with S = diag(-1, 1, 1) flips the sign of entries (a, b) with s_a s_b = -1.
_MIRROR_SIGNS = np.outer([-1.0, 1.0, 1.0], [-1.0, 1.0, 1.0])
# Under the compat reading of an XYZ-declared file the file's X, Y, Z angles act about the Z, X, Y
# axes of the matrix, so the same mirror (file Y and Z angles negated) is a conjugation by
# diag(1, 1, -1).
_MIRROR_SIGNS_COMPAT = np.outer([1.0, 1.0, -1.0], [1.0, 1.0, -1.0])

# Relative tolerance for treating a frame rate, or a ratio of frame rates, as an integer. BEAT
# writes "Frame Time: 0.008333", i.e. 120.005 fps (4e-5 off), for 120 fps; a frame time written
# with 6 decimals is at most 1.2e-4 off even at 240 fps. 0.05 % covers that while keeping the NTSC
# rates 30000/1001 and 24000/1001 (0.0999 % off) apart from 30 and 24 fps, whose rounding would
# drift by 2 frames a minute against the audio.
_FPS_TOLERANCE = 5e-4


def fps_round(fps: float) -> float:
    """A frame rate, rounded to the nearest integer when within 0.05 % of it.

    Parameters
    ----------
    fps : float
        Frames per second, e.g. ``1 / 0.008333 = 120.0048``.

    Returns
    -------
    float
        e.g. ``120.0``; rates not close to an integer are returned unchanged.
    """
    fps = float(fps)
    nearest = round(fps)
    if nearest >= 1 and abs(fps - nearest) <= _FPS_TOLERANCE * nearest:
        return float(nearest)
    return fps


def motion_fps(motion: BvhMotion) -> float:
    """The frame rate of a motion: ``1 / frame_time``, rounded as in :func:`fps_round`."""
    return fps_round(1.0 / motion.frame_time)


def _joints_find(
    skeleton: Skeleton,
    names: Sequence[str],
    *,
    what: str,
    path: str | os.PathLike[str] | None,
) -> list[int]:
    """Indices of ``names`` in ``skeleton``; a BvhError naming every missing joint otherwise."""
    present = {n: i for i, n in enumerate(skeleton.names)}
    missing = [n for n in names if n not in present]
    if missing:
        raise BvhError(
            f"lacks joint(s) needed for {what}: {', '.join(missing)}",
            path=path,
            hint="use a BEAT-style skeleton with these joint names",
        )
    return [present[n] for n in names]


def _joint_rotations(
    motion: BvhMotion, indices: Sequence[int], *, compat_euler: bool
) -> np.ndarray:
    """Local rotation matrices (T, len(indices), 3, 3) of the given joints, float64."""
    skel = motion.skeleton
    values = np.asarray(motion.values, dtype=np.float64)
    out = np.empty((values.shape[0], len(indices), 3, 3), dtype=np.float64)
    by_order: dict[str, list[tuple[int, np.ndarray]]] = {}
    for slot, j in enumerate(indices):
        joint = skel.joints[j]
        cols = skel.rotation_columns(joint.name)
        order = joint.rotation_order
        if compat_euler and len(cols) == 3:
            order = _COMPAT_ORDER
        if order in EULER_ORDERS:
            by_order.setdefault(order, []).append((slot, cols))
        else:
            # Fewer than three, or repeated, rotation channels: compose them one by one.
            mat = np.broadcast_to(np.eye(3), (values.shape[0], 3, 3)).copy()
            for axis, col in zip(order, cols, strict=True):
                mat = mat @ elementary_matrix(values[:, col], axis)
            out[:, slot] = mat
    # One vectorised call per distinct order (BEAT and ZEGGS use one order for every joint).
    for order, items in by_order.items():
        slots = [s for s, _ in items]
        cols = np.stack([c for _, c in items])  # (n, 3)
        out[:, slots] = euler_to_matrix(values[:, cols], order)
    return out


def local_rotations(
    motion: BvhMotion, *, compat_euler: bool = False, joints: Sequence[int] | None = None
) -> np.ndarray:
    """Local rotation matrices of every joint, from each joint's declared channel order.

    Parameters
    ----------
    motion : BvhMotion
    joints : sequence of int, optional
        Only these joints (indices into the skeleton), in this order; J is then their count.
    compat_euler : bool
        Read each joint's three rotation columns, in file order, as ``"ZXY"`` angles, as the
        reference implementation does (not the true rotations unless the file declares ZXY).
        Joints without exactly three rotation channels are read correctly either way.

    Returns
    -------
    np.ndarray, shape (T, J, 3, 3), float64
        Identity for a joint without rotation channels.
    """
    if joints is None:
        joints = range(len(motion.skeleton.joints))
    return _joint_rotations(motion, joints, compat_euler=compat_euler)


def resample_plan(
    n: int, *, src_fps: float, dst_fps: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source frames (i0, i1) and weights w so that output frame t = (1 - w) x[i0] + w x[i1]:
    the one frame plan of every resampling (:func:`resample_rotations`; the build's playback
    motion keeps the same source frames as the features)."""
    if not (src_fps > 0 and dst_fps > 0):
        raise ValueError(f"frame rates must be positive, got {src_fps} and {dst_fps}")
    ratio = src_fps / dst_fps
    step = round(ratio)
    if step >= 1 and abs(ratio - step) <= _FPS_TOLERANCE * ratio:
        i0 = np.arange(0, n, step, dtype=np.int64)
        return i0, i0, np.zeros(i0.shape)
    # Every target time i / dst_fps inside the source duration [0, n / src_fps).
    n_out = max(0, math.ceil(n / ratio - 1e-9))
    u = np.arange(n_out, dtype=np.float64) * ratio
    i0 = np.minimum(np.floor(u).astype(np.int64), max(n - 1, 0))
    w = np.clip(u - i0, 0.0, 1.0)
    i1 = np.minimum(i0 + 1, max(n - 1, 0))
    w[i1 == i0] = 0.0  # past the last source frame: hold it
    return i0, i1, w


def resample_rotations(rotations: np.ndarray, *, src_fps: float, dst_fps: float) -> np.ndarray:
    """Resample rotation matrices in time.

    When ``src_fps / dst_fps`` is an integer r (within 0.05 %), frames 0, r, 2r, … are kept:
    ``ceil(T / r)`` frames. Unlike pymo's downsampler (used by the reference), the last frame is
    not dropped, so 957 frames at 120 fps give 479 at 60 fps, not 478.

    Otherwise (upsampling, or a non-integer ratio) each output frame i is taken at time
    ``i / dst_fps`` for every such time inside the source duration ``[0, T / src_fps)``, i.e.
    ``T' = ceil(T · dst_fps / src_fps)`` frames (exactly ``2T`` for 30 -> 60 fps), interpolated
    linearly between the two nearest source frames in matrix space and projected back onto the
    rotations: the nearest rotation of the mix, in closed form
    (:func:`~qpg_cli.rotations.rotation_lerp`; docs/history.md §11). Times past the last source
    frame hold it.

    Parameters
    ----------
    rotations : np.ndarray, shape (T, J, 3, 3)
    src_fps, dst_fps : float
        Source and target frame rates.

    Returns
    -------
    np.ndarray, shape (T', J, 3, 3), float64
    """
    rot = np.asarray(rotations, dtype=np.float64)
    if rot.ndim != 4 or rot.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must have shape (T, J, 3, 3), got {rot.shape}")
    i0, i1, w = resample_plan(rot.shape[0], src_fps=src_fps, dst_fps=dst_fps)
    out = rot[i0]
    mixed = w > 0
    if np.any(mixed):
        wm = np.broadcast_to(w[mixed][:, None], (int(mixed.sum()), rot.shape[1]))
        out[mixed] = rotation_lerp(rot[i0[mixed]], rot[i1[mixed]], wm)
    return out


def resample_linear(x: np.ndarray, *, src_fps: float, dst_fps: float) -> np.ndarray:
    """Resample (T, ...) values with the same frame plan as :func:`resample_rotations`."""
    i0, i1, w = resample_plan(x.shape[0], src_fps=src_fps, dst_fps=dst_fps)
    w = w.reshape((-1,) + (1,) * (x.ndim - 1))
    return (1.0 - w) * x[i0] + w * x[i1]


def joint_positions(
    motion: BvhMotion,
    *,
    joints: Sequence[str] = UPPER_BODY_JOINTS,
    hip_centric: bool = True,
    fps: float | None = None,
    path: str | os.PathLike[str] | None = None,
) -> np.ndarray:
    """World positions of the named joints by forward kinematics.

    Parameters
    ----------
    motion : BvhMotion
    joints : sequence of str
        Joint names, in output order (default: the 15 upper-body joints).
    hip_centric : bool
        Zero the root's translation and rotation, as the metrics and the renderer expect: the
        body is then seen from the pelvis, facing the skeleton's rest direction.
    fps : float, optional
        Resample to this rate first (see :func:`resample_rotations`); default: the file's rate.
    path : str or PathLike, optional
        The motion's file, only to name it in errors.

    Returns
    -------
    np.ndarray, shape (T', len(joints), 3), float64
        In the file's units (cm for BEAT). Translation channels of non-root joints are ignored
        (their offsets are used), as in BEAT and ZEGGS files, which have none.

    Raises
    ------
    BvhError
        If a joint is missing, naming every missing one.
    """
    skel = motion.skeleton
    wanted = _joints_find(skel, joints, what="joint positions", path=path)
    parents = skel.parents
    # Only the requested joints and their ancestors matter; file order keeps parents first.
    needed: set[int] = set()
    for j in wanted:
        while j >= 0 and j not in needed:
            needed.add(j)
            j = int(parents[j])
    sub = sorted(needed)
    remap = {j: k for k, j in enumerate(sub)}
    sub_parents = np.array([remap.get(int(parents[j]), -1) for j in sub], dtype=np.int64)
    rot = _joint_rotations(motion, sub, compat_euler=False)
    roots = [k for k, q in enumerate(sub_parents) if q < 0]
    if hip_centric:
        rot[:, roots] = np.eye(3)
        root_pos = np.zeros((motion.num_frames, 3))
    else:
        root_pos = root_positions(motion)
    if fps is not None:
        src = motion_fps(motion)
        rot = resample_rotations(rot, src_fps=src, dst_fps=fps)
        root_pos = resample_linear(root_pos, src_fps=src, dst_fps=fps)
    pos = forward_kinematics(
        parents=sub_parents,
        offsets=skel.offsets[sub],
        rotations=rot,
        root_positions=root_pos,
    )
    return pos[:, [remap[j] for j in wanted]]


def body_frame(motion: BvhMotion, *, joints: Sequence[str]) -> BvhMotion:
    """The motion seen from the body of ``joints``: every joint above all of them at rest.

    The joints above all of ``joints`` that are not among them (their common ancestors) get
    rotation channels of 0, the rest pose. BEAT's Hips is the root, which hip-centric positions
    (:func:`joint_positions`) hold at rest anyway: a BEAT motion is returned as it is. On SMPL-X
    the ``root`` and the ``pelvis`` are above the spine, and the pelvis's rotation is the
    body's global orientation, which the gesture features leave out as they leave out BEAT's
    Hips: without it the body faces its rest direction, as a BEAT body does.

    Parameters
    ----------
    motion : BvhMotion
    joints : sequence of str
        A layout's upper body. A skeleton that lacks one of them is not that layout's: its
        motion is returned as it is.

    Returns
    -------
    BvhMotion
    """
    skel = motion.skeleton
    parents = skel.parents
    if not set(joints) <= set(skel.names):
        return motion
    present = [skel.index(n) for n in joints]
    common: set[int] | None = None
    for j in present:
        chain = set()
        while j >= 0:
            chain.add(j)
            j = int(parents[j])
        common = chain if common is None else common & chain
    above = sorted((common or set()) - set(present))
    columns = [c for j in above if parents[j] >= 0 for c in skel.rotation_columns(skel.names[j])]
    if not columns:
        return motion
    values = np.array(motion.values, copy=True)
    values[:, columns] = 0
    return motion.with_values(values)


def root_positions(motion: BvhMotion) -> np.ndarray:
    """The root's world position per frame, (T, 3), float64: its position channels where it has
    them (absolute, as BVH root channels are), its OFFSET on the other axes."""
    skel = motion.skeleton
    root = skel.joints[0]  # a BVH hierarchy has one root, written first
    out = np.empty((motion.num_frames, 3))
    out[:] = root.offset
    values = np.asarray(motion.values, dtype=np.float64)
    for col, channel in zip(skel.channel_columns(root.name), root.channels, strict=True):
        if channel.endswith("position"):
            out[:, "XYZ".index(channel[0])] = values[:, col]
    return out


def point_speed(positions: np.ndarray, *, fps: float) -> np.ndarray:
    """Speed of points between consecutive frames (forward differences), in units per second.

    The one definition of a joint's speed: the stroke tokens' :func:`hand_speed` and the render's
    contact sheet (:func:`qpg_cli.render.geometry.frame_speed`) both use it.

    Parameters
    ----------
    positions : np.ndarray, shape (T, K, 3)
        Positions of K points per frame (e.g. the wrists, in cm).
    fps : float
        Frame rate of ``positions``.

    Returns
    -------
    np.ndarray, shape (T - 1, K), float64
        Sample ``i`` is the speed between frames ``i`` and ``i + 1``.
    """
    pos = np.asarray(positions, dtype=np.float64)
    return np.linalg.norm(np.diff(pos, axis=0), axis=-1) * fps


def hand_speed(
    motion: BvhMotion,
    *,
    fps: float | None = None,
    path: str | os.PathLike[str] | None = None,
    joints: Sequence[str] = HAND_JOINTS,
) -> np.ndarray:
    """Speed of the faster wrist between consecutive frames, in file units per second.

    Parameters
    ----------
    motion : BvhMotion
    fps : float, optional
        Resample to this rate first (as :func:`joint_positions`); default: the file's rate.
    path : str or PathLike, optional
        The motion's file, only to name it in errors.
    joints : sequence of str
        The wrists (default BEAT's, :data:`~qpg_cli.layout.HAND_JOINTS`).

    Returns
    -------
    np.ndarray, shape (T' - 1,), float64
        Sample ``i`` is the speed between frames ``i`` and ``i + 1``.
    """
    pos = joint_positions(motion, joints=joints, fps=fps, path=path)
    rate = fps if fps is not None else motion_fps(motion)
    return point_speed(pos, fps=rate).max(axis=1)


def motion_features(
    motion: BvhMotion,
    *,
    fps: float = FEATURE_FPS,
    compat_euler: bool = False,
    path: str | os.PathLike[str] | None = None,
    joints: Sequence[str] = UPPER_BODY_JOINTS,
) -> np.ndarray:
    """Gesture features of a motion: the upper-body joints' local rotation matrices.

    Parameters
    ----------
    motion : BvhMotion
    fps : float
        Output frame rate; the motion is resampled from :func:`motion_fps` with
        :func:`resample_rotations` (120 -> 60 fps keeps the even frames).
    compat_euler : bool
        The reference's ``"ZXY"``-on-file-columns reading (see the module doc).
    path : str or PathLike, optional
        The motion's file, only to name it in errors.
    joints : sequence of str
        The upper-body joints, in feature order (default BEAT's 15, :data:`UPPER_BODY_JOINTS`).

    Returns
    -------
    np.ndarray, shape (T', 9 · len(joints)), float32
        Row-major 3×3 matrices, joint-major in ``joints`` order (135 values for BEAT's).

    Raises
    ------
    BvhError
        If any of the joints is missing, naming every missing one.
    """
    idx = _joints_find(motion.skeleton, joints, what="gesture features", path=path)
    rot = _joint_rotations(motion, idx, compat_euler=compat_euler)
    rot = resample_rotations(rot, src_fps=motion_fps(motion), dst_fps=fps)
    return rot.reshape(rot.shape[0], 9 * len(idx)).astype(np.float32)


def mirror_features(
    features: np.ndarray,
    *,
    compat_euler: bool = False,
    joints: Sequence[str] = UPPER_BODY_JOINTS,
) -> np.ndarray:
    """Left/right mirror of gesture features (training augmentation).

    Swaps every ``Left*`` joint with its ``Right*`` counterpart (SMPL-X: ``left_*`` and
    ``right_*``, :func:`~qpg_cli.layout.mirror_name`) and conjugates each matrix by
    ``S = diag(-1, 1, 1)`` (R -> S R S), i.e. reflects the motion through the body's sagittal
    plane x = 0 (lateral axis X). This equals the reference's Euler mirror (Y and Z angles
    negated). It assumes a left/right symmetric skeleton whose rest pose is symmetric about
    x = 0, with each ``Left*`` offset the x-negated ``Right*`` one, as BEAT skeletons are (and
    SMPL-X's nearly is); on other skeletons the result is a plausible but not exact mirror.

    Parameters
    ----------
    features : np.ndarray, shape (..., 9 · len(joints))
        Un-normalised features (mirror before normalising).
    compat_euler : bool
        Features made with ``compat_euler=True`` from files that declare ``XYZ`` rotations (BEAT):
        that reading puts the file's X, Y, Z angles on the Z, X, Y axes, so the same mirror is a
        conjugation by ``diag(1, 1, -1)``.
    joints : sequence of str
        The features' joints (default BEAT's 15); each one's counterpart must be among them.

    Returns
    -------
    np.ndarray, same shape and dtype
        Mirroring twice gives the input back exactly.
    """
    x = np.asarray(features)
    width = 9 * len(joints)
    if x.shape[-1:] != (width,):
        raise ValueError(f"features must have shape (..., {width}), got {x.shape}")
    perm = [list(joints).index(mirror_name(name)) for name in joints]
    signs = _MIRROR_SIGNS_COMPAT if compat_euler else _MIRROR_SIGNS
    m = x.reshape(*x.shape[:-1], len(joints), 3, 3)[..., perm, :, :]
    return (m * signs.astype(x.dtype)).reshape(x.shape)


def normalization_stats(
    feature_arrays: Iterable[np.ndarray], *, min_std: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and clipped standard deviation over many feature arrays.

    Streams over ``feature_arrays`` once (each array's own mean and squared deviations are merged
    with Chan's parallel update, in float64), so a whole corpus never has to be in memory. The
    result depends on the arrays' order only through rounding.

    Parameters
    ----------
    feature_arrays : iterable of np.ndarray, each shape (T_i, D)
        For example (T_i, 135) features of every training take; empty arrays are skipped.
    min_std : float
        Lower bound of the returned std: near-constant channels would otherwise blow up when
        normalising ``(x - mean) / std``.

    Returns
    -------
    mean : np.ndarray, shape (D,), float64
    std : np.ndarray, shape (D,), float64
        Population standard deviation (ddof 0), at least ``min_std``.
    """
    count = 0
    mean: np.ndarray | None = None
    m2: np.ndarray | None = None
    for arr in feature_arrays:
        a = np.asarray(arr, dtype=np.float64)
        if a.ndim != 2:
            raise ValueError(f"each feature array must be 2-D (T, D), got shape {a.shape}")
        if mean is not None and a.shape[1] != mean.shape[0]:
            raise ValueError(f"feature widths differ: {a.shape[1]} vs {mean.shape[0]}")
        n = a.shape[0]
        if n == 0:
            continue
        mu = a.mean(axis=0)
        sq = ((a - mu) ** 2).sum(axis=0)
        if mean is None or m2 is None:
            count, mean, m2 = n, mu, sq
            continue
        total = count + n
        delta = mu - mean
        mean = mean + delta * (n / total)
        m2 = m2 + sq + delta**2 * (count * n / total)
        count = total
    if mean is None or m2 is None:
        raise ValueError("no feature frames to compute normalisation statistics from")
    std = np.maximum(np.sqrt(m2 / count), min_std)
    return mean, std


def features_to_motion(
    features: np.ndarray,
    *,
    template: BvhMotion,
    fps: float = FEATURE_FPS,
    compat_euler: bool = False,
    path: str | os.PathLike[str] | None = None,
    joints: Sequence[str] = UPPER_BODY_JOINTS,
) -> BvhMotion:
    """Turn (de-normalised) gesture features back into BVH motion.

    Each 3×3 block is projected onto the nearest rotation, converted to Euler angles in its
    joint's declared channel order and written into that joint's rotation columns. All other
    channels keep the template's first-frame (rest) values, except the root's (Hips), whose
    translation and rotation are 0 (hip-centric, like the features).

    Parameters
    ----------
    features : np.ndarray, shape (T, 9 · len(joints))
        Rotation matrices as made by :func:`motion_features` (not normalised).
    template : BvhMotion
        Skeleton to write; its first motion row holds the rest value of every channel.
    fps : float
        Frame rate of ``features``; the frame time is exactly ``1 / fps``.
    compat_euler : bool
        Write the inverse of the reference's ``"ZXY"`` reading, for features made that way.
    path : str or PathLike, optional
        The template's file, only to name it in errors.
    joints : sequence of str
        The features' joints (default BEAT's 15).

    Returns
    -------
    BvhMotion
        ``T`` frames with the template's skeleton.

    Raises
    ------
    BvhError
        If the template lacks one of the joints (all named), has no motion row, or one of the
        joints does not have three distinct rotation channels.
    """
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 2 or f.shape[1] != 9 * len(joints):
        raise ValueError(f"features must have shape (T, {9 * len(joints)}), got {f.shape}")
    if not np.all(np.isfinite(f)):
        raise ValueError("features hold non-finite values")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    skel = template.skeleton
    idx = _joints_find(skel, joints, what="writing gestures into it", path=path)
    if template.num_frames == 0:
        raise BvhError(
            "has no motion frame to take the rest pose from",
            path=path,
            hint="use a template BVH with at least one frame",
        )
    bad = [skel.joints[j].name for j in idx if skel.joints[j].rotation_order not in EULER_ORDERS]
    if bad:
        raise BvhError(
            f"joint(s) {', '.join(bad)} do not have three distinct rotation channels",
            path=path,
            hint="use a template whose upper-body joints have X, Y and Z rotation channels",
        )
    n = f.shape[0]
    mats = rotation_project(f.reshape(n, len(idx), 3, 3))
    values = np.tile(np.asarray(template.values[0], dtype=np.float64), (n, 1))
    root = next(j for j in skel.joints if j.parent < 0)
    values[:, skel.channel_columns(root.name)] = 0.0
    for slot, j in enumerate(idx):
        joint = skel.joints[j]
        order = _COMPAT_ORDER if compat_euler else joint.rotation_order
        values[:, skel.rotation_columns(joint.name)] = matrix_to_euler(mats[:, slot], order)
    return template.with_values(values.astype(np.float32), frame_time=1.0 / fps)
