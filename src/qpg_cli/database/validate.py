"""The check at open: one pass over a file against the schema (:mod:`.schema`)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import NoReturn

import h5py
import numpy as np

from .. import __version__
from ..bvh import Skeleton, parse_hierarchy
from ..constants import EMBEDDING_DIM, FEATURE_DIM
from ..errors import BvhError, DatabaseError
from ..layout import layout_of
from ..rotations import EULER_ORDERS
from ..tokens.windows import window_offsets
from .schema import (
    _REBUILD,
    _TOKENIZER_ENTRIES,
    ATTRIBUTES,
    CONFIG_KEYS,
    DIMENSIONS,
    GROUPS,
    MODEL_DTYPES,
    SCHEMA_VERSION,
    TABLES,
    Attribute,
    Table,
)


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
    "str list": "a non-empty list of strings",
    "models source": "an object of strings path, fingerprint and models",
}
"""How messages name each kind of :data:`ATTRIBUTES` and :data:`CONFIG_KEYS`."""


def _is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def _is_number(value: object) -> bool:
    return (_is_int(value) or isinstance(value, float | np.floating)) and bool(np.isfinite(value))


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
        config = attrs.get("config", "{}")  # every build writes it; without it, no key is set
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
        self.dims["F"] = layout_of(parsed).feature_dim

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
    if kind == "str list":
        return isinstance(value, list) and bool(value) and all(isinstance(v, str) for v in value)
    if kind == "models source":  # build-db --models-from: where the models came from
        keys = ("path", "fingerprint", "models")
        return isinstance(value, dict) and all(isinstance(value.get(k), str) for k in keys)
    ints = isinstance(value, list) and all(_is_int(v) for v in value)
    return ints or (kind == "int list or null" and value is None)
