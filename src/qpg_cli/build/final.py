"""The build's last step: the code tables and the final database, written fresh.

Every object of the final file is written anew from the scratch files' values, in name order
and in row blocks, under a temporary name that is renamed at the very end: an interrupted build
never touches an earlier database, and a resumed build gives the same bytes as an uninterrupted
one (docs/method.md §8.1, docs/db-format.md). Each large write is preceded by a check that the
file size limit and the disk leave room for it (:class:`~qpg_cli.h5write.Room`), so that a
database too large for them is one error line, not a crash of HDF5.
"""

from __future__ import annotations

import errno
import json
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..atomic import atomic_path, free_space
from ..bvh import BvhMotion, Skeleton, format_hierarchy, read_bvh
from ..constants import CODES_PER_STEP, FEATURE_FPS, FRAMES_PER_CODE
from ..corpus import Take
from ..database import SCHEMA_VERSION, open_database
from ..features import (
    local_rotations,
    motion_fps,
    normalization_stats,
    resample_plan,
    resample_rotations,
)
from ..h5write import Room
from ..inertialize import continuous_euler, euler_quaternions, pose_keys
from ..layout import BEAT, BodyLayout, layout_of
from ..rotations import EULER_ORDERS, euler_to_matrix, matrix_to_euler
from ..search import SymbolIndex, candidate_windows
from ..smplx.beat2_npz import BETAS_SIZE, read_beat2_betas
from ..smplx.joints import NUM_JOINTS
from ..tokens.windows import windows_pack
from .scratch import Layers, Scratch
from .takes import read_take_motion, rest_template, take_skeleton


@dataclass(frozen=True)
class _CodeTables:
    """Per-take code tables and the matching database's rows (training takes only)."""

    codes: list[np.ndarray]  # per take, int16
    n_codes: np.ndarray  # (n,) per take
    n_frames: np.ndarray  # (n,) 60 fps frames per take
    code_start: np.ndarray  # (n,) where each take's codes start in takes/codes
    db_start: np.ndarray  # (n,) first database row of each training take, -1 otherwise
    train_codes: np.ndarray  # (N,) the database rows' codes
    take_of_code: np.ndarray  # (N,) take index of each row
    position: np.ndarray  # (N,) code index within its take
    candidates: np.ndarray  # rows with a whole step (4 codes) of their take from there on


def _code_tables(h5: Layers, ordered: list[tuple[str, Take]]) -> _CodeTables:
    """The code tables of ``ordered`` (every take of the build) from the stages' scratch files."""
    n_takes = len(ordered)
    codes = [h5[f"work/codes/{index}"][()].astype(np.int16) for index in range(n_takes)]
    n_codes = np.array([len(take_codes) for take_codes in codes], dtype=np.int64)
    n_frames = np.array(
        [len(h5[f"work/features/{index}"]) for index in range(n_takes)], dtype=np.int64
    )
    code_start = np.concatenate([[0], np.cumsum(n_codes)[:-1]]).astype(np.int64)
    train = [index for index, (split, _) in enumerate(ordered) if split == "train"]
    db_start = np.full(n_takes, -1, dtype=np.int64)
    db_start[train] = np.concatenate([[0], np.cumsum(n_codes[train])[:-1]])
    take_of_code = np.concatenate(
        [np.full(n_codes[index], index, dtype=np.int32) for index in train]
    )
    position = np.concatenate([np.arange(n_codes[index], dtype=np.int32) for index in train])
    candidates = np.flatnonzero(position + CODES_PER_STEP <= n_codes[take_of_code]).astype(np.int64)
    return _CodeTables(
        codes=codes,
        n_codes=n_codes,
        n_frames=n_frames,
        code_start=code_start,
        db_start=db_start,
        train_codes=np.concatenate([codes[index] for index in train]),
        take_of_code=take_of_code,
        position=position,
        candidates=candidates,
    )


