"""Reading an open database: :class:`GestureDatabase`, its tables loaded lazily, and
:class:`ScatteredRows`, the rows of a table read where they lie.
"""

from __future__ import annotations

import json
import mmap
import os
from dataclasses import dataclass
from functools import cached_property
from itertools import pairwise
from pathlib import Path

import h5py
import numpy as np

from ..bvh import BvhMotion, parse_hierarchy
from ..errors import DatabaseError, InputError
from ..layout import BodyLayout, layout_of
from .schema import _REBUILD


@dataclass(frozen=True)
class TakeRecord:
    """One take of the corpus as recorded in ``/takes``."""

    stem: str
    split: str
    speaker: int
    n_frames: int
    n_codes: int
    code_start: int
    db_start: int


def _contiguous_offset(item: object) -> int | None:
    """Where a dataset's values lie in its file, when they lie there as one contiguous,
    uncompressed array (else None: chunked, empty or not allocated)."""
    if not isinstance(item, h5py.Dataset) or item.chunks is not None or not item.size:
        return None
    return item.id.get_offset()


class ScatteredRows:
    """Rows of a contiguous table in an open file, read where they lie (``os.pread``).

    The search reads a few hundred join keys of millions at each match. Mapped, each row it
    touched brought megabytes of the file around it into the process's memory (docs/history.md
    §10); read row by row, only the rows come in.
    """

    def __init__(
        self,
        fd: int,
        offset: int,
        shape: tuple[int, ...],
        dtype: np.dtype,
        *,
        name: str,
        path: Path,
    ) -> None:
        self.fd, self.offset, self.shape, self.dtype = fd, offset, tuple(shape), np.dtype(dtype)
        self.name, self.path = name, path
        self.row_bytes = int(np.prod(self.shape[1:], dtype=np.int64)) * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, rows: np.ndarray) -> np.ndarray:
        """The rows at ``rows`` (int array), shape (len(rows), *shape[1:]); consecutive rows are
        read together."""
        rows = np.asarray(rows, dtype=np.int64).reshape(-1)
        if rows.size and (rows.min() < 0 or rows.max() >= self.shape[0]):
            raise IndexError(f"rows outside 0 .. {self.shape[0] - 1} of {self.name}")
        out = np.empty((len(rows), *self.shape[1:]), dtype=self.dtype)
        if not len(rows):
            return out
        flat = out.reshape(len(rows), -1).view(np.uint8)  # (n, row_bytes)
        cuts = [0, *(np.flatnonzero(np.diff(rows) != 1) + 1).tolist(), len(rows)]
        for lo, hi in pairwise(cuts):
            first, size = int(rows[lo]), (hi - lo) * self.row_bytes
            data = os.pread(self.fd, size, self.offset + first * self.row_bytes)
            if len(data) != size:
                raise DatabaseError(
                    f"dataset {self.name} cannot be read (truncated or damaged?): row "
                    f"{first + len(data) // self.row_bytes} lies past the end of the file",
                    path=self.path,
                    hint=_REBUILD,
                )
            flat[lo:hi] = np.frombuffer(data, dtype=np.uint8).reshape(hi - lo, -1)
        return out


