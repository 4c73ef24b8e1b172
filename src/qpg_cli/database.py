"""The gesture database: one self-contained HDF5 file holding everything ``qpg match`` needs.

The layout is documented in ``docs/db-format.md``. Everything is a plain numeric or string dataset:
model weights included, nothing is ever unpickled, and the corpus is not needed at match time.

Searchable tables cover the training takes only. Their per-code arrays are indexed by a global
code index ``p`` (the takes' codes concatenated in take order), and each training take's motion is
trimmed to whole codes, so code ``p`` covers database frames ``8p .. 8p+7`` of the per-frame tables.
"""

from __future__ import annotations

import errno
import json
import mmap
import os
import re
from dataclasses import dataclass
from functools import cached_property
from itertools import pairwise
from pathlib import Path
from typing import NoReturn

import h5py
import numpy as np

from . import __version__
from .bvh import BvhMotion, Skeleton, parse_hierarchy
from .constants import FRAMES_PER_CODE, SPLITS
from .errors import BvhError, DatabaseError, InputError
from .features import FEATURE_DIM
from .inputs import check_input
from .rotations import EULER_ORDERS
from .text import EMBEDDING_DIM
from .tokens.windows import window_offsets, windows_pack

SCHEMA_VERSION = 5
GROUPS = ("takes", "gesture", "phase", "audio", "text", "models", "skeleton", "motion")