def write_final(
    scratch: Scratch,
    out_path: Path,
    ordered: list[tuple[str, Take]],
    config: dict,
    *,
    warn: Callable[[str], None],
) -> None:
    """Assemble the final database from the scratch files; atomic rename at the end.

    Every object is written anew from its values (:func:`_copy_fresh`), never copied as an HDF5
    object: a copy would carry the layout of its scratch object header, which depends on how the
    build went (a resumed stage, a reopened file), and the same build would give other bytes.
    """
    h5 = scratch.h5
    tables = _code_tables(h5, ordered)
    distinct = np.unique(tables.train_codes[tables.candidates]).size
    if distinct < 2:
        # the search then has no other code to switch to: every step continues the one code
        # (docs/method.md §6.3), so every output is that code's motion
        warn(
            f"{out_path}: the searchable takes use {distinct} distinct code(s); every match will "
            "repeat it "
            "(give the build more varied motion, or more epochs)"
        )
    first_train = next(take for split, take in ordered if split == "train")
    layout = layout_of(config)
    if first_train.npz is None:
        template = read_bvh(first_train.bvh)
    else:  # a BEAT2 take: SMPL-X's rest pose
        template = rest_template(take_skeleton(first_train))
    speakers, offsets = _speaker_offsets(ordered, template.skeleton, warn=warn)

    with atomic_path(out_path) as tmp:
        with h5py.File(tmp, "w") as out:
            room = Room(out)
            out.attrs["schema_version"] = SCHEMA_VERSION
            out.attrs["qpg_version"] = __version__
            out.attrs["config"] = json.dumps(config, sort_keys=True)
            _write_takes(out, ordered, tables, room=room)
            _write_gesture(out, h5, tables, room=room)
            for group in ("phase", "audio", "text"):
                _copy_fresh(h5[group], out, group, room=room)
            models = out.create_group("models")
            for name in h5.names("models"):  # the VQ-VAE and the PAE, from their stages' files
                _copy_fresh(h5[f"models/{name}"], models, name, room=room)
            _write_audio_index(out, tables, room=room)
            _write_skeleton(out, template, source=first_train.stem, room=room)
            room.check(speakers.nbytes + offsets.nbytes)
            out["skeleton"].create_dataset("speakers", data=speakers)
            out["skeleton"].create_dataset("offsets", data=offsets)
            if first_train.npz is not None:
                _write_body_shapes(out, ordered, speakers)
            _write_motion(
                out, h5, ordered, tables, template, config, layout=layout, room=room, warn=warn
            )
        # Validate before the rename: a database that does not open is never left behind.
        with open_database(tmp):
            pass


#: Bytes read and written at a time when a dataset is copied into the final file.
_COPY_BLOCK = 1 << 24