class GestureDatabase:
    """Read access to a database file. Tables are loaded lazily and cached.

    Use :func:`open_database`, which validates the file first; ``tables`` are the arrays that
    validation read (by name), handed over so that the first read of a table does not read it
    from the file again.
    """

    def __init__(
        self, path: Path, h5: h5py.File, *, tables: dict[str, np.ndarray] | None = None
    ) -> None:
        self.path = path
        self._h5 = h5
        self._handed = dict(tables or {})
        self.schema_version = int(h5.attrs["schema_version"])
        self.qpg_version = str(h5.attrs.get("qpg_version", "?"))
        self.config: dict = json.loads(h5.attrs.get("config", "{}"))

    def close(self) -> None:
        self._handed.clear()
        self._h5.close()

    def __enter__(self) -> GestureDatabase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def h5(self) -> h5py.File:
        return self._h5

    def _array(self, name: str) -> np.ndarray:
        if name in self._handed:  # read (and checked) by open_database
            return self._handed.pop(name)
        try:
            return self._h5[name][()]
        except KeyError:
            raise DatabaseError(f"table {name} is missing", path=self.path) from None

    @property
    def fingerprint(self) -> str:
        return str(self.config.get("fingerprint", ""))

    @cached_property
    def layout(self) -> BodyLayout:
        """The body layout the database was built with (:mod:`qpg_cli.layout`): BEAT's unless
        its config records another (a BEAT2 database's SMPL-X joints)."""
        return layout_of(self.config)

    @property
    def upper_body_joints(self) -> tuple[str, ...]:
        """The joints of the gesture features, in feature order (BEAT's 15, SMPL-X's 13)."""
        return self.layout.upper_body

    # /takes ------------------------------------------------------------------------------
    @cached_property
    def takes(self) -> list[TakeRecord]:
        stems = [s.decode() if isinstance(s, bytes) else str(s) for s in self._array("takes/stem")]
        splits = [
            s.decode() if isinstance(s, bytes) else str(s) for s in self._array("takes/split")
        ]
        cols = [
            self._array(f"takes/{k}")
            for k in ("speaker", "n_frames", "n_codes", "code_start", "db_start")
        ]
        return [
            TakeRecord(st, sp, *(int(c[i]) for c in cols))
            for i, (st, sp) in enumerate(zip(stems, splits, strict=True))
        ]

    def take_codes(self, index: int) -> np.ndarray:
        """The gesture codes of take ``index`` (any split), shape (n_codes,)."""
        t = self.takes[index]
        return self._h5["takes/codes"][t.code_start : t.code_start + t.n_codes].astype(np.int64)

    # /gesture ----------------------------------------------------------------------------
    @cached_property
    def codes(self) -> np.ndarray:
        """Searchable codes of the training takes, shape (P,), int64."""
        return self._array("gesture/codes").astype(np.int64)

    @cached_property
    def code_take(self) -> np.ndarray:
        """Take index (into :attr:`takes`) of every searchable code, shape (P,)."""
        return self._array("gesture/take").astype(np.int64)

    @cached_property
    def code_position(self) -> np.ndarray:
        """Code index within its take of every searchable code, shape (P,)."""
        return self._array("gesture/position").astype(np.int64)

    @cached_property
    def candidates(self) -> np.ndarray:
        """Global code indices that can start a 4-code continuation within their take, (N,)."""
        return self._array("gesture/candidates").astype(np.int64)

    @cached_property
    def code_distance(self) -> np.ndarray:
        """Signature distance between codes, shape (K, K), float32."""
        return self._array("gesture/code_distance")

    @cached_property
    def usage(self) -> np.ndarray:
        """Use count of each code over the training takes, shape (K,)."""
        return self._array("gesture/usage").astype(np.int64)

    @property
    def codebook_size(self) -> int:
        return int(self.usage.shape[0])

    @cached_property
    def norm_mean(self) -> np.ndarray:
        return self._array("gesture/norm_mean").astype(np.float32)

    @cached_property
    def norm_std(self) -> np.ndarray:
        return self._array("gesture/norm_std").astype(np.float32)

    # /phase, /audio, /text -----------------------------------------------------------------
    @cached_property
    def phase(self) -> np.ndarray:
        """Per-frame phase features [phase_1..M, amplitude_1..M], shape (8P, 2M), float32."""
        return self._array("phase/features").astype(np.float32)

    @cached_property
    def audio_windows(self) -> np.ndarray:
        """Audio-token window of every searchable code, shape (P, W), int32."""
        return self._array("audio/windows").astype(np.int32)

    @cached_property
    def audio_index(self) -> dict[str, np.ndarray] | None:
        """The stored symbol index of the candidates' audio windows, as its arrays (see
        ``search.SymbolIndex.from_arrays``); None where the file has none (``build-db`` stores
        none for windows of a small alphabet, which the search compares without an index)."""
        if "audio/index" not in self._h5:
            return None
        return {
            k: self._array(f"audio/index/{k}") for k in ("symbols", "offsets", "cells", "width")
        }

    @cached_property
    def text_vectors(self) -> np.ndarray:
        """Distinct context embeddings, shape (U, E), int16 grid units (``search.to_text_grid``).

        Mapped read-only from the open file when stored contiguous (as ``build-db`` writes it):
        at full-BEAT scale the table is 0.8 GB, which a read copies (0.4-1 s), while a search
        of one speaker touches only the rows its candidates use.
        """
        return self._mapped("text/vectors")

    def _mapped(self, name: str) -> np.ndarray:
        """A dataset mapped read-only from the open file when it is stored contiguous (as
        ``build-db`` writes the context table), else read."""
        item = self._h5.get(name)
        offset = _contiguous_offset(item)
        if offset is None:
            return self._array(name)
        start = offset - offset % mmap.ALLOCATIONGRANULARITY
        try:  # the file handle h5py reads, not the path: a rename since open cannot interfere
            mapped = mmap.mmap(
                self._h5.id.get_vfd_handle(),
                offset - start + item.size * item.dtype.itemsize,
                access=mmap.ACCESS_READ,
                offset=start,
            )
        except (OSError, ValueError) as exc:
            raise DatabaseError(
                f"dataset /{name} cannot be read (truncated or damaged?): {exc}",
                path=self.path,
                hint=_REBUILD,
            ) from None
        values = np.frombuffer(mapped, item.dtype, count=item.size, offset=offset - start)
        return values.reshape(item.shape)

    @cached_property
    def text_index(self) -> np.ndarray:
        """Row of :attr:`text_vectors` for every searchable code, shape (P,)."""
        return self._array("text/index").astype(np.int64)

    @cached_property
    def code_has_text(self) -> np.ndarray:
        """Whether a searchable code's take has a transcript, shape (P,), bool."""
        return self._array("text/has_text").astype(bool)

    # /skeleton -----------------------------------------------------------------------------
    @cached_property
    def template(self) -> BvhMotion:
        """The output skeleton with one rest frame (rest values of every channel)."""
        g = self._h5["skeleton"]
        hierarchy = g["hierarchy"][()]
        hierarchy = hierarchy.decode() if isinstance(hierarchy, bytes) else str(hierarchy)
        skeleton = parse_hierarchy(hierarchy.splitlines(), source=f"{self.path}:/skeleton")
        rest = g["rest"][()].astype(np.float32)[None, :]
        return BvhMotion(skeleton, float(g.attrs["frame_time"]), rest)

    @cached_property
    def template_speaker(self) -> int | None:
        """The speaker whose skeleton :attr:`template` is (the speaker of its source take, the
        build's first training take); None where the database does not say."""
        source = self._h5["skeleton"].attrs.get("source")
        source = source.decode() if isinstance(source, bytes) else source
        return next((take.speaker for take in self.takes if take.stem == source), None)

    # speakers ------------------------------------------------------------------------------
    @cached_property
    def speakers(self) -> list[int]:
        """The speakers with searchable (training) takes, ascending."""
        return [int(s) for s in self._array("skeleton/speakers")]

    @cached_property
    def _speaker_offsets(self) -> np.ndarray:
        return self._array("skeleton/offsets").astype(np.float64)

    def check_speaker(self, speaker: int) -> int:
        """``speaker`` as an int, or an :class:`InputError` listing the database's speakers."""
        listed = ", ".join(map(str, self.speakers))
        hint = "choose one of them with --speaker, or leave it out to search them all"
        try:
            value = int(speaker)
        except (TypeError, ValueError):
            value = None
        if value is None or isinstance(speaker, bool) or value != speaker:
            raise InputError(
                f"speaker {speaker!r} is not a whole number (the database's speakers: {listed})",
                hint=hint,
            )
        if value not in self.speakers:
            raise InputError(
                f"has no speaker {value} (its speakers with searchable takes: {listed})",
                path=self.path,
                hint=hint,
            )
        return value

    def speaker_betas(self, speaker: int | None = None) -> np.ndarray | None:
        """A BEAT2 database's body shape of ``speaker`` (that of their first training take),
        shape (300,), float32; None: the first speaker's. None for a database without body
        shapes (BEAT's)."""
        return self._per_speaker("skeleton/betas", speaker)

    def speaker_rest_joints(self, speaker: int | None = None) -> np.ndarray | None:
        """A BEAT2 database's SMPL-X rest joints of ``speaker``'s body shape, in metres, shape
        (55, 3), float64 (the pelvis's rest position is row 0: the npz's ``trans`` is the pelvis
        minus it); None: the first speaker's. None for a database without them (BEAT's)."""
        return self._per_speaker("skeleton/rest_joints", speaker)

    def _per_speaker(self, name: str, speaker: int | None) -> np.ndarray | None:
        if name not in self._h5:
            return None
        row = 0 if speaker is None else self.speakers.index(self.check_speaker(speaker))
        try:
            return self._h5[name][row]
        except (OSError, RuntimeError) as exc:
            raise DatabaseError(
                f"dataset /{name} cannot be read (truncated or damaged?): {exc}",
                path=self.path,
                hint=_REBUILD,
            ) from None

    def speaker_template(self, speaker: int | None = None) -> BvhMotion:
        """The output skeleton of ``speaker`` (:attr:`template` with that speaker's bone
        offsets); None: :attr:`template` itself."""
        if speaker is None:
            return self.template
        offsets = self._speaker_offsets[self.speakers.index(self.check_speaker(speaker))]
        template = self.template
        skeleton = template.skeleton.with_bone_offsets(offsets)
        return BvhMotion(skeleton, template.frame_time, template.values)

    # /motion ------------------------------------------------------------------------------
    @cached_property
    def motion_joints(self) -> list[str]:
        """The joints whose motion is stored for playback (``qpg match --decode frames``): every
        non-root joint that moves in the searchable takes, in skeleton order."""
        return [
            s.decode() if isinstance(s, bytes) else str(s) for s in self._array("motion/joints")
        ]

    @cached_property
    def motion_channels(self) -> np.ndarray:
        """The skeleton channel (column of :attr:`template`'s values) of every stored motion
        value, shape (M,): the three rotation channels of each of :attr:`motion_joints`."""
        return self._array("motion/channels").astype(np.int64)

    @cached_property
    def _motion_frames(self) -> h5py.Dataset:
        return self._h5["motion/frames"]  # looked up once: h5py's lookup costs a millisecond

    @cached_property
    def motion_keys(self) -> ScatteredRows | np.ndarray:
        """Every searchable code's first frame as the search compares it to join one step onto
        the last: each of :attr:`motion_joints`' rotation (quaternion ``w, x, y, z``) and
        angular velocity (rad/s), shape (P, J, 7), float16 (docs/method.md §6.8).

        Stored contiguous (as ``build-db`` writes it), only the rows the search indexes are read
        from the file; otherwise the table is read whole."""
        item = self._h5["motion/keys"]
        offset = _contiguous_offset(item)
        if offset is None or not hasattr(os, "pread"):
            return self._array("motion/keys")
        return ScatteredRows(
            self._h5.id.get_vfd_handle(),  # the handle h5py reads: a rename cannot interfere
            offset,
            item.shape,
            item.dtype,
            name="/motion/keys",
            path=self.path,
        )

    def motion_frames(self, start: int, stop: int) -> np.ndarray:
        """Stored motion of database frames ``start .. stop-1`` (frame ``8p + k`` is frame ``k``
        of searchable code ``p``), shape (stop - start, M), float32: the channel values of
        :attr:`motion_channels` as read from the corpus (degrees), at 60 fps."""
        try:
            return self._motion_frames[start:stop]
        except (OSError, RuntimeError) as exc:
            raise DatabaseError(
                f"dataset /motion/frames cannot be read (truncated or damaged?): {exc}",
                path=self.path,
                hint="rebuild it with qpg build-db",
            ) from None

    def speaker_candidates(self, speaker: int | None = None) -> np.ndarray:
        """The continuation starts (:attr:`candidates`) in ``speaker``'s takes; None: all."""
        if speaker is None:
            return self.candidates
        speaker = self.check_speaker(speaker)
        of_take = np.array([t.speaker == speaker for t in self.takes], dtype=bool)
        return self.candidates[of_take[self.code_take[self.candidates]]]
