"""The build's last step: the code tables and the final database, written fresh.

Every object of the final file is written anew from the scratch files' values, in name order
and in row blocks, under a temporary name that is renamed at the very end: an interrupted build
never touches an earlier database, and a resumed build gives the same bytes as an uninterrupted
one (docs/method.md §8.1, docs/db-format.md).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from ..atomic import atomic_path
from ..bvh import BvhMotion, Skeleton, format_hierarchy, read_bvh
from ..corpus import Take
from ..database import SCHEMA_VERSION, open_database
from ..features import FEATURE_FPS
from ..inspect import bvh_summary
from ..search import CODES_PER_STEP, SymbolIndex, candidate_windows
from ..tokens.windows import windows_pack
from .scratch import Layers, Scratch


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
    template = read_bvh(first_train.bvh)
    speakers, offsets = _speaker_offsets(ordered, template.skeleton, warn=warn)

    with atomic_path(out_path) as tmp:
        with h5py.File(tmp, "w") as out:
            out.attrs["schema_version"] = SCHEMA_VERSION
            out.attrs["qpg_version"] = __version__
            out.attrs["config"] = json.dumps(config, sort_keys=True)
            _write_takes(out, ordered, tables)
            _write_gesture(out, h5, tables)
            for group in ("phase", "audio", "text"):
                _copy_fresh(h5[group], out, group)
            models = out.create_group("models")
            for name in h5.names("models"):  # the VQ-VAE and the PAE, from their stages' files
                _copy_fresh(h5[f"models/{name}"], models, name)
            _write_audio_index(out, tables)
            _write_skeleton(out, template, source=first_train.stem)
            out["skeleton"].create_dataset("speakers", data=speakers)
            out["skeleton"].create_dataset("offsets", data=offsets)
        # Validate before the rename: a database that does not open is never left behind.
        with open_database(tmp):
            pass


#: Bytes read and written at a time when a dataset is copied into the final file.
_COPY_BLOCK = 1 << 24


def _copy_fresh(src: h5py.Group | h5py.Dataset, parent: h5py.Group, name: str) -> None:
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
            _copy_fresh(src[key], dst, key)
    elif src.ndim == 0:
        dst[()] = src[()]
    elif src.size:
        row = max(src.dtype.itemsize * (src.size // src.shape[0]), 1)
        step = max(_COPY_BLOCK // row, 1)
        if src.chunks is not None:  # whole chunks per block: each chunk is compressed once
            step = max(step // src.chunks[0], 1) * src.chunks[0]
        for start in range(0, src.shape[0], step):
            dst[start : start + step] = src[start : start + step]


def _write_takes(out: h5py.File, ordered: list[tuple[str, Take]], tables: _CodeTables) -> None:
    """``/takes``: every take of the build, its split and its codes (docs/db-format.md)."""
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


def _write_gesture(out: h5py.File, h5: Layers, tables: _CodeTables) -> None:
    """``/gesture``: the code tables of the search, over the training takes' rows."""
    group = out.create_group("gesture")
    for name in ("norm_mean", "norm_std", "signatures", "code_distance", "usage"):
        _copy_fresh(h5[f"gesture/{name}"], group, name)
    for name, data in (
        ("codes", tables.train_codes),
        ("take", tables.take_of_code),
        ("position", tables.position),
        ("candidates", tables.candidates),
    ):
        group.create_dataset(name, data=data, compression="gzip", shuffle=True)


def _write_audio_index(out: h5py.File, tables: _CodeTables) -> None:
    """``/audio/index``: the symbol index of the search, so ``qpg match`` need not build it
    (one sort of every window cell: about 1 s at full-BEAT scale). Not written for windows of
    a small alphabet (the stroke tokenizer's), which the search never indexes."""
    windows = candidate_windows(tables.train_codes, tables.candidates, out["audio/windows"][()])
    if windows_pack(windows):
        return
    group = out.create_group("audio/index")
    for name, data in SymbolIndex.build(windows).to_arrays().items():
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
    first: dict[int, Take] = {}
    for split, take in ordered:
        if split == "train":
            first.setdefault(_speaker(take), take)
    speakers = sorted(first)
    offsets = []
    for speaker in speakers:
        skeleton = bvh_summary(first[speaker].bvh).skeleton  # the header only
        if not skeleton.same_topology(template):
            warn(
                f"{first[speaker].bvh}: its skeleton's joints or channels differ from the "
                f"template's; speaker {speaker}'s output uses the template's bone offsets"
            )
            skeleton = template
        offsets.append(skeleton.bone_offsets())
    return np.array(speakers, dtype=np.int64), np.stack(offsets).astype(np.float64)


def _write_skeleton(out: h5py.File, template: BvhMotion, *, source: str) -> None:
    """``/skeleton``: the output skeleton, its rest pose and where it came from."""
    group = out.create_group("skeleton")
    group.create_dataset("hierarchy", data="\n".join(format_hierarchy(template.skeleton)))
    group.create_dataset("rest", data=template.values[0].astype(np.float32))
    group.attrs["frame_time"] = 1.0 / FEATURE_FPS
    group.attrs["source"] = source