def _copy_fresh(
    src: h5py.Group | h5py.Dataset, parent: h5py.Group, name: str, *, room: Room
) -> None:
    """Write ``src`` as ``parent[name]`` from its values: attributes (by name), then members
    (by name, recursively) or the data (in row blocks, so memory stays bounded).

    Datasets keep their type, chunks and filters. The result depends only on the values, so
    the same values give the same bytes however the scratch files were written.
    """
    if isinstance(src, h5py.Dataset):
        dst: h5py.Group | h5py.Dataset = parent.create_dataset(
            name,
            shape=src.shape,
            dtype=src.dtype,
            chunks=src.chunks,
            compression=src.compression,
            compression_opts=src.compression_opts,
            shuffle=src.shuffle,
            fletcher32=src.fletcher32,
            scaleoffset=src.scaleoffset,
        )
    else:
        dst = parent.create_group(name)
    for key in sorted(src.attrs):
        attr = src.attrs.get_id(key)
        dst.attrs.create(key, src.attrs[key], shape=attr.shape, dtype=attr.dtype)
    if isinstance(src, h5py.Group):
        for key in sorted(src):
            _copy_fresh(src[key], dst, key, room=room)
    elif src.ndim == 0:
        room.check(src.dtype.itemsize)
        dst[()] = src[()]
    elif src.size:
        row = max(src.dtype.itemsize * (src.size // src.shape[0]), 1)
        step = max(_COPY_BLOCK // row, 1)
        if src.chunks is not None:  # whole chunks per block: each chunk is compressed once
            step = max(step // src.chunks[0], 1) * src.chunks[0]
        for start in range(0, src.shape[0], step):
            block = src[start : start + step]
            room.check(block.nbytes, into=dst)
            dst[start : start + step] = block


def _write_takes(
    out: h5py.File, ordered: list[tuple[str, Take]], tables: _CodeTables, *, room: Room
) -> None:
    """``/takes``: every take of the build, its split and its codes (docs/db-format.md)."""
    # the stem and split strings (heap objects of 16 bytes of header each), the five tables of
    # one integer per take and the codes
    strings = sum(len(take.stem) + len(split) + 32 for split, take in ordered)
    room.check(strings + 40 * len(ordered) + sum(codes.nbytes for codes in tables.codes))
    group = out.create_group("takes")
    group.create_dataset(
        "stem", data=np.array([take.stem for _, take in ordered], dtype=h5py.string_dtype())
    )
    splits = np.array([split for split, _ in ordered], dtype=h5py.string_dtype())
    group.create_dataset("split", data=splits)
    speakers = [_speaker(take) for _, take in ordered]
    group.create_dataset("speaker", data=np.array(speakers, dtype=np.int64))
    group.create_dataset("n_frames", data=tables.n_frames)
    group.create_dataset("n_codes", data=tables.n_codes)
    group.create_dataset("code_start", data=tables.code_start)
    group.create_dataset("db_start", data=tables.db_start)
    group.create_dataset(
        "codes", data=np.concatenate(tables.codes), compression="gzip", shuffle=True
    )


def _write_gesture(out: h5py.File, h5: Layers, tables: _CodeTables, *, room: Room) -> None:
    """``/gesture``: the code tables of the search, over the training takes' rows."""
    group = out.create_group("gesture")
    for name in ("norm_mean", "norm_std", "signatures", "code_distance", "usage"):
        _copy_fresh(h5[f"gesture/{name}"], group, name, room=room)
    for name, data in (
        ("codes", tables.train_codes),
        ("take", tables.take_of_code),
        ("position", tables.position),
        ("candidates", tables.candidates),
    ):
        room.check(data.nbytes)
        group.create_dataset(name, data=data, compression="gzip", shuffle=True)


def _write_audio_index(out: h5py.File, tables: _CodeTables, *, room: Room) -> None:
    """``/audio/index``: the symbol index of the search, so ``qpg match`` need not build it
    (one sort of every window cell: about 1 s at full-BEAT scale). Not written for windows of
    a small alphabet (the stroke tokenizer's), which the search never indexes."""
    windows = candidate_windows(tables.train_codes, tables.candidates, out["audio/windows"][()])
    if windows_pack(windows):
        return
    group = out.create_group("audio/index")
    for name, data in SymbolIndex.build(windows).to_arrays().items():
        room.check(data.nbytes)
        group.create_dataset(name, data=data)


def _speaker(take: Take) -> int:
    """The take's BEAT speaker id, -1 if its name does not parse (as ``/takes/speaker``)."""
    return take.name.speaker if take.name is not None else -1


def _speaker_offsets(
    ordered: list[tuple[str, Take]], template: Skeleton, *, warn: Callable[[str], None]
) -> tuple[np.ndarray, np.ndarray]:
    """``/skeleton/speakers`` and ``/skeleton/offsets``: every speaker with a training take
    (ascending) and the bone offsets (:meth:`Skeleton.bone_offsets`) of their first one.

    A speaker whose skeleton has other joints than the template's keeps the template's offsets
    (with a warning): the decoded motion is written into the template's joints.
    """
    first = _first_training_takes(ordered)
    speakers = sorted(first)
    offsets = []
    for speaker in speakers:
        skeleton = take_skeleton(first[speaker])  # the header only
        if not skeleton.same_topology(template):
            warn(
                f"{first[speaker].motion_file}: its skeleton's joints or channels differ from the "
                f"template's; speaker {speaker}'s output uses the template's bone offsets"
            )
            skeleton = template
        offsets.append(skeleton.bone_offsets())
    return np.array(speakers, dtype=np.int64), np.stack(offsets).astype(np.float64)


def _first_training_takes(ordered: list[tuple[str, Take]]) -> dict[int, Take]:
    """The first training take of every speaker with one."""
    first: dict[int, Take] = {}
    for split, take in ordered:
        if split == "train":
            first.setdefault(_speaker(take), take)
    return first


def _write_body_shapes(
    out: h5py.File, ordered: list[tuple[str, Take]], speakers: np.ndarray
) -> None:
    """``/skeleton/betas`` and ``/skeleton/rest_joints`` of a BEAT2 database: each speaker's
    body shape as their first training take's npz holds it (padded to 300), and the SMPL-X rest
    joints in metres it gives (what ``/skeleton/offsets`` were made of), so that an npz output
    needs no model file."""
    first = _first_training_takes(ordered)
    betas = np.zeros((len(speakers), BETAS_SIZE), dtype=np.float32)
    rest = np.zeros((len(speakers), NUM_JOINTS, 3))
    for row, speaker in enumerate(speakers):
        take = first[int(speaker)]
        shape = read_beat2_betas(take.npz)[:BETAS_SIZE]
        betas[row, : shape.size] = shape
        rest[row] = np.asarray(take.rest_joints, dtype=np.float64)
    out["skeleton"].create_dataset("betas", data=betas)
    out["skeleton"].create_dataset("rest_joints", data=rest)


def _write_skeleton(out: h5py.File, template: BvhMotion, *, source: str, room: Room) -> None:
    """``/skeleton``: the output skeleton, its rest pose and where it came from."""
    hierarchy = "\n".join(format_hierarchy(template.skeleton))
    rest = template.values[0].astype(np.float32)
    room.check(len(hierarchy.encode()) + rest.nbytes)
    group = out.create_group("skeleton")
    group.create_dataset("hierarchy", data=hierarchy)
    group.create_dataset("rest", data=rest)
    group.attrs["frame_time"] = 1.0 / FEATURE_FPS
    group.attrs["source"] = source


# /motion: the searchable takes' motion for playback ---------------------------------------------

#: A joint is stored for playback when one of its rotation channels has a standard deviation
#: over this (degrees) across the searchable takes' frames: the count of "moving channels" of
#: docs/metrics.md uses the same 0.01°.
MOVING_STD_DEG = 0.01
#: Rows per chunk of ``/motion/frames``: a step's 32 frames touch one or two chunks, and the
#: sample that :func:`~qpg_cli.database.open_database` checks reads 64 of them.
MOTION_CHUNK_ROWS = 64


def _write_motion(
    out: h5py.File,
    h5: Layers,
    ordered: list[tuple[str, Take]],
    tables: _CodeTables,
    template: BvhMotion,
    config: dict,
    *,
    room: Room,
    layout: BodyLayout = BEAT,
    warn: Callable[[str], None],
) -> None:
    """``/motion``: every moving joint's rotation channels over the searchable takes, at 60 fps,
    row ``8p + k`` being frame ``k`` of searchable code ``p``, and each code's first frame as the
    search's join compares it (``keys``: rotations and angular velocities; docs/db-format.md).

    The values are the corpus's channel values as read (float32 degrees, exactly what the BVH
    holds), so that playback of one contiguous run gives back the take's frames; rounding them
    to 0.01° would triple the motion's jerk (docs/db-format.md). Each training take is read once:
    its candidate channels (every non-root joint with three rotations) go to a temporary
    memory-mapped file, whose standard deviations then choose the joints that are stored. The
    layout's still joints (a BEAT2 database's pelvis, jaw and eyes) are never stored.
    """
    skeleton = template.skeleton
    joints = [
        j.name
        for j in skeleton.joints
        if j.parent >= 0 and j.rotation_order in EULER_ORDERS and j.name not in layout.still
    ]
    n_rows = FRAMES_PER_CODE * len(tables.train_codes)
    train = [index for index, (split, _) in enumerate(ordered) if split == "train"]
    compat = bool(config.get("compat_euler", False))
    with tempfile.TemporaryDirectory(prefix="qpg-motion-") as folder:
        work_file = Path(folder) / "motion.npy"
        size = 4 * n_rows * 3 * len(joints)
        free = free_space(folder)
        if free is not None and free < size:  # a mapped page with no block is a SIGBUS
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(work_file))
        work = np.lib.format.open_memmap(
            work_file, mode="w+", dtype=np.float32, shape=(n_rows, 3 * len(joints))
        )
        for index in train:
            take = ordered[index][1]
            rows = FRAMES_PER_CODE * int(tables.n_codes[index])
            first = FRAMES_PER_CODE * int(tables.db_start[index])
            values = take_motion(
                read_take_motion(take),
                template,
                joints,
                start=take.first_frame,
                n_frames=rows,
                source=str(take.motion_file),
                warn=warn,
            )
            if not compat:
                features = h5[f"work/features/{index}"]
                _check_alignment(
                    values, features, template.skeleton, joints, take, layout.upper_body
                )
            work[first : first + rows] = values
        _, std = normalization_stats(
            (work[start : start + 65536] for start in range(0, n_rows, 65536)), min_std=0.0
        )
        moving = [k for k in range(len(joints)) if std[3 * k : 3 * k + 3].max() > MOVING_STD_DEG]
        columns = np.array([3 * k + c for k in moving for c in range(3)], dtype=np.int64)
        names = [joints[k] for k in moving]
        room.check(sum(len(name) + 16 for name in names) + 8 * len(columns))
        group = out.create_group("motion")
        group.attrs["moving_std_deg"] = MOVING_STD_DEG
        group.create_dataset("joints", data=np.array(names, dtype=h5py.string_dtype()))
        channels = [int(c) for name in names for c in skeleton.rotation_columns(name)]
        group.create_dataset("channels", data=np.array(channels, dtype=np.int64))
        frames = group.create_dataset(
            "frames",
            shape=(n_rows, len(columns)),
            dtype=np.float32,
            chunks=(MOTION_CHUNK_ROWS, len(columns)) if n_rows and len(columns) else None,
            compression="gzip" if n_rows and len(columns) else None,
            shuffle=bool(n_rows and len(columns)),
        )
        if len(columns):
            step = MOTION_CHUNK_ROWS * 256
            for start in range(0, n_rows, step):
                block = work[start : start + step][:, columns]
                room.check(block.nbytes, into=frames)
                frames[start : start + step] = block
        # contiguous and uncompressed: the search reads the few rows it compares where they lie
        keys = group.create_dataset(
            "keys", shape=(len(tables.train_codes), len(names), 7), dtype=np.float16
        )
        groups = skeleton.joints_by_order(names)
        for index in train if len(names) else ():
            code0, n_codes = int(tables.db_start[index]), int(tables.n_codes[index])
            if not n_codes:
                continue
            first, rows = FRAMES_PER_CODE * code0, FRAMES_PER_CODE * n_codes
            starts = np.arange(0, rows, FRAMES_PER_CODE)
            # a key reads its frame and the two beside it: only those are converted
            near = np.unique(np.clip(starts[:, None] + np.arange(-1, 2), 0, rows - 1))
            quaternions = np.zeros((rows, len(names), 4))
            angles = work[first + near][:, columns].reshape(len(near), len(names), 3)
            quaternions[near] = euler_quaternions(angles, groups)
            found = pose_keys(quaternions, frames=starts, first=0, last=rows - 1, fps=FEATURE_FPS)
            room.check(found.size * 2)
            keys[code0 : code0 + n_codes] = found.astype(np.float16)
        del work


def take_motion(
    motion: BvhMotion,
    template: BvhMotion,
    joints: list[str],
    *,
    start: int,
    n_frames: int,
    source: str,
    warn: Callable[[str], None],
) -> np.ndarray:
    """The rotation channels of ``joints`` in a take, at 60 fps, as the template declares them.

    Frames are taken at 60 fps as the features are (every second frame of a 120 fps take:
    :func:`~qpg_cli.features.resample_rotations`' plan), from frame ``start`` on. Where the
    plan keeps source frames the values are the file's own; where it interpolates (rates that
    are not a multiple of 60), the rotations are interpolated and written as continuous Euler
    angles. A joint the take lacks stays at the template's rest values, and one whose channels
    are declared in another order is converted to the template's order (both with a warning).

    Parameters
    ----------
    motion : BvhMotion
        The take.
    template : BvhMotion
        The database's skeleton, with its rest values as first frame.
    joints : list of str
        Joints of ``template``, each with three rotation channels.
    start, n_frames : int
        The 60-fps frames wanted: ``start .. start + n_frames - 1``.
    source : str
        The take's file, to name it in warnings and errors.

    Returns
    -------
    np.ndarray, shape (n_frames, 3 · len(joints)), float32
    """
    skeleton = motion.skeleton
    fps = motion_fps(motion)
    i0, _, w = resample_plan(motion.num_frames, src_fps=fps, dst_fps=FEATURE_FPS)
    keep = slice(start, start + n_frames)
    if len(i0[keep]) < n_frames:
        raise ValueError(f"{source}: {len(i0)} frames at 60 fps, {start + n_frames} used")
    kept = i0[keep]
    interpolate = bool(np.any(w[keep] > 0))
    values = np.asarray(motion.values, dtype=np.float32)
    kept_values = values[kept]  # the 60-fps rows kept, once for every joint
    rest = np.asarray(template.values[0], dtype=np.float32)
    out = np.empty((n_frames, 3 * len(joints)), dtype=np.float32)
    rotations: np.ndarray | None = None
    missing, converted = [], []
    for k, name in enumerate(joints):
        order = template.skeleton.joints[template.skeleton.index(name)].rotation_order
        if name not in skeleton.names:
            out[:, 3 * k : 3 * k + 3] = rest[template.skeleton.rotation_columns(name)]
            missing.append(name)
            continue
        own = skeleton.joints[skeleton.index(name)].rotation_order
        cols = skeleton.rotation_columns(name)
        if own == order and not interpolate:
            out[:, 3 * k : 3 * k + 3] = kept_values[:, cols]
            continue
        if rotations is None:
            rotations = local_rotations(motion)
        mats = rotations[:, skeleton.index(name)]
        if interpolate:
            mats = resample_rotations(mats[:, None], src_fps=fps, dst_fps=FEATURE_FPS)[keep, 0]
        else:
            mats = mats[kept]
        anchor = kept_values[0, cols] if own == order else None
        out[:, 3 * k : 3 * k + 3] = continuous_euler(matrix_to_euler(mats, order), start=anchor)
        if own != order:
            converted.append(name)
    if missing:
        warn(f"{source}: lacks joint(s) {', '.join(missing)}; their stored motion is the rest pose")
    if converted:
        warn(
            f"{source}: joint(s) {', '.join(converted)} declare their rotations in another order "
            "than the database's skeleton; converted"
        )
    return out


def _check_alignment(
    values: np.ndarray,
    features: h5py.Dataset,
    template: Skeleton,
    joints: list[str],
    take: Take,
    upper_body: tuple[str, ...],
) -> None:
    """The stored motion of a take must be the frames its features (and codes) were made of: the
    first and last frame's rotations of the feature joints (``upper_body``) are compared with
    the features stage's. A mismatch is a bug of the build, not of the corpus."""
    n = len(values)
    if not n:
        return
    for row in (0, n - 1):
        stored = features[row].reshape(len(upper_body), 3, 3).astype(np.float64)
        for slot, name in enumerate(upper_body):
            if name not in joints:
                continue
            k = joints.index(name)
            order = template.joints[template.index(name)].rotation_order
            mat = euler_to_matrix(values[row, 3 * k : 3 * k + 3].astype(np.float64), order)
            if np.abs(mat - stored[slot]).max() > 1e-4:
                raise RuntimeError(
                    f"{take.stem}: the stored motion of {name} at frame {row} is not the frame "
                    "the features were made of"
                )
