"""The database schema: every dataset and attribute the reader relies on, and their rules.

One description, checked in one pass when a file is opened (:mod:`.validate`), so that a
damaged file is refused with one line naming the table instead of failing later, deep in
``qpg match``, with an IndexError. ``docs/db-format.md`` describes the same layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..constants import SPLITS

SCHEMA_VERSION = 5
GROUPS = ("takes", "gesture", "phase", "audio", "text", "models", "skeleton", "motion")

_REBUILD = "rebuild it with qpg build-db"

DIMENSIONS = {
    "n": "takes",
    "C": "codes of all takes",
    "P": "searchable codes",
    "N": "continuation starts",
    "K": "codebook entries",
    "F": "motion features (9 per upper-body joint)",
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
symbol is the length, along that axis, of the first table (in schema order) whose rule names it.
``F`` is 9 × the config's ``upper_body_joints`` where it has them (a BEAT2 database), else 135."""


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
        The file may lack the table (``build-db`` writes ``/audio/index`` only for windows the
        search indexes).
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
    # a BEAT2 database's per speaker body shape (as the first training take's npz has it) and
    # SMPL-X rest joints in metres: what an npz output needs (betas, and trans from the pelvis)
    Table("skeleton/betas", "float32", ("S", 300), finite=True, optional=True, hand_over=False),
    Table(
        "skeleton/rest_joints",
        "float64",
        ("S", 55, 3),
        finite=True,
        optional=True,
        hand_over=False,
    ),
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
    # a BEAT2 database's (qpg_cli.layout); a database without them is a BEAT one
    "layout": "str",
    "upper_body_joints": "str list",
    "hand_joints": "str list",
    "flat_hand_mean": "bool",
    "additional": "bool",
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
