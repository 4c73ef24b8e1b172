"""What a search reads: the tables of one database, the query of one utterance, and the
per-code minima the engines hand the step loop."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from ..tokens.windows import windows_pack, windows_to_strings
from .order import stable_order, stable_rank
from .symbols import SymbolIndex
from .text_blocks import TextBlocks


@dataclass
class SearchTables:
    """Path-independent tables of one database, prepared once per ``qpg match``.

    Attributes
    ----------
    codes : (P,) int64
        Code of every searchable database position (training takes concatenated).
    candidates : (N,) int64
        Positions that can start a 4-code continuation inside their take, in database order.
    code_distance : (K, K) float32
        Signature distance between codes.
    usage : (K,) int64
        Code use counts over the training takes.
    phase : (8P, 2M) array-like
        Per-frame phase features; position ``p`` covers rows ``8p .. 8p+7``. Only such 8-row
        slices are read (two per step), so an h5py dataset serves without loading the table.
    audio_windows : (P, W) int32
        Audio-token window of every position.
    text_vectors : (U, E) int16
        Distinct context vectors on the text grid (:func:`to_text_grid`); ``text_index`` (P,)
        maps positions to rows.
    keys : (P, J, 7) array-like
        Each position's first frame as the join compares it: every stored joint's rotation
        (quaternion) and angular velocity (rad/s). Only the rows a step compares are indexed
        (an int array at a time), so rows read from the file on demand serve
        (:class:`~qpg_cli.database.ScatteredRows`).

    The audio symbol index (:attr:`symbol_index`) is built on first use, unless one stored with
    the database is handed over with :meth:`use_index`. What only one modality needs (the
    distinct windows, the text blocks) is prepared on its first use, for the candidates only, so
    that a search of one speaker's candidates costs in proportion to them.
    """

    codes: np.ndarray
    candidates: np.ndarray
    code_distance: np.ndarray
    usage: np.ndarray
    phase: np.ndarray
    audio_windows: np.ndarray
    text_vectors: np.ndarray
    text_index: np.ndarray
    keys: np.ndarray
    cand_code: np.ndarray = field(init=False)
    order: np.ndarray = field(init=False)
    present: np.ndarray = field(init=False)
    seg_start: np.ndarray = field(init=False)
    freq_rank: np.ndarray = field(init=False)
    seg_of: np.ndarray = field(init=False)
    _strings: np.ndarray | None = field(init=False, default=None)
    _made: np.ndarray | None = field(init=False, default=None)
    _rows: np.ndarray | None = field(init=False, default=None)
    _positions: np.ndarray | None = field(init=False, default=None)
    _index: SymbolIndex | None = field(init=False, default=None)
    _distinct: tuple[np.ndarray, np.ndarray] | None = field(init=False, default=None)
    _packs: bool | None = field(init=False, default=None)
    _pairs: tuple[np.ndarray, np.ndarray] | None = field(init=False, default=None)
    _text: TextBlocks | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.codes = np.asarray(self.codes, dtype=np.int64)
        self.candidates = np.asarray(self.candidates, dtype=np.int64)
        if self.candidates.size == 0:
            raise ValueError("the database has no position with a 4-code continuation")
        self.cand_code = self.codes[self.candidates]
        k = self.code_distance.shape[0]
        self.order, grouped = stable_order(self.cand_code, max(k, int(self.cand_code.max()) + 1))
        self.seg_start = np.flatnonzero(np.r_[True, grouped[1:] != grouped[:-1]])
        self.present = grouped[self.seg_start]
        sizes = np.diff(np.append(self.seg_start, len(self.order)))
        self.seg_of = np.repeat(np.arange(len(self.present), dtype=np.int32), sizes)
        usage = np.asarray(self.usage, dtype=np.float64)
        g = 1.0 - usage / max(usage.sum(), 1.0)
        self.freq_rank = np.full(k, k, dtype=np.int64)
        self.freq_rank[self.present] = stable_rank(g[self.present])

    def use_index(self, index: SymbolIndex) -> None:
        """Use a stored symbol index of the candidates' windows (:func:`candidate_windows`).

        Raises
        ------
        ValueError
            If it does not have their shape, or a spot check of 64 of its symbols against the
            windows fails (an index of other windows would silently change every audio distance).
        """
        windows = np.asarray(self.audio_windows)
        n, width = len(self.candidates), windows.shape[1]
        if index.width != width or len(index.cells) != n * width:
            raise ValueError(
                f"the symbol index covers {len(index.cells)} cells of width {index.width}, "
                f"the candidates' windows are {n} × {width}"
            )
        if len(index.symbols):
            picks = np.unique(np.linspace(0, len(index.symbols) - 1, 64).astype(np.int64))
            lo, hi = index.offsets[picks], index.offsets[picks + 1]
            cells = np.concatenate([index.cells[a:b] for a, b in zip(lo, hi, strict=True)])
            rows, cols = np.divmod(cells.astype(np.int64), width)
            found = windows[self.sorted_positions[rows], cols]
            if not np.array_equal(found, np.repeat(index.symbols[picks], hi - lo)):
                raise ValueError("the symbol index does not describe these audio windows")
        self._index = index

    def strings(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Candidate audio windows as rapidfuzz strings (object array), in code order.

        ``rows`` (code-ordered candidate indices) picks some; only windows a search compares are
        ever converted, once each (a query compares a few per cent of them).
        """
        if self._strings is None or self._made is None:
            self._strings = np.full(len(self.order), None, dtype=object)
            self._made = np.zeros(len(self.order), dtype=bool)
        picked = slice(None) if rows is None else rows  # all of them: a view, not a copy
        # which are missing, from a bool mask: comparing objects with None costs 50 ns each
        missing = np.flatnonzero(~self._made[picked])
        if len(missing):
            cells = missing if rows is None else rows[missing]
            self._strings[cells] = windows_to_strings(self._sorted_windows(cells))
            self._made[cells] = True
        return self._strings[picked]

    def converted(self) -> np.ndarray:
        """The code-ordered rows whose window strings :meth:`strings` has made so far."""
        if self._made is None:
            return np.empty(0, dtype=np.int64)
        return np.flatnonzero(self._made)

    @property
    def distinct_windows(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The candidates' distinct audio windows as strings, and which one each candidate has.

        Returns ``(strings, inverse)``: ``strings`` (D,) object, ascending by packed value;
        ``inverse`` (N,) int32 in code order, so that candidate ``r`` has ``strings[inverse[r]]``.
        Only when a window packs into one int64 (``base ** W < 2 ** 63``, ``base`` one past the
        largest symbol): a small alphabet, such as the stroke tokenizer's 4 symbols and padding.
        Its windows repeat so much that comparing each distinct one once is the fast path, while
        nearly every window shares symbols with every query, which defeats the symbol index.
        Otherwise None (large alphabets: the symbol index is the fast path). Built on first use.
        """
        if self._packs is None:
            windows = np.asarray(self.audio_windows)
            self._packs = windows_pack(windows)
            if self._packs:
                # each window as one number (a matrix product: exact in int64), in code order
                base = int(windows.max(initial=0)) + 1
                powers = base ** np.arange(windows.shape[1] - 1, -1, -1, dtype=np.int64)
                rows = self.sorted_positions
                if len(rows) > len(windows) // 2:  # most rows: all in order, then pick
                    packed = _row_products(windows, powers)[rows]
                else:  # a few rows (one speaker's): only theirs
                    packed = _row_products(windows, powers, rows)
                # equal packed values are equal windows, so any occurrence can represent its
                # group; values below base ** W
                by_value, ranked = stable_order(packed, base ** windows.shape[1])
                new = np.r_[True, ranked[1:] != ranked[:-1]]
                inverse = np.empty(len(packed), dtype=np.int32)
                inverse[by_value] = np.cumsum(new, dtype=np.int32) - 1
                firsts = rows[by_value[new]]  # a position of each
                strings = np.array(windows_to_strings(windows[firsts]), dtype=object)
                self._distinct = (strings, inverse)
        return self._distinct if self._packs else None

    @property
    def window_pairs(self) -> tuple[np.ndarray, np.ndarray]:
        """The distinct windows of each present code (needs :attr:`distinct_windows`).

        Returns ``(windows, starts)``: ``windows`` (M,) int64, ids into the distinct windows,
        ascending within a code, codes in ``present`` order; ``starts`` (n_present,) int64 where
        each code's run begins. A code's minimum distance is the minimum over its run, and the
        runs are shorter than the codes' candidate lists (windows repeat within a code too).
        """
        if self._pairs is None:
            distinct = self.distinct_windows
            if distinct is None:
                raise ValueError("the audio windows do not pack: no distinct windows")
            strings, inverse = distinct
            key = self.seg_of.astype(np.int64) * len(strings) + inverse
            key.sort()
            keep = np.r_[True, key[1:] != key[:-1]]
            key = key[keep]
            segs = key // len(strings)
            starts = np.flatnonzero(np.r_[True, segs[1:] != segs[:-1]])
            self._pairs = (key % len(strings), starts)  # intp: np.take converts nothing
        return self._pairs

    @property
    def symbol_index(self) -> SymbolIndex:
        """Inverted index of the candidates' audio windows, in code order (built on first use)."""
        if self._index is None:
            self._index = SymbolIndex.build(self._sorted_windows())
        return self._index

    def _sorted_windows(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Audio windows of the code-ordered candidates (those ``rows`` of them), (R, W).

        The same table as :func:`candidate_windows`, from the order already computed.
        """
        positions = self.sorted_positions
        return np.asarray(self.audio_windows)[positions if rows is None else positions[rows]]

    @property
    def sorted_rows(self) -> np.ndarray:
        """Text-vector row of every candidate, in code order (built on first use)."""
        if self._rows is None:
            self._rows = np.asarray(self.text_index)[self.sorted_positions]
        return self._rows

    @property
    def sorted_positions(self) -> np.ndarray:
        """Database position of every candidate, in code order (built on first use)."""
        if self._positions is None:
            self._positions = self.candidates[self.order]
        return self._positions

    @property
    def text_blocks(self) -> TextBlocks:
        """The contexts of the candidates, laid out for the text products (built on first use)."""
        if self._text is None:
            self._text = TextBlocks.build(
                vectors=self.text_vectors,
                rows=self.sorted_rows,
                seg_of=self.seg_of,
                n_present=len(self.present),
            )
        return self._text


def _row_products(
    table: np.ndarray, weights: np.ndarray, rows: np.ndarray | None = None
) -> np.ndarray:
    """``table[rows] @ weights`` for an int table (R, W) and int64 weights (W,), 65,536 rows at a
    time: the int64 copy of the whole table (176 MB at full-BEAT scale) is never made."""
    n = len(table) if rows is None else len(rows)
    out = np.empty(n, dtype=np.int64)
    for lo in range(0, n, 1 << 16):
        part = table[lo : lo + (1 << 16)] if rows is None else table[rows[lo : lo + (1 << 16)]]
        np.matmul(part, weights, out=out[lo : lo + len(part)])
    return out


@dataclass(frozen=True)
class Query:
    """Per-code features of the utterance to match.

    Attributes
    ----------
    n_codes : int
        Output codes wanted (the utterance's length in codes).
    audio_windows : (n_codes, W) int32 or None
        Audio-token window of each output code; None when audio is off.
    text_vectors : (n_codes, E) int16 or None
        Context vector of each output code on the text grid; None when text is off.
    """

    n_codes: int
    audio_windows: np.ndarray | None
    text_vectors: np.ndarray | None


def code_range(tables: SearchTables, i: int) -> tuple[int, int]:
    """Code-ordered candidate rows ``lo .. hi`` of present code ``i``."""
    lo = int(tables.seg_start[i])
    hi = int(tables.seg_start[i + 1]) if i + 1 < len(tables.seg_start) else len(tables.order)
    return lo, hi


@dataclass
class BulkMinima(ABC):
    """One modality's per-code minima for a block of steps, and where each minimum is reached.

    Attributes
    ----------
    minimum : (S, n_present) uint8 (audio) or float32 (text)
        Per-code minimum distance of every step's query.
    """

    tables: SearchTables
    minimum: np.ndarray

    @abstractmethod
    def tied(self, row: int, i: int) -> np.ndarray:
        """Code-ordered candidate rows of present code ``i``'s candidates at its minimum for the
        query of step ``row``, ascending (database order within the code)."""