def locate_database(db: str | os.PathLike[str] | None = None) -> Path:
    """Find the database to use: ``db``, else ``$QPG_DB``, else the only ``*.h5`` in ``./db/``.

    Raises
    ------
    DatabaseError
        When none is found, or ``./db/`` holds several (they are listed).
    """
    if db is not None:
        path = Path(db)
    elif os.environ.get("QPG_DB"):
        path = Path(os.environ["QPG_DB"])
    else:
        found = sorted(Path("db").glob("*.h5"))
        if not found:
            raise DatabaseError(
                "no database given and none found in ./db/",
                hint="build one with 'qpg build-db CORPUS', or pass --db / set QPG_DB",
            )
        if len(found) > 1:
            names = ", ".join(str(p) for p in found)
            raise DatabaseError(
                f"several databases in ./db/ ({names})", hint="choose one with --db or QPG_DB"
            )
        path = found[0]
    check_input(path, expected="a database file", error=DatabaseError)  # a FIFO, a folder, ...
    if not path.is_file():
        raise DatabaseError("database file not found", path=path, hint="check --db or QPG_DB")
    return path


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
        ``search.SymbolIndex.from_arrays``); None in files written before it was stored."""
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


# The schema ------------------------------------------------------------------------------------
# One description of every dataset and attribute the reader relies on, checked in one pass when
# a file is opened (:class:`_Validator`), so that a damaged file is refused with one line naming
# the table instead of failing later, deep in ``qpg match``, with an IndexError.

_REBUILD = "rebuild it with qpg build-db"

DIMENSIONS = {
    "n": "takes",
    "C": "codes of all takes",
    "P": "searchable codes",
    "N": "continuation starts",
    "K": "codebook entries",
    "F": "motion features",
    "U": "distinct text contexts",
    "T": "text embedding dimensions",
    "E": "audio tokenizer entries per group",
    "W": "symbols per audio window",
    "A": "distinct indexed audio symbols",
    "CH": "skeleton channels",
    "S": "speakers with searchable takes",
    "B": "skeleton offsets (joints and end sites)",
    "J": "stored moving joints",
    "M": "stored motion channels",
}
"""What the symbols of the shape and value rules stand for (error messages name them). ``F``,
``T`` and ``W`` are fixed by this version and ``E`` is read from the stored tokenizer; every other
symbol is the length, along that axis, of the first table (in schema order) whose rule names it."""


@dataclass(frozen=True)
class Table:
    """One dataset of the schema and the rules the reader relies on.

    Attributes
    ----------
    name : str
        Path in the file, e.g. ``"gesture/codes"``.
    dtype : str
        The numpy dtype it must have (``"int16"``, ``"float32"``, ``"bool"``), or ``"str"`` for
        h5py's variable-length strings.
    shape : tuple
        One rule per axis: a number, a symbol of :data:`DIMENSIONS` (``"P"``), a sum or product
        of those (``"8*P"``, ``"A+1"``), or ``"*"`` for any length.
    low, high : int or str, optional
        Integer values must satisfy ``low <= v < high`` (rules like the shape's).
    finite : bool
        Floating values must be finite.
    values : tuple of str, optional
        The strings allowed.
    nonempty : bool
        The table must hold at least one row.
    sampled : bool
        Check the values of a sample of 8-row blocks only: the table is too large to read at open
        (the phase table of a full-BEAT database is 1 GB, and ``qpg match`` reads 16 rows a step).
    optional : bool
        Files written before the table existed lack it.
    hand_over : bool
        The reader reads the table whole, so the array read to check it is handed over instead
        of read a second time.
    """

    name: str
    dtype: str
    shape: tuple[int | str, ...]
    low: int | str | None = None
    high: int | str | None = None
    finite: bool = False
    values: tuple[str, ...] | None = None
    nonempty: bool = False
    sampled: bool = False
    optional: bool = False
    hand_over: bool = True


TABLES: tuple[Table, ...] = (
    Table("takes/stem", "str", ("n",), nonempty=True),
    Table("takes/split", "str", ("n",), values=SPLITS),
    Table("takes/speaker", "int64", ("n",), low=-1),
    Table("takes/n_frames", "int64", ("n",), low=0),
    Table("takes/n_codes", "int64", ("n",), low=0),
    Table("takes/code_start", "int64", ("n",), low=0),
    Table("takes/db_start", "int64", ("n",), low=-1, high="P"),
    # read in slices by take_codes: checked whole (a vectorised min/max), not kept
    Table("takes/codes", "int16", ("C",), low=0, high="K", hand_over=False),
    Table("gesture/codes", "int16", ("P",), low=0, high="K"),
    Table("gesture/take", "int32", ("P",), low=0, high="n"),
    # only the trace reads it (as a time), nothing is indexed by it: not read at open
    Table("gesture/position", "int32", ("P",)),
    # a continuation p .. p+3 lies inside the table
    Table("gesture/candidates", "int64", ("N",), low=0, high="P-3", nonempty=True),
    Table("gesture/usage", "int64", ("K",), low=0, nonempty=True),
    Table("gesture/code_distance", "float32", ("K", "K"), finite=True),
    Table("gesture/norm_mean", "float32", ("F",), finite=True),
    Table("gesture/norm_std", "float32", ("F",), finite=True),
    Table("phase/features", "float32", ("8*P", "*"), finite=True, sampled=True),
    # E*E is the padding symbol, used outside the recording
    Table("audio/windows", "int32", ("P", "W"), low=0, high="E*E+1"),
    Table("audio/index/symbols", "int64", ("A",), low=0, high="E*E+1", optional=True),
    Table("audio/index/offsets", "int64", ("A+1",), low=0, high="N*W+1", optional=True),
    Table("audio/index/cells", "int32", ("N*W",), low=0, high="N*W", optional=True),
    Table("audio/index/width", "int64", (), low="W", high="W+1", optional=True),
    # every int16 is a valid grid value: only shape and type are checked, the table is not read
    Table("text/vectors", "int16", ("U", "T")),
    Table("text/index", "int32", ("P",), low=0, high="U"),
    Table("text/has_text", "bool", ("P",)),
    # the codebook's rows are the codes the decoder accepts; load_module checks the other weights
    Table("models/vqvae/quantizer.codebook", "float32", ("K", "*")),
    Table("skeleton/hierarchy", "str", (), hand_over=False),
    Table("skeleton/rest", "float32", ("CH",), finite=True, hand_over=False),
    # per speaker with searchable takes (ascending), the bone offsets of their first training
    # take: the output skeleton of qpg match --speaker
    Table("skeleton/speakers", "int64", ("S",), low=-1, nonempty=True),
    Table("skeleton/offsets", "float64", ("S", "B", 3), finite=True),
    # the searchable takes' motion for playback (qpg match --decode frames|hybrid): each moving
    # joint's rotation channels as read, 60 fps, rows aligned with the phase table; read in
    # 32-row slices, so sampled at open, never loaded whole
    Table("motion/joints", "str", ("J",), hand_over=False),
    Table("motion/channels", "int64", ("M",), low=0, high="CH", hand_over=False),
    Table("motion/frames", "float32", ("8*P", "M"), finite=True, sampled=True),
    # every searchable code's first frame as the search's join compares it; a few rows read
    # per step, so sampled at open
    Table("motion/keys", "float16", ("P", "J", 7), finite=True, sampled=True, hand_over=False),
)
"""Every dataset the reader uses, in checking order (a symbol is defined before it is used)."""


@dataclass(frozen=True)
class Attribute:
    """One attribute of the schema: ``kind`` is ``"int"``, ``"number"`` (finite), ``"positive"``
    or ``"str"``; an optional one is required when ``needed_with`` is present."""

    group: str
    name: str
    kind: str
    optional: bool = False
    needed_with: str | None = None


ATTRIBUTES: tuple[Attribute, ...] = (
    Attribute("", "qpg_version", "str", optional=True),
    Attribute("audio/tokenizer", "name", "str"),
    Attribute("skeleton", "frame_time", "positive"),
    Attribute("models/vqvae", "val_error_deg", "number", optional=True),
    Attribute("models/vqvae", "baseline_error_deg", "number", True, "val_error_deg"),
    Attribute("models/vqvae", "val_error_norm", "number", True, "val_error_deg"),
    Attribute("models/vqvae", "error_split", "str", optional=True),
    Attribute("models/pae", "final_loss", "number", optional=True),
    Attribute("models/pae", "window", "int", optional=True),
    Attribute("motion", "moving_std_deg", "number"),
)
"""Every attribute the reader uses besides ``schema_version`` and ``config`` (checked first)."""

CONFIG_KEYS = {
    "feature_fps": "positive",
    "compat_euler": "bool",
    "fingerprint": "str",
    "preset": "str",
    "split": "str",
    "speakers": "int list or null",
    "types": "int list",
    "models_from": "models source",
}
"""The keys of the ``config`` JSON the reader uses (all optional) and the kind of their values."""

MODEL_DTYPES = (np.dtype(np.float32), np.dtype(np.int64))
"""The types of every model weight (``models.weights.save_module``)."""

# Entries per group of each tokenizer kind, read from its arrays: the schema check stays a read
# of shapes, with no tokenizer module imported; ``qpg match`` rebuilds the tokenizer and checks
# it when it loads it.
_TOKENIZER_ENTRIES = {
    "stroke-prosody-v1": ("levels", 1, lambda shape: max(2, shape[0] + 1)),
    "kmeans-envelope-prosody-v1": ("centroids_0", 2, lambda shape: shape[0]),
}


def _rule_value(rule: int | str, dims: dict[str, int]) -> int | None:
    """The value of a shape or bound rule: a number, a symbol, or ``+``, ``-``, ``*`` of those
    (no parentheses, ``*`` first); None while one of its symbols is not known."""
    if isinstance(rule, int):
        return rule
    total = 0
    for sign, term in re.findall(r"([+-]?)([^+-]+)", rule.replace(" ", "")):
        value = 1
        for factor in term.split("*"):
            known = int(factor) if factor.isdigit() else dims.get(factor)
            if known is None:
                return None
            value *= known
        total += -value if sign == "-" else value
    return total


def _symbols(rules: tuple[int | str | None, ...]) -> list[str]:
    """The symbols named by some rules, once each, in order."""
    found: list[str] = []
    for rule in rules:
        if isinstance(rule, str):
            found += [s for s in re.findall(r"[A-Za-z]+", rule) if s not in found]
    return found


def _describe(value: object) -> str:
    """How an attribute's value reads in a message: its kind and a short form of it."""
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    if isinstance(value, str | bytes):
        kind = "a string" if isinstance(value, str) else "bytes"
        text = value if isinstance(value, str) else value.decode("utf-8", "replace")
        return f"{kind} ({text[:40]!r})"
    if isinstance(value, np.generic):
        value = value.item()
    kind = {bool: "a boolean", int: "an integer", float: "a number"}.get(type(value), "a")
    if kind == "a":
        return f"a {type(value).__name__}"
    return f"{kind} ({value!r})"


_KIND_TEXT = {
    "int": "an integer",
    "number": "a finite number",
    "positive": "a positive number",
    "str": "a string",
    "bool": "true or false",
    "int list": "a list of integers",
    "int list or null": "a list of integers or null",
    "models source": "an object of strings path, fingerprint and models",
}
"""How messages name each kind of :data:`ATTRIBUTES` and :data:`CONFIG_KEYS`."""


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _is_number(value: object) -> bool:
    return (_is_int(value) or isinstance(value, float | np.floating)) and bool(np.isfinite(value))


def _lock_errno(exc: OSError) -> int | None:
    """The errno of a failed file lock (``unable to lock file, errno = 11``), else None."""
    if isinstance(exc, BlockingIOError):
        return errno.EAGAIN
    found = re.search(r"unable to lock file, errno = (\d+)", str(exc))
    return int(found.group(1)) if found else None


class _Validator:
    """One pass over an open file against :data:`TABLES`, :data:`ATTRIBUTES` and
    :data:`CONFIG_KEYS`; :meth:`run` raises a :class:`DatabaseError` naming the first problem.

    Cheap at open: metadata first (links, types, shapes), then one vectorised min/max per
    integer table (the reader reads those tables whole anyway, and gets the arrays read here),
    a sample of the phase table, and the text vectors not at all.
    """

    def __init__(self, h5: h5py.File, path: Path, *, complete: bool) -> None:
        self.h5 = h5
        self.path = path
        self.complete = complete
        self.dims: dict[str, int] = {
            "F": FEATURE_DIM,
            "T": EMBEDDING_DIM,
            "W": len(window_offsets()),
        }
        self.datasets: dict[str, h5py.Dataset] = {}
        self.read: dict[str, np.ndarray] = {}

    def fail(self, message: str, hint: str | None = _REBUILD) -> NoReturn:
        raise DatabaseError(message, path=self.path, hint=hint)

    def run(self) -> dict[str, np.ndarray]:
        """Check everything; return the arrays read that the reader reads whole, by name."""
        self._root()
        self._links()
        if self.complete:
            missing = [g for g in GROUPS if not isinstance(self._get(g), h5py.Group)]
            if missing:
                self.fail(f"is incomplete: missing {', '.join('/' + m for m in missing)}")
        for table in TABLES:
            self._structure(table)
        for attribute in ATTRIBUTES:
            self._attribute(attribute)
        self._models()
        self._tokenizer()
        for table in TABLES:
            self._values(table)
        self._relations()
        return {t.name: self.read[t.name] for t in TABLES if t.hand_over and t.name in self.read}

    def _get(self, name: str) -> h5py.Group | h5py.Dataset | None:
        """The object at ``name``, or None where it or a group on its way is missing (or is a
        dataset, or a dangling soft link)."""
        item: h5py.Group | h5py.Dataset | None = self.h5
        for part in name.split("/"):
            if not isinstance(item, h5py.Group):
                return None
            item = item.get(part)
        return item

    def _where(self, rules: tuple[int | str | None, ...]) -> str:
        """``P = 2400 searchable codes, W = 11 symbols per audio window`` for the rules' symbols."""
        parts = [
            f"{s} = {self.dims[s]} {DIMENSIONS.get(s, '')}".rstrip()
            for s in _symbols(rules)
            if s in self.dims
        ]
        return "; " + ", ".join(parts) if parts else ""

    # root attributes, links, groups ----------------------------------------------------------
    def _root(self) -> None:
        """``schema_version`` (an integer, this version's) and ``config`` (a JSON object whose
        keys of :data:`CONFIG_KEYS` have their kinds)."""
        attrs = self.h5.attrs
        if "schema_version" not in attrs:
            self.fail("is an HDF5 file but not a qpg database (no schema_version)", hint=None)
        version = attrs["schema_version"]
        if not _is_int(version):
            self.fail(f"attribute schema_version is {_describe(version)}, expected an integer")
        if int(version) != SCHEMA_VERSION:
            self.fail(
                f"has database schema version {int(version)}, this qpg {__version__} reads "
                f"version {SCHEMA_VERSION}",
                hint="rebuild it with this version's qpg build-db",
            )
        config = attrs.get("config", "{}")  # every build writes it; a file without was read
        if isinstance(config, bytes):
            try:
                config = config.decode("utf-8")
            except UnicodeDecodeError:
                self.fail("attribute config is not UTF-8 text")
        if not isinstance(config, str):
            self.fail(f"attribute config is {_describe(config)}, expected JSON text")
        try:
            parsed = json.loads(config)
        except ValueError as exc:
            self.fail(f"attribute config is not valid JSON: {exc}")
        if not isinstance(parsed, dict):
            self.fail(f"attribute config is JSON {type(parsed).__name__}, expected an object")
        for key, kind in CONFIG_KEYS.items():
            if key in parsed and not _config_value_ok(parsed[key], kind):
                self.fail(
                    f"config key {key!r} is {_describe(parsed[key])}, expected {_KIND_TEXT[kind]}"
                )

    def _links(self) -> None:
        """Refuse links to other files: a database is one self-contained file. HDF5 lists every
        link of the file's groups in one call (under a millisecond: no object is opened)."""
        found: list[tuple[str, int]] = []

        def visit(name: bytes, info: h5py.h5l.LinkInfo) -> None:
            if info.type not in (h5py.h5l.TYPE_HARD, h5py.h5l.TYPE_SOFT):
                found.append((name.decode("utf-8", "replace"), info.type))
            return None  # go on

        try:
            self.h5.id.links.visit(visit, info=True)
        except (OSError, RuntimeError) as exc:
            self.fail(f"its groups cannot be listed (truncated or damaged?): {exc}")
        if found:
            name, kind = found[0]
            link = self.h5.get(name, getlink=True)
            if isinstance(link, h5py.ExternalLink):
                target = f"a link to {link.path} in another file, {link.filename}"
            else:
                target = f"a link of type {kind} (not one HDF5 resolves within the file)"
            self.fail(f"/{name} is {target}: a database must be one self-contained file")

    def _own_data(self, item: h5py.Dataset, name: str) -> None:
        """Refuse a dataset whose data lies in other files (external storage, virtual)."""
        dcpl = item.id.get_create_plist()  # one property list for both questions
        if dcpl.get_layout() == h5py.h5d.VIRTUAL or dcpl.get_external_count():
            self.fail(
                f"dataset {name} keeps its data in other files: a database must be one "
                "self-contained file"
            )

    def _structure(self, t: Table) -> None:
        """Presence, type and shape (metadata only); binds the symbols the table defines."""
        item = self._get(t.name)
        if item is None:
            if t.optional or (not self.complete and t.name.split("/")[0] not in self.h5):
                return
            self.fail(f"dataset /{t.name} is missing")
        if not isinstance(item, h5py.Dataset):
            self.fail(f"/{t.name} is a group, expected a dataset")
        if t.dtype == "str":
            ok = h5py.check_string_dtype(item.dtype) is not None
        else:
            ok = item.dtype == np.dtype(t.dtype)
        if not ok:
            have = "strings" if h5py.check_string_dtype(item.dtype) else str(item.dtype)
            self.fail(f"dataset /{t.name} holds {have}, expected {t.dtype}")
        shape = item.shape  # None for an empty dataspace
        expected = "(" + ", ".join(map(str, t.shape)) + ("," if len(t.shape) == 1 else "") + ")"
        if shape is None or len(shape) != len(t.shape):
            axes = f"{len(t.shape)} ax{'i' if len(t.shape) == 1 else 'e'}s"
            self.fail(
                f"dataset /{t.name} has shape {shape}, expected {axes} {expected}"
                f"{self._where(t.shape)}"
            )
        for size, rule in zip(shape, t.shape, strict=True):
            if rule == "*":
                continue
            if isinstance(rule, str) and rule.isalpha() and rule not in self.dims:
                self.dims[rule] = int(size)
                continue
            want = _rule_value(rule, self.dims)
            if want is not None and want != size:
                self.fail(
                    f"dataset /{t.name} has shape {shape}, expected {expected}"
                    f"{self._where(t.shape)}"
                )
        if t.nonempty and item.size == 0:
            self.fail(f"dataset /{t.name} is empty")
        self._own_data(item, f"/{t.name}")
        self.datasets[t.name] = item

    def _attribute(self, a: Attribute) -> None:
        group = self._get(a.group) if a.group else self.h5
        if not isinstance(group, h5py.Group):
            if self.complete:
                self.fail(f"group /{a.group} is missing")
            return
        where = f"attribute {a.name} of /{a.group}" if a.group else f"attribute {a.name}"
        if a.name not in group.attrs:
            if a.optional and (a.needed_with is None or a.needed_with not in group.attrs):
                return
            self.fail(f"{where} is missing")
        value = group.attrs[a.name]
        ok = {
            "int": _is_int,
            "number": _is_number,
            "positive": lambda v: _is_number(v) and v > 0,
            "str": lambda v: isinstance(v, str),
        }[a.kind](value)
        if not ok:
            self.fail(f"{where} is {_describe(value)}, expected {_KIND_TEXT[a.kind]}")

    def _models(self) -> None:
        """Every model weight is float32 or int64 (their names and shapes need the model class:
        ``models.weights.load_module`` checks them when a model is loaded)."""
        for name in ("models/vqvae", "models/pae"):
            group = self._get(name)
            if not isinstance(group, h5py.Group):
                if self.complete:
                    self.fail(f"group /{name} is missing")
                continue
            for key in group:
                item = group.get(key)
                if not isinstance(item, h5py.Dataset):
                    continue
                if item.dtype not in MODEL_DTYPES:
                    self.fail(f"weights /{name}/{key} are {item.dtype}, expected float32 or int64")
                self._own_data(item, f"/{name}/{key}")

    def _tokenizer(self) -> None:
        """Defines ``E``, the tokenizer's entries per group, which bounds the window symbols."""
        group = self._get("audio/tokenizer")
        if not isinstance(group, h5py.Group):
            if self.complete:
                self.fail("group /audio/tokenizer is missing")
            return
        for key in group:
            item = group.get(key)
            if not isinstance(item, h5py.Dataset):
                self.fail(f"/audio/tokenizer/{key} is missing or a group, expected a dataset")
            self._own_data(item, f"/audio/tokenizer/{key}")
        kind = group.attrs["name"]
        if kind not in _TOKENIZER_ENTRIES:
            self.fail(
                f"audio tokenizer {kind!r} is unknown to this version (knows "
                f"{sorted(_TOKENIZER_ENTRIES)})",
                hint="rebuild it with this version's qpg build-db",
            )
        key, ndim, entries = _TOKENIZER_ENTRIES[kind]
        item = group.get(key)
        if item is None or item.ndim != ndim:
            shape = None if item is None else item.shape
            self.fail(
                f"audio tokenizer table /audio/tokenizer/{key} is missing or has shape {shape}"
            )
        self.dims["E"] = entries(item.shape)

    # values -----------------------------------------------------------------------------------
    def _array(self, name: str, rows: np.ndarray | None = None) -> np.ndarray:
        try:
            return self.datasets[name][()] if rows is None else self.datasets[name][rows]
        except (OSError, RuntimeError) as exc:
            self.fail(f"dataset /{name} cannot be read (truncated or damaged?): {exc}")

    def _values(self, t: Table) -> None:
        """The table's value rules (strings, range, finiteness), on the data read once."""
        item = self.datasets.get(t.name)
        checks = t.low is not None or t.high is not None or t.finite or t.values is not None
        if item is None or not (checks or t.dtype == "str"):
            return
        rows = None
        if t.sampled and item.shape[0] > 8 * 64:
            # 64 blocks of 8 rows spread over the table (the first and last included)
            starts = np.linspace(0, item.shape[0] // 8 - 1, 64).astype(np.int64)  # distinct
            rows = (8 * starts[:, None] + np.arange(8)).ravel()
        data = self._array(t.name, rows)
        if not t.sampled:
            self.read[t.name] = data
        flat = np.asarray(data).reshape(-1)
        if t.dtype == "str":
            for i, s in enumerate(flat):
                try:
                    text = s.decode("utf-8") if isinstance(s, bytes) else str(s)
                except UnicodeDecodeError:
                    self.fail(f"dataset /{t.name} holds text that is not UTF-8 at index {i}")
                if t.values is not None and text not in t.values:
                    self.fail(
                        f"dataset /{t.name} holds {text!r} at index {i}, expected one of "
                        f"{', '.join(t.values)}"
                    )
        if t.low is not None or t.high is not None:
            low = _rule_value(t.low, self.dims) if t.low is not None else None
            high = _rule_value(t.high, self.dims) if t.high is not None else None
            if flat.size and (
                (low is not None and flat.min() < low) or (high is not None and flat.max() >= high)
            ):
                bad = (flat < low) if low is not None else np.zeros(flat.shape, bool)
                if high is not None:
                    bad |= flat >= high
                i = int(np.flatnonzero(bad)[0])
                at = _index_text(i, np.shape(data))
                span = f"{'' if low is None else low} .. {'' if high is None else high - 1}"
                self.fail(
                    f"dataset /{t.name} holds {flat[i]} at {at}, outside {span}"
                    f"{self._where((t.low, t.high))}"
                )
        if t.finite and flat.size and not np.isfinite(flat).all():
            i = int(np.flatnonzero(~np.isfinite(flat))[0])
            row = int(rows[i // int(np.prod(data.shape[1:]))]) if rows is not None else None
            at = f"row {row}" if row is not None else _index_text(i, data.shape)
            self.fail(f"dataset /{t.name} holds a non-finite value ({flat[i]}) at {at}")

    def _relations(self) -> None:
        """The few rules between tables: each take's codes inside ``/takes/codes`` and, when
        searchable, inside the searchable tables; the rest pose has the skeleton's channels."""
        r = self.read
        if all(f"takes/{k}" in r for k in ("stem", "code_start", "n_codes", "db_start")):
            counts, db = r["takes/n_codes"], r["takes/db_start"]
            for start, applies, symbol, table in (
                (r["takes/code_start"], np.ones(len(db), dtype=bool), "C", "/takes/codes"),
                (db, db >= 0, "P", "the searchable tables"),
            ):
                limit = self.dims.get(symbol)
                bad = (
                    np.flatnonzero(applies & (start + counts > limit)) if limit is not None else []
                )
                if len(bad):
                    i = int(bad[0])
                    stem = r["takes/stem"][i]
                    stem = stem.decode() if isinstance(stem, bytes) else str(stem)
                    self.fail(
                        f"take {i} ({stem}) has codes {start[i]} .. {start[i] + counts[i] - 1}, "
                        f"past the end of {table} ({symbol} = {limit} codes)"
                    )
        if "skeleton/hierarchy" in r and "CH" in self.dims:
            text = r["skeleton/hierarchy"]
            text = text.decode() if isinstance(text, bytes) else str(text)
            try:
                skeleton = parse_hierarchy(text.splitlines(), source=f"{self.path}:/skeleton")
            except BvhError as exc:
                self.fail(f"dataset /skeleton/hierarchy is not a BVH hierarchy: {exc.message}")
            if skeleton.num_channels != self.dims["CH"]:
                self.fail(
                    f"dataset /skeleton/rest holds {self.dims['CH']} values, the skeleton's "
                    f"hierarchy declares {skeleton.num_channels} channels"
                )
            bones = len(skeleton.bone_offsets())
            if "B" in self.dims and self.dims["B"] != bones:
                self.fail(
                    f"dataset /skeleton/offsets holds {self.dims['B']} offsets per speaker, the "
                    f"skeleton's hierarchy has {bones} (joints and end sites)"
                )
            if "motion/joints" in r and "motion/channels" in r:
                self._motion_channels(skeleton, r["motion/joints"], r["motion/channels"])
        if "skeleton/speakers" in r and "takes/speaker" in r and "takes/db_start" in r:
            stored = r["skeleton/speakers"]
            searchable = np.unique(r["takes/speaker"][r["takes/db_start"] >= 0])
            if not np.array_equal(stored, searchable):
                self.fail(
                    f"dataset /skeleton/speakers holds {stored.tolist()}, the speakers with "
                    f"searchable takes are {searchable.tolist()}"
                )

    def _motion_channels(
        self, skeleton: Skeleton, joints: np.ndarray, channels: np.ndarray
    ) -> None:
        """``/motion/channels`` are the three rotation channels of each ``/motion/joints`` joint
        (a non-root joint of the skeleton with a Tait-Bryan order), in joint order."""
        names = [s.decode() if isinstance(s, bytes) else str(s) for s in joints]
        expected: list[int] = []
        for name in names:
            if name not in skeleton.names or skeleton.joints[skeleton.index(name)].parent < 0:
                self.fail(f"dataset /motion/joints names {name!r}, not a joint of the skeleton")
            if skeleton.joints[skeleton.index(name)].rotation_order not in EULER_ORDERS:
                self.fail(f"dataset /motion/joints names {name!r}, which has no 3 rotations")
            expected += [int(c) for c in skeleton.rotation_columns(name)]
        if not np.array_equal(np.asarray(channels), np.asarray(expected, dtype=np.int64)):
            self.fail(
                "dataset /motion/channels does not list the rotation channels of the joints of "
                "/motion/joints"
            )


def _index_text(i: int, shape: tuple[int, ...]) -> str:
    """``index 5`` or ``index (3, 4)``: where flat index ``i`` lies in an array of ``shape``."""
    if len(shape) <= 1:
        return f"index {i}"
    return f"index {tuple(int(k) for k in np.unravel_index(i, shape))}"


def _config_value_ok(value: object, kind: str) -> bool:
    if kind == "positive":
        return _is_number(value) and value > 0
    if kind == "bool":
        return isinstance(value, bool)
    if kind == "str":
        return isinstance(value, str)
    if kind == "models source":  # build-db --models-from: where the models came from
        keys = ("path", "fingerprint", "models")
        return isinstance(value, dict) and all(isinstance(value.get(k), str) for k in keys)
    ints = isinstance(value, list) and all(_is_int(v) for v in value)
    return ints or (kind == "int list or null" and value is None)


def _check_file(path: Path) -> None:
    try:
        with open(path, "rb") as fh:
            magic = fh.read(8)
    except OSError as exc:
        raise DatabaseError(f"cannot be read: {exc.strerror}", path=path) from None
    if magic != b"\x89HDF\r\n\x1a\n":
        raise DatabaseError(
            "is not an HDF5 file, so not a qpg database",
            path=path,
            hint="build one with qpg build-db",
        )


def open_database(
    path: str | os.PathLike[str], *, require_complete: bool = True
) -> GestureDatabase:
    """Open and validate a database file.

    Raises
    ------
    DatabaseError
        For a missing, truncated or foreign file, or one of another schema version (both named).
    """
    path = Path(path)
    check_input(path, expected="a database file", error=DatabaseError)  # never opened: no hang
    if not path.is_file():
        raise DatabaseError("database file not found", path=path)
    _check_file(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise _open_error(path, exc) from None
    try:
        tables = _Validator(h5, path, complete=require_complete).run()
    except BaseException:
        h5.close()
        raise
    return GestureDatabase(path, h5, tables=tables)


def _open_error(path: Path, exc: OSError) -> DatabaseError:
    """Why HDF5 could not open a file that starts like one: a lock held by another process
    (the file may be healthy: never advise a rebuild for that), else truncation or damage."""
    code = _lock_errno(exc)
    if code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
        return DatabaseError(
            "is locked: another process has it open for writing (a qpg build-db still running, "
            "or another program)",
            path=path,
            hint="wait until that process has closed it, then try again: the file itself may "
            "well be fine",
        )
    if code is not None:
        return DatabaseError(
            f"cannot be locked for reading: {os.strerror(code)} (the file system may not "
            "support locks)",
            path=path,
            hint="set HDF5_USE_FILE_LOCKING=FALSE to read it without a lock",
        )
    return DatabaseError(
        "cannot be opened as HDF5 (truncated or damaged?)",
        path=path,
        hint="rebuild it with qpg build-db",
    )


def _perplexity(counts: np.ndarray) -> float:
    p = counts[counts > 0] / max(counts.sum(), 1)
    return float(np.exp(-(p * np.log(p)).sum())) if p.size else 0.0


def database_summary(db: GestureDatabase) -> dict:
    """What ``qpg info`` reports, as plain JSON-ready values (``qpg serve``'s ``GET /v1/info``).

    Returns
    -------
    dict
        ``database``, ``schema_version``, ``qpg_version``, ``fingerprint``, ``preset``;
        ``models_from`` (``build-db --models-from``: the source database's ``path``, corpus
        ``fingerprint`` and ``models`` digest, or None for models trained on this corpus);
        ``splits`` (per split: takes, hours, takes per speaker); ``speakers`` (per speaker with
        searchable takes, for ``--speaker``: its searchable takes and hours of searchable
        motion); ``codes``
        (searchable codes, continuation starts, codebook size and use, perplexity); ``vqvae``
        and ``phase`` (model quality, or None when not recorded); ``audio`` (tokenizer, distinct
        window symbols, how windows are compared); ``text`` (distinct contexts, share of codes
        from takes with text); ``motion`` (the playback motion, :func:`motion_storage`).
    """
    fps = float(db.config.get("feature_fps", 60))
    by: dict[tuple[str, int], list[int]] = {}
    for t in db.takes:
        by.setdefault((t.split, t.speaker), []).append(t.n_frames)
    splits = {}
    for split in SPLITS:
        rows = [(spk, f) for (s, spk), f in sorted(by.items()) if s == split]
        splits[split] = {
            "takes": sum(len(f) for _, f in rows),
            "hours": sum(sum(f) for _, f in rows) / fps / 3600,
            "speakers": [{"speaker": spk, "takes": len(f)} for spk, f in rows],
        }
    speakers = []
    for speaker in db.speakers:
        own = [t for t in db.takes if t.db_start >= 0 and t.speaker == speaker]
        frames = sum(t.n_codes for t in own) * FRAMES_PER_CODE  # trimmed to whole codes
        speakers.append({"speaker": speaker, "takes": len(own), "hours": frames / fps / 3600})
    usage = db.usage
    vq = db.h5["models/vqvae"].attrs
    vqvae = None
    if "val_error_deg" in vq:
        vqvae = {
            "error_deg": float(vq["val_error_deg"]),
            "error_split": str(vq.get("error_split", "val")),
            "baseline_error_deg": float(vq["baseline_error_deg"]),
            "error_norm": float(vq["val_error_norm"]),
        }
    pae = db.h5["models/pae"].attrs
    phase = None
    if "final_loss" in pae:
        window = pae.get("window")
        phase = {
            "loss": float(pae["final_loss"]),
            "window": None if window is None else int(window),
        }
    windows = db.audio_windows
    if "audio/index" in db.h5:
        compare = "symbol-index"
    elif windows_pack(windows):
        compare = "distinct-windows"
    else:
        compare = "index-on-load"
    return {
        "database": str(db.path),
        "schema_version": db.schema_version,
        "qpg_version": db.qpg_version,
        "fingerprint": db.fingerprint,
        "preset": str(db.config.get("preset", "?")),
        "models_from": db.config.get("models_from"),
        "splits": splits,
        "speakers": speakers,
        "codes": {
            "searchable": len(db.codes),
            "continuation_starts": len(db.candidates),
            "codebook_size": len(usage),
            "codebook_used": int((usage > 0).sum()),
            "perplexity": _perplexity(usage),
        },
        "vqvae": vqvae,
        "phase": phase,
        "audio": {
            "tokenizer": str(db.h5["audio/tokenizer"].attrs.get("name", "?")),
            "distinct_window_symbols": len(np.unique(windows)),
            "compare": compare,
        },
        "text": {
            "contexts": len(db.text_vectors),
            "share_with_text": float(db.code_has_text.mean()) if len(db.code_has_text) else 0.0,
        },
        "motion": motion_storage(db),
    }


def motion_storage(db: GestureDatabase) -> dict:
    """What the stored motion costs: ``joints`` (names), ``channels``, ``hours`` of searchable
    motion, ``bytes`` on disk of the frames (compressed) and the search's join keys together,
    ``frame_bytes`` and ``key_bytes`` of each, and ``bytes_per_hour`` of motion."""
    frames = db.h5["motion/frames"]
    hours = frames.shape[0] / float(db.config.get("feature_fps", 60)) / 3600
    frame_bytes = int(frames.id.get_storage_size())
    keys = int(db.h5["motion/keys"].id.get_storage_size())
    return {
        "joints": db.motion_joints,
        "channels": int(frames.shape[1]),
        "moving_std_deg": float(db.h5["motion"].attrs["moving_std_deg"]),
        "hours": hours,
        "bytes": frame_bytes + keys,
        "frame_bytes": frame_bytes,
        "key_bytes": keys,
        "bytes_per_hour": (frame_bytes + keys) / hours if hours > 0 else 0.0,
    }


#: How ``qpg info`` words each way of comparing audio windows (``database_summary``'s ``compare``).
_COMPARE_TEXT = {
    "symbol-index": "symbol index stored",
    "distinct-windows": "each distinct window compared once (small alphabet, no symbol index)",
    "index-on-load": "symbol index built when loaded (older file)",
}


def describe_database(db: GestureDatabase) -> list[str]:
    """The report of ``qpg info``: takes, hours, codebook, model quality, audio and text tables."""
    s = database_summary(db)
    lines = [
        f"database  {s['database']}",
        f"schema    {s['schema_version']} (written by qpg {s['qpg_version']})",
        f"corpus    fingerprint {s['fingerprint']}, preset {s['preset']}",
    ]
    if (source := s["models_from"]) is not None:
        lines.append(
            f"models    from {source['path']} (corpus fingerprint {source['fingerprint']}, "
            f"models {source['models']})"
        )
    else:
        lines.append("models    trained on this corpus")
    for split, row in s["splits"].items():
        if not row["speakers"]:
            lines.append(f"{split:<9} 0 takes")
            continue
        per = ", ".join(f"speaker {r['speaker']}: {r['takes']}" for r in row["speakers"])
        lines.append(f"{split:<9} {row['takes']} takes, {row['hours']:.2f} h ({per})")
    per = ", ".join(
        f"{r['speaker']} ({r['hours']:.3g} h, {r['takes']} take{'' if r['takes'] == 1 else 's'})"
        for r in s["speakers"]
    )
    lines.append(f"speakers  {len(s['speakers'])} with searchable motion (--speaker): {per}")
    c = s["codes"]
    lines.append(
        f"codes     {c['searchable']} searchable ({c['continuation_starts']} continuation starts); "
        f"codebook {c['codebook_used']}/{c['codebook_size']} used, "
        f"perplexity {c['perplexity']:.1f}"
    )
    if (vq := s["vqvae"]) is not None:
        lines.append(
            f"vq-vae    reconstruction error {vq['error_deg']:.2f}° per joint "
            f"({vq['error_split']} takes; mean-pose baseline {vq['baseline_error_deg']:.2f}°), "
            f"{vq['error_norm']:.4f} in normalised units"
        )
    if (pae := s["phase"]) is not None:
        window = "?" if pae["window"] is None else pae["window"]
        lines.append(f"phase     PAE loss {pae['loss']:.4f}, window {window}")
    a = s["audio"]
    lines.append(
        f"audio     tokenizer {a['tokenizer']}, {a['distinct_window_symbols']} distinct window "
        f"symbols, {_COMPARE_TEXT[a['compare']]}"
    )
    t = s["text"]
    lines.append(
        f"text      {t['contexts']} distinct contexts, "
        f"{t['share_with_text']:.0%} of codes from takes with text"
    )
    m = s["motion"]
    lines.append(
        f"motion    {len(m['joints'])} moving joints ({m['channels']} channels, std over "
        f"{m['moving_std_deg']:g}°) stored for --decode frames|hybrid and the search's joins: "
        f"{m['bytes'] / 1e6:.2f} MB ({m['key_bytes'] / 1e6:.2f} MB of join keys), "
        f"{m['bytes_per_hour'] / 1e6:.1f} MB per hour of motion"
    )
    return lines
