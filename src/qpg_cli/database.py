"""The gesture database: one self-contained HDF5 file holding everything ``qpg match`` needs.

The layout is documented in ``docs/db-format.md``. Everything is a plain numeric or string dataset:
model weights included, nothing is ever unpickled, and the corpus is not needed at match time.

Searchable tables cover the training takes only. Their per-code arrays are indexed by a global
code index ``p`` (the takes' codes concatenated in take order), and each training take's motion is
trimmed to whole codes, so code ``p`` covers database frames ``8p .. 8p+7`` of the per-frame tables.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

from . import __version__
from .bvh import BvhMotion, parse_hierarchy
from .errors import DatabaseError
from .models.audio_tokens import windows_pack

SCHEMA_VERSION = 2
FRAMES_PER_CODE = 8
GROUPS = ("takes", "gesture", "phase", "audio", "text", "models", "skeleton")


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


class GestureDatabase:
    """Read access to a database file. Tables are loaded lazily and cached.

    Use :func:`open_database`, which validates the file first.
    """

    def __init__(self, path: Path, h5: h5py.File) -> None:
        self.path = path
        self._h5 = h5
        self.schema_version = int(h5.attrs["schema_version"])
        self.qpg_version = str(h5.attrs.get("qpg_version", "?"))
        self.config: dict = json.loads(h5.attrs.get("config", "{}"))

    def close(self) -> None:
        self._h5.close()

    def __enter__(self) -> GestureDatabase:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def h5(self) -> h5py.File:
        return self._h5

    def _array(self, name: str) -> np.ndarray:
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
        g = self._h5["takes"]
        stems = [s.decode() if isinstance(s, bytes) else str(s) for s in g["stem"][()]]
        splits = [s.decode() if isinstance(s, bytes) else str(s) for s in g["split"][()]]
        cols = [g[k][()] for k in ("speaker", "n_frames", "n_codes", "code_start", "db_start")]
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
        g = self._h5["audio/index"]
        return {k: g[k][()] for k in g}

    @cached_property
    def text_vectors(self) -> np.ndarray:
        """Distinct context embeddings, shape (U, E), int16 grid units (``search.to_text_grid``)."""
        return self._array("text/vectors")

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
    if not path.is_file():
        raise DatabaseError("database file not found", path=path)
    _check_file(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError:
        raise DatabaseError(
            "cannot be opened as HDF5 (truncated or damaged?)",
            path=path,
            hint="rebuild it with qpg build-db",
        ) from None
    try:
        if "schema_version" not in h5.attrs:
            raise DatabaseError(
                "is an HDF5 file but not a qpg database (no schema_version)", path=path
            )
        version = int(h5.attrs["schema_version"])
        if version != SCHEMA_VERSION:
            raise DatabaseError(
                f"has database schema version {version}, this qpg {__version__} reads version "
                f"{SCHEMA_VERSION}",
                path=path,
                hint="rebuild it with this version's qpg build-db",
            )
        if require_complete:
            missing = [g for g in GROUPS if g not in h5]
            if missing:
                raise DatabaseError(
                    f"is incomplete: missing {', '.join('/' + m for m in missing)}",
                    path=path,
                    hint="rebuild it with qpg build-db",
                )
    except BaseException:
        h5.close()
        raise
    return GestureDatabase(path, h5)


def _perplexity(counts: np.ndarray) -> float:
    p = counts[counts > 0] / max(counts.sum(), 1)
    return float(np.exp(-(p * np.log(p)).sum())) if p.size else 0.0


def describe_database(db: GestureDatabase) -> list[str]:
    """The report of ``qpg info``: takes, hours, codebook, model quality, audio and text tables."""
    fps = float(db.config.get("feature_fps", 60))
    lines = [
        f"database  {db.path}",
        f"schema    {db.schema_version} (written by qpg {db.qpg_version})",
    ]
    lines.append(f"corpus    fingerprint {db.fingerprint}, preset {db.config.get('preset', '?')}")
    by: dict[tuple[str, int], list[int]] = {}
    for t in db.takes:
        by.setdefault((t.split, t.speaker), []).append(t.n_frames)
    for split in ("train", "val", "test"):
        rows = [(spk, f) for (s, spk), f in sorted(by.items()) if s == split]
        if not rows:
            lines.append(f"{split:<9} 0 takes")
            continue
        total = sum(sum(f) for _, f in rows)
        per = ", ".join(f"speaker {spk}: {len(f)}" for spk, f in rows)
        lines.append(
            f"{split:<9} {sum(len(f) for _, f in rows)} takes, {total / fps / 3600:.2f} h ({per})"
        )
    usage = db.usage
    used = int((usage > 0).sum())
    lines.append(
        f"codes     {len(db.codes)} searchable ({len(db.candidates)} continuation starts); "
        f"codebook {used}/{len(usage)} used, perplexity {_perplexity(usage):.1f}"
    )
    vq = db.h5["models/vqvae"].attrs
    if "val_error_deg" in vq:
        split = vq.get("error_split", "val")
        baseline = float(vq["baseline_error_deg"])
        lines.append(
            f"vq-vae    reconstruction error {float(vq['val_error_deg']):.2f}° per joint "
            f"({split} takes; mean-pose baseline {baseline:.2f}°), "
            f"{float(vq['val_error_norm']):.4f} in normalised units"
        )
    pae = db.h5["models/pae"].attrs
    if "final_loss" in pae:
        lines.append(
            f"phase     PAE loss {float(pae['final_loss']):.4f}, window {pae.get('window', '?')}"
        )
    windows = db.audio_windows
    tok = db.h5["audio/tokenizer"].attrs.get("name", "?")
    distinct = len(np.unique(windows))
    if "audio/index" in db.h5:
        index = "symbol index stored"
    elif windows_pack(db.audio_windows):
        index = "each distinct window compared once (small alphabet, no symbol index)"
    else:
        index = "symbol index built when loaded (older file)"
    lines.append(f"audio     tokenizer {tok}, {distinct} distinct window symbols, {index}")
    share = float(db.code_has_text.mean()) if len(db.code_has_text) else 0.0
    lines.append(
        f"text      {len(db.text_vectors)} distinct contexts, "
        f"{share:.0%} of codes from takes with text"
    )
    return lines
