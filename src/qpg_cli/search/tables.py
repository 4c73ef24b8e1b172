"""Phase-guided motion matching over a gesture database: the search itself, on arrays only.

This module knows nothing of files. It turns per-code query features of an utterance (audio-token
windows and text-context vectors, one per output code) into a sequence of database codes, following
the clean per-step algorithm of QPGesture (docs/method.md §6):

* each step emits 4 codes (0.533 s); the loop runs continuously over the whole utterance;
* pose term: rank of the signature distance from the last emitted code (which is masked, so a code
  is never continued by itself, unless it is the only code the database has: then it continues
  itself) plus 0.05 × the rank of the code's usage (frequent codes favoured);
* audio term: per code, the minimum Levenshtein distance between the query window and every
  database window of that code; text term: likewise with the cosine distance of context vectors;
* each modality's winner is the code with the best combined rank; phase guidance (docs/method.md
  §5.4) picks between the audio and the text winner; the winner's 4-code continuation is emitted.

Ties are broken deterministically: sorts are stable and among equal scores the lower code id wins;
of the database positions at a code's minimum, the one whose first frame joins best onto the end
of the last step (rotations and angular velocities, :func:`~qpg_cli.inertialize.pose_difference`)
is taken (``join``; else, and among equals, the first in database order). Scores are kept
as integers (20·rank_pose + rank_usage + 20·rank_modality, i.e. the 0.05 weight times 20), so both
engines compare exactly the same numbers. Codes absent from the database are never candidates.

Two engines compute the same result:

* ``"fast"`` (default): the audio and text distances of all steps do not depend on the path taken,
  so they are computed in bulk, 64 steps at a time (``rapidfuzz.process.cdist`` over the distinct
  windows or those that share a symbol with the queries; matrix products of the distinct queries
  with blocks of contexts, reduced to per-code maxima while the block is in cache), and only the
  cheap per-step choice runs sequentially;
* ``"reference"``: a plain loop over every database window at every step, kept as the correctness
  oracle and the benchmark baseline.

Text vectors live on an integer grid (see :func:`to_text_grid`), which makes every float32 dot
product exact whatever the summation order, so the two engines' text distances agree bit for bit.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np
from rapidfuzz.distance import Levenshtein
from rapidfuzz.process import cdist

from ..blas import one_blas_thread
from ..constants import ENGINES
from ..inertialize import pose_difference
from ..tokens.windows import windows_pack, windows_to_strings

CODES_PER_STEP = 4
FREQ_WEIGHT_DEN = 20  # frequency weight 0.05 = 1 / 20
PHASE_WINDOW = 8  # N_phase
PHASE_STRIDE = 3  # N_stride
TEXT_GRID = 2048
QUERY_CHUNK = 64  # steps whose distances are computed together (bounds the working memory)
AUDIO_GROUP = 8  # queries compared in one rapidfuzz call, with the union of their windows
DENSE_SHARE = 0.5  # a group sharing symbols with more of the windows than this scans them all
TEXT_BLOCK = 1024  # contexts widened to float32 at a time (1.5 MB: stays in cache)
TEXT_ROWS = 32768  # contexts per product block, reduced to per-code maxima while in cache
TEXT_WORKERS = 4  # threads of the text products at most (one BLAS thread each)
COMPACT_SHARE = 0.75  # candidates using fewer of the contexts than this: multiply only those


def to_text_grid(vectors: np.ndarray) -> np.ndarray:
    """Unit vectors as integers on the text grid: ``round(2048 · x)``, int16.

    The dot product of two grid vectors is an integer, and so is every partial sum of it; by
    Cauchy-Schwarz they stay below 2058² < 2²⁴ in magnitude, which float32 represents exactly.
    Dot products are then exact and independent of summation order (BLAS blocking, FMA), so every
    engine computes the same distances. The rounding changes a cosine by ~1e-4.

    Parameters
    ----------
    vectors : (..., E) array
        L2-normalised vectors.

    Returns
    -------
    (..., E) int16
    """
    scaled = np.round(np.asarray(vectors, dtype=np.float64) * TEXT_GRID)
    return np.clip(scaled, -TEXT_GRID, TEXT_GRID).astype(np.int16)


def stable_order(keys: np.ndarray, n_keys: int) -> tuple[np.ndarray, np.ndarray]:
    """``argsort(keys, kind="stable")`` of non-negative integer keys below ``n_keys``, and the
    sorted keys.

    When ``key · N + i`` fits an int64 it is one plain sort of those numbers (ties keep their
    order by construction): 4-5 times faster than numpy's stable argsort at a million keys.

    Parameters
    ----------
    keys : (N,) int
    n_keys : int
        One past the largest key.

    Returns
    -------
    order : (N,) int64
    sorted_keys : (N,) int64
    """
    keys = np.asarray(keys, dtype=np.int64)
    n = len(keys)
    if n and n_keys <= (2**63 - 1) // n:
        combined = keys * n + np.arange(n, dtype=np.int64)
        combined.sort()
        order = combined % n
        combined //= n
        return order, combined
    order = np.argsort(keys, kind="stable")
    return order, keys[order]


def candidate_order(codes: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """The candidates grouped by code, in database order within a code (a stable sort).

    Parameters
    ----------
    codes : (P,) int
        Code of every database position.
    candidates : (N,) int
        Positions that can start a continuation.

    Returns
    -------
    (N,) int64
        Indices into ``candidates``.
    """
    cand_code = np.asarray(codes)[np.asarray(candidates)]
    return stable_order(cand_code, int(cand_code.max(initial=0)) + 1)[0]


def candidate_windows(
    codes: np.ndarray, candidates: np.ndarray, audio_windows: np.ndarray
) -> np.ndarray:
    """The candidates' audio windows (N, W) in :func:`candidate_order`: what the index covers."""
    candidates = np.asarray(candidates)
    return np.asarray(audio_windows)[candidates[candidate_order(codes, candidates)]]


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
            self._text = TextBlocks.build(self)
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
class TextBlocks:
    """The context vectors the candidates use, and the candidates grouped by block and code.

    The text term needs, per query and code, the largest dot product over the code's
    candidates. Products are computed for ``TEXT_ROWS`` contexts at a time; the candidates whose
    context lies in that block are listed there grouped by code (one *run* per code and block,
    by context row within it), so the block's per-run maxima are one gather and one
    ``reduceat`` while the block is in cache, and the (queries × contexts) products are never
    stored. A code's maximum is then the maximum over its runs, and its candidates at the
    maximum are searched only in the runs that reach it.

    Attributes
    ----------
    vectors : (R, E) int16
        The contexts multiplied: the table itself, or (when the candidates use fewer than
        ``COMPACT_SHARE`` of its rows, e.g. one speaker's) a copy of the rows they use.
    local : (N,) int64
        Row within its block of every candidate, grouped by (block, code), ascending in a run.
    member : (N,) int64
        Code-ordered candidate row of each entry of ``local``.
    run_start : (Q + 1,) int64
        Where each run begins in ``local`` (and the end).
    run_block, run_seg : (Q,) int64
        Block and present-code index of each run.
    block_runs : (B + 1,) int64
        The runs of block ``b`` are ``block_runs[b] .. block_runs[b + 1]``.
    code_runs : (Q,) int64
        The runs ordered by code (then block); code ``i``'s are
        ``code_runs[code_run_start[i]:code_run_start[i + 1]]``.
    code_run_start : (n_present + 1,) int64
    block : int
        Contexts per block.
    """

    vectors: np.ndarray
    local: np.ndarray
    member: np.ndarray
    run_start: np.ndarray
    run_block: np.ndarray
    run_seg: np.ndarray
    block_runs: np.ndarray
    code_runs: np.ndarray
    code_run_start: np.ndarray
    block: int

    @classmethod
    def build(cls, tables: SearchTables) -> TextBlocks:
        vectors = tables.text_vectors
        rows = tables.sorted_rows
        n_table = len(vectors)
        used = np.zeros(n_table, dtype=bool)
        used[rows] = True
        if np.count_nonzero(used) < COMPACT_SHARE * n_table:
            rows = (np.cumsum(used) - 1)[rows]
            vectors = np.take(vectors, np.flatnonzero(used), axis=0)
        block = TEXT_ROWS
        n_present = len(tables.present)
        n_blocks = max(-(-len(vectors) // block), 1)
        # sorted by block, code, then row: a run's gather reads its block in ascending order
        # (twice as fast as in database order); a maximum does not depend on the order
        local = rows % block
        key = ((rows // block) * n_present + tables.seg_of) * block + local
        member, key = stable_order(key, n_blocks * n_present * block)
        local = local[member]
        key //= block
        starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
        run_block, run_seg = key[starts] // n_present, key[starts] % n_present
        code_runs, by_code = stable_order(run_seg, n_present)
        return cls(
            vectors=vectors,
            local=local,
            member=member,
            run_start=np.append(starts, len(key)),
            run_block=run_block,
            run_seg=run_seg,
            block_runs=np.searchsorted(run_block, np.arange(n_blocks + 1)),
            code_runs=code_runs,
            code_run_start=np.searchsorted(by_code, np.arange(n_present + 1)),
            block=block,
        )

    def products(self, runs: np.ndarray, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dot products of one query (E,) int16 with the candidates of ``runs``: their
        code-ordered candidate rows and products (int32: below 2058² in magnitude, as every
        partial sum), run after run."""
        parts = [np.arange(self.run_start[r], self.run_start[r + 1]) for r in runs]
        entries = np.concatenate(parts) if parts else np.empty(0, np.int64)
        run_of = np.repeat(runs, [len(x) for x in parts]).astype(np.int64)
        rows = self.run_block[run_of] * self.block + self.local[entries]
        contexts = np.take(self.vectors, rows, axis=0).astype(np.int32)
        return self.member[entries], contexts @ np.asarray(query, dtype=np.int32)


@dataclass(frozen=True)
class SymbolIndex:
    """Which windows hold which audio symbol where: an inverted index over a window table.

    It finds the few windows whose Levenshtein distance to a query needs computing. For two
    windows of equal length ``W``, an alignment with ``M`` matched symbols and ``D`` deletions
    (as many insertions) costs ``W − M + D``, so:

    * windows that share no symbol with the query are exactly ``W`` edits away;
    * windows with exactly one equal pair of symbols (query position ``i``, window position
      ``j``) are ``W − 1`` away if ``i = j`` and ``W`` away otherwise (the match costs
      ``|i − j|`` deletions).

    Only windows with two or more equal pairs are left to compare. With 320² symbols a query
    shares a symbol with about 5 % of the windows of the demo database, and most of those share
    just one.

    Attributes
    ----------
    symbols : (A,) int
        Distinct symbols, ascending.
    offsets : (A + 1,) int64
        The cells holding ``symbols[k]`` are ``cells[offsets[k]:offsets[k + 1]]``.
    cells : (N·W,) int32 or int64
        Flat positions ``window · W + column``, ascending within each symbol.
    width : int
        ``W``.
    """

    symbols: np.ndarray
    offsets: np.ndarray
    cells: np.ndarray
    width: int

    @classmethod
    def build(cls, windows: np.ndarray) -> SymbolIndex:
        """Index a window table ``(N, W)`` of non-negative symbols."""
        windows = np.asarray(windows)
        flat = windows.ravel()
        n = len(flat)
        # one sort of (symbol, flat position) keys: positions ascend within a symbol; a plain
        # int64 sort is about 3× faster than a stable argsort here
        key = flat.astype(np.int64) * max(n, 1) + np.arange(n, dtype=np.int64)
        key.sort()
        symbol = key // max(n, 1)
        cut = np.flatnonzero(symbol[1:] != symbol[:-1]) + 1
        symbols = symbol[np.r_[0, cut]] if n else symbol
        offsets = np.r_[0, cut, n].astype(np.int64) if n else np.zeros(1, np.int64)
        del symbol
        key %= max(n, 1)  # flat position
        cells = key.astype(np.int32) if n < 2**31 else key
        return cls(symbols=symbols, offsets=offsets, cells=cells, width=int(windows.shape[1]))

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The index as plain arrays (``symbols``, ``offsets``, ``cells``, ``width``)."""
        return {
            "symbols": self.symbols,
            "offsets": self.offsets,
            "cells": self.cells,
            "width": np.int64(self.width),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SymbolIndex:
        """Rebuild an index from :meth:`to_arrays` output, checking that it is well formed."""
        symbols = np.asarray(arrays["symbols"])
        offsets = np.asarray(arrays["offsets"], dtype=np.int64)
        cells = np.asarray(arrays["cells"])
        width = int(np.asarray(arrays["width"]))
        if (
            width < 1
            or symbols.ndim != 1
            or offsets.shape != (len(symbols) + 1,)
            or offsets[0] != 0
            or offsets[-1] != len(cells)
            or len(cells) % width
            or np.any(np.diff(offsets) < 1)
            or np.any(np.diff(symbols) < 1)
            or (len(cells) and (cells.min() < 0 or cells.max() >= len(cells)))
        ):
            raise ValueError("malformed symbol index")
        return cls(symbols=symbols, offsets=offsets, cells=cells, width=width)

    def _pairs(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every equal pair of symbols of a query window (W,) and the table, sorted by window:
        (window id, cell, query position)."""
        window = np.asarray(window)
        if len(self.symbols) == 0:
            return (np.empty(0, np.int64),) * 3
        k = np.minimum(np.searchsorted(self.symbols, window), len(self.symbols) - 1)
        found = np.flatnonzero(self.symbols[k] == window)  # query positions whose symbol occurs
        if len(found) == 0:
            return (np.empty(0, np.int64),) * 3
        lo, hi = self.offsets[k[found]], self.offsets[k[found] + 1]
        # one int64 key per pair, cell · W + query position: a single sort orders them by window
        key = np.concatenate([self.cells[a:b] for a, b in zip(lo, hi, strict=True)])
        key = key.astype(np.int64) * self.width + np.repeat(found, hi - lo)
        key.sort()
        cells, qpos = np.divmod(key, self.width)
        return cells // self.width, cells, qpos

    def sharing(self, window: np.ndarray) -> np.ndarray:
        """Ascending ids (int32) of the windows that hold at least one symbol of ``window``."""
        ids, _, _ = self._pairs(window)
        return ids[np.r_[True, ids[1:] != ids[:-1]]].astype(np.int32) if len(ids) else ids

    def matches(self, window: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The windows a query window must be compared with, and those one edit closer than W.

        Parameters
        ----------
        window : (W,) int

        Returns
        -------
        compare : int32, ascending
            Windows with two or more equal pairs of symbols: their distance needs computing.
        near : int32, ascending
            Windows with exactly one equal pair, at the same position: distance ``W − 1``.
            Every other window is ``W`` away.
        """
        ids, cells, qpos = self._pairs(window)
        if len(ids) == 0:
            return ids.astype(np.int32), ids.astype(np.int32)
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        count = np.diff(np.r_[starts, len(ids)])
        single = starts[count == 1]
        near = ids[single][cells[single] % self.width == qpos[single]]
        return ids[starts[count > 1]].astype(np.int32), near.astype(np.int32)


def stable_rank(values: np.ndarray) -> np.ndarray:
    """Rank of each element in an ascending stable sort (ties: earlier element first)."""
    order = np.argsort(values, kind="stable")
    ranks = np.empty(len(values), dtype=np.int64)
    ranks[order] = np.arange(len(values))
    return ranks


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


@dataclass
class Step:
    """What one step chose, for the trace."""

    index: int
    query_code: int
    winner: str
    position: int
    codes: list[int]
    audio_distance: int | None
    text_distance: float | None
    phase_distances: dict[str, float] | None


@dataclass
class SearchResult:
    codes: np.ndarray
    steps: list[Step]
    seed_position: int


def _step_codes(n_codes: int) -> np.ndarray:
    n_steps = max(1, -(-n_codes // CODES_PER_STEP))
    return np.arange(n_steps) * CODES_PER_STEP


def phase_distance(seed: np.ndarray, head: np.ndarray) -> float:
    """Phase distance between the last frames of the emitted motion and a candidate's first frames.

    Parameters
    ----------
    seed : (8, F) array
        Phase features of the last 8 frames emitted.
    head : (8, F) array
        Phase features of the candidate's first 8 frames.

    Returns
    -------
    float
        Cosine distance between the two 8-frame windows straddling the junction, shifted by
        two frames (N_phase 8, N_stride 3; docs/method.md §5.4).
    """
    a = np.concatenate([seed[-(PHASE_WINDOW - PHASE_STRIDE) :], head[:PHASE_STRIDE]]).ravel()
    b = np.concatenate([seed[-PHASE_STRIDE:], head[: PHASE_WINDOW - PHASE_STRIDE]]).ravel()
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    denom = float(np.linalg.norm(a) * np.linalg.norm(b))
    if denom == 0.0:
        return 1.0
    return 1.0 - float(a @ b) / denom


# ----------------------------------------------------------------------------------------------
# Distances per code: what each step compares


def text_distance(products: np.ndarray) -> np.ndarray:
    """Cosine distance from integer dot products of grid vectors: ``1 − products / 2048²``.

    Both factors are exact in float32 (see :func:`to_text_grid`), so every engine and every
    summation order gives the same distance.
    """
    return np.float32(1.0) - np.asarray(products, np.float32) * np.float32(TEXT_GRID**-2)


def _code_range(tables: SearchTables, i: int) -> tuple[int, int]:
    """Code-ordered candidate rows ``lo .. hi`` of present code ``i``."""
    lo = int(tables.seg_start[i])
    hi = int(tables.seg_start[i + 1]) if i + 1 < len(tables.seg_start) else len(tables.order)
    return lo, hi


def _available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        return os.cpu_count() or 1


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


@dataclass
class DistinctAudioMinima(BulkMinima):
    """Audio minima from the distances of the distinct queries to the distinct windows.

    ``distances`` (S', D) uint8 holds them; ``query_of`` (S,) says which distinct query each
    step has.
    """

    distances: np.ndarray = field(default_factory=lambda: np.empty((0, 0), np.uint8))
    query_of: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))

    def tied(self, row: int, i: int) -> np.ndarray:
        lo, hi = _code_range(self.tables, i)
        _, inverse = self.tables.distinct_windows
        d = self.distances[self.query_of[row]][inverse[lo:hi]]
        return lo + np.flatnonzero(d == self.minimum[row, i])


@dataclass
class ComparedAudioMinima(BulkMinima):
    """Audio minima from the windows the symbol index left to compare.

    ``matches[s]`` is ``(rows, distance)``: code-ordered candidates (ascending int32) and their
    distances (uint8) to step ``s``'s query: all those nearer than ``W`` and maybe some at ``W``;
    every other candidate is at ``W``.
    """

    matches: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)

    def tied(self, row: int, i: int) -> np.ndarray:
        lo, hi = _code_range(self.tables, i)
        m = self.minimum[row, i]
        if m >= self.tables.audio_windows.shape[1]:
            # W, the largest distance, is the minimum: every window of the code is at W
            return np.arange(lo, hi)
        rows, dist = self.matches[row]  # only a compared window can be nearer than W
        a, b = np.searchsorted(rows, [lo, hi])
        return rows[a:b][dist[a:b] == m].astype(np.int64)


@dataclass
class TextMinima(BulkMinima):
    """Text minima from the largest dot products of the distinct queries ``queries`` (S', E)
    int16 (grid units); ``query_of`` (S,) says which one each step has, ``best``
    (S', n_present) holds the per-code and ``run_max`` (S', Q) the per-run largest products
    (:class:`TextBlocks`)."""

    queries: np.ndarray = field(default_factory=lambda: np.empty((0, 0), np.int16))
    query_of: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))
    best: np.ndarray = field(default_factory=lambda: np.empty((0, 0), np.float32))
    run_max: np.ndarray = field(default_factory=lambda: np.empty((0, 0), np.float32))

    def tied(self, row: int, i: int) -> np.ndarray:
        # only the code's runs that reach its maximum hold candidates at it; their products
        # again, in integers (a few thousand at most; no BLAS, no threads)
        blocks = self.tables.text_blocks
        j = self.query_of[row]
        runs = blocks.code_runs[blocks.code_run_start[i] : blocks.code_run_start[i + 1]]
        top = self.best[j, i]
        members, products = blocks.products(runs[self.run_max[j, runs] == top], self.queries[j])
        return np.sort(members[products == top]).astype(np.int64)  # runs are by text row


def audio_minima_bulk(tables: SearchTables, windows: np.ndarray) -> BulkMinima:
    """Per-code minimum Levenshtein distance of every query window, in bulk.

    With a small alphabet (:attr:`SearchTables.distinct_windows`), each distinct query is
    compared once with each distinct window (one ``cdist`` call), and a code's minimum is the
    minimum over its distinct windows (:attr:`SearchTables.window_pairs`). Otherwise only the
    candidates with two or more symbols equal to a query's need comparing; the others
    are ``W`` or ``W − 1`` edits away, known from :class:`SymbolIndex` alone. Queries go to
    ``rapidfuzz.process.cdist`` in groups of ``AUDIO_GROUP`` with the union of the candidates
    they need compared (many queries per call is its fast path: measured here, a pair costs about
    5× less in a call of 8 queries than in a call of one), or with all candidates when that union
    exceeds ``DENSE_SHARE`` of them. The candidates are kept in code order, so each query's
    minima are one ``reduceat``.

    Parameters
    ----------
    windows : (S, W) int
        One audio window per step, as wide as the database's.

    Returns
    -------
    BulkMinima
        ``minimum`` (S, n_present) uint8.
    """
    windows = np.asarray(windows)
    width = tables.audio_windows.shape[1]
    if windows.ndim != 2 or windows.shape[1] != width:
        raise ValueError(f"query windows must have shape (S, {width}), got {windows.shape}")
    n = len(tables.order)
    queries = windows_to_strings(windows)
    distinct = tables.distinct_windows
    if distinct is not None:
        # a small alphabet: every distinct query against every distinct window in one call (no
        # union of candidates to share, so no groups), then each code's distinct windows
        strings, _ = distinct
        pair_windows, pair_starts = tables.window_pairs
        unique = dict.fromkeys(queries)
        position = {q: k for k, q in enumerate(unique)}
        query_of = np.array([position[q] for q in queries], dtype=np.int64)
        d = cdist(list(unique), strings, scorer=Levenshtein.distance, dtype=np.uint8, workers=-1)
        per_query = np.empty((len(unique), len(tables.present)), dtype=np.uint8)
        run = np.empty(len(pair_windows), dtype=np.uint8)
        for j, row in enumerate(d):
            np.take(row, pair_windows, out=run, mode="clip")  # valid ids: no bounds buffer
            np.minimum.reduceat(run, pair_starts, out=per_query[j])
        return DistinctAudioMinima(tables, per_query[query_of], distances=d, query_of=query_of)
    every = np.arange(n, dtype=np.int32)
    nothing = (np.empty(0, np.int32), np.empty(0, np.uint8))
    matches: list[tuple[np.ndarray, np.ndarray]] = [nothing] * len(windows)
    for lo in range(0, len(windows), AUDIO_GROUP):
        group = range(lo, min(lo + AUDIO_GROUP, len(windows)))
        found = [tables.symbol_index.matches(windows[j]) for j in group]
        rows = np.concatenate([compare for compare, _ in found])
        rows.sort()
        rows = rows[np.r_[True, rows[1:] != rows[:-1]]] if len(rows) else rows
        if len(rows) > DENSE_SHARE * n:
            rows = every
        d = np.empty((len(group), 0), np.uint8)
        if len(rows):
            d = cdist(
                [queries[j] for j in group],
                tables.strings(None if rows is every else rows),
                scorer=Levenshtein.distance,
                dtype=np.uint8,
                workers=-1,
            )
        for k, (j, (_, near)) in enumerate(zip(group, found, strict=True)):
            if rows is every:  # every distance computed, the near windows' included
                matches[j] = (every, d[k])
                continue
            near = near[~np.isin(near, rows, assume_unique=True)]  # W − 1, not compared
            if len(near):
                all_rows = np.concatenate([rows, near])
                order = np.argsort(all_rows, kind="stable")
                dist = np.concatenate([d[k], np.full(len(near), width - 1, np.uint8)])
                matches[j] = (all_rows[order], dist[order])
            elif len(rows):
                matches[j] = (rows, d[k])
    minimum = np.full((len(windows), len(tables.present)), width, dtype=np.uint8)
    for j, (rows, d) in enumerate(matches):
        if rows is every:
            minimum[j] = np.minimum.reduceat(d, tables.seg_start)
        elif len(rows):
            segs = tables.seg_of[rows]
            starts = np.flatnonzero(np.r_[True, segs[1:] != segs[:-1]])
            minimum[j, segs[starts]] = np.minimum.reduceat(d, starts)
    return ComparedAudioMinima(tables, minimum, matches=matches)


def _block_maxima(
    blocks: TextBlocks, queries: np.ndarray, which: range, run_max: np.ndarray
) -> None:
    """Largest products of ``queries`` (S, E) float32 in each run of the blocks ``which``,
    into those runs' columns of ``run_max`` (S, Q) float32."""
    n_rows = len(blocks.vectors)
    wide = np.empty((min(TEXT_BLOCK, blocks.block, n_rows), queries.shape[1]), dtype=np.float32)
    products = np.empty((len(queries), min(blocks.block, n_rows)), dtype=np.float32)
    for b in which:
        ra, rb = int(blocks.block_runs[b]), int(blocks.block_runs[b + 1])
        if ra == rb:  # no candidate has a context in this block
            continue
        lo = b * blocks.block
        n = min(blocks.block, n_rows - lo)
        for c in range(0, n, TEXT_BLOCK):
            w = wide[: min(TEXT_BLOCK, n - c)]
            np.copyto(w, blocks.vectors[lo + c : lo + c + len(w)], casting="unsafe")
            np.matmul(queries, w.T, out=products[:, c : c + len(w)])
        pa, pz = int(blocks.run_start[ra]), int(blocks.run_start[rb])
        gathered = np.take(products, blocks.local[pa:pz], axis=1)
        run_max[:, ra:rb] = np.maximum.reduceat(gathered, blocks.run_start[ra:rb] - pa, axis=1)


def text_minima_bulk(tables: SearchTables, vectors: np.ndarray) -> TextMinima:
    """Per-code minimum cosine distance of every query context vector, in bulk.

    The distinct queries are multiplied with the candidates' contexts (:class:`TextBlocks`)
    block by block; each block's int16 contexts are widened to float32 a few thousand at a
    time into a buffer that stays in cache, and the block's products are reduced to per-run
    maxima before the next block. The blocks are shared among up to ``TEXT_WORKERS`` threads,
    each with one BLAS thread (numpy releases the GIL in both), each writing its own runs:
    every product is an exact integer (:func:`to_text_grid`), so neither the threads, nor the
    BLAS, nor the order of the blocks can change a bit of the result.

    Parameters
    ----------
    vectors : (S, E) int16
        Query context vectors on the text grid.

    Returns
    -------
    TextMinima
        ``minimum`` (S, n_present) float32.
    """
    vectors = np.asarray(vectors, dtype=np.int16)
    first_of: dict[bytes, int] = {}  # distinct rows by their bytes (np.unique(axis=0): 10 ms)
    query_of = np.array([first_of.setdefault(v.tobytes(), len(first_of)) for v in vectors])
    distinct = vectors[np.unique(query_of, return_index=True)[1]]
    queries = distinct.astype(np.float32)
    blocks = tables.text_blocks
    run_max = np.empty((len(queries), len(blocks.run_seg)), dtype=np.float32)
    n_blocks = len(blocks.block_runs) - 1
    workers = min(TEXT_WORKERS, _available_cores(), n_blocks)

    def part(w: int) -> None:
        _block_maxima(blocks, queries, range(w, n_blocks, workers), run_max)

    # one BLAS thread per worker: OpenBLAS's own threads spin while they wait for a core, and on
    # a busy machine a product of 2048 contexts took 65 ms with two of them, 2 ms with one
    with one_blas_thread():
        if workers <= 1:
            part(0)
        else:
            with ThreadPoolExecutor(workers) as pool:
                list(pool.map(part, range(workers)))
    best = np.maximum.reduceat(run_max[:, blocks.code_runs], blocks.code_run_start[:-1], axis=1)
    return TextMinima(
        tables,
        text_distance(best)[query_of],
        queries=distinct,
        query_of=query_of,
        best=best,
        run_max=run_max,
    )


# ----------------------------------------------------------------------------------------------
# The sequential part


def _phase_rows(tables: SearchTables, position: int) -> np.ndarray:
    """The 8 phase rows (frames) of a database position, (8, 2M) float32."""
    return np.asarray(tables.phase[8 * position : 8 * position + 8], dtype=np.float32)


def _pose_rank(tables: SearchTables, last_code: int) -> np.ndarray:
    """Rank of the signature distance from ``last_code`` among present codes, (n_present,).

    The last code itself is ranked after every other code; :func:`_continuable` keeps it from
    being chosen (unless it is the only code).
    """
    d = tables.code_distance[last_code, tables.present].astype(np.float64)
    d[tables.present == last_code] = np.inf
    return stable_rank(d)


def _continuable(tables: SearchTables, last_code: int) -> np.ndarray:
    """Which present codes may follow ``last_code``: all but ``last_code`` itself, (n_present,).

    A database whose candidates all start with one code has no other: masking it would leave
    no winner, so then that code continues itself (docs/method.md §6.3). With two or more
    present codes the mask always leaves one, and nothing changes.
    """
    mask = tables.present != last_code
    return mask if mask.any() else np.ones_like(mask)


def _modal_winners(
    tables: SearchTables, pose_score: np.ndarray, minimum: np.ndarray, mask: np.ndarray, top: int
) -> list[int]:
    """Indices (into ``tables.present``) of the ``top`` best codes by combined integer score."""
    score = pose_score + FREQ_WEIGHT_DEN * stable_rank(minimum)
    score = np.where(mask, score, np.iinfo(np.int64).max)
    order = np.argsort(score, kind="stable")  # ties: lower code id (present is sorted)
    return [int(i) for i in order[:top] if mask[i]]


class BulkModality:
    """One modality's per-code minima, step by step, for the fast engine.

    The distances do not depend on the path, so they are computed for ``QUERY_CHUNK`` steps at a
    time, in bulk, when the loop first reaches a chunk; the database positions at a code's
    minimum are looked up only for the codes a step compares (one or two).

    Parameters
    ----------
    tables : SearchTables
    name : {"audio", "text"}
    features : (S, W) audio windows or (S, E) int16 context vectors, one per step
    """

    def __init__(self, tables: SearchTables, name: str, features: np.ndarray) -> None:
        self.tables, self.name, self.features = tables, name, features
        self._start = -1
        self._found: BulkMinima | None = None

    def _chunk(self, step: int) -> tuple[BulkMinima, int]:
        start = step - step % QUERY_CHUNK
        if start != self._start or self._found is None:
            q = self.features[start : start + QUERY_CHUNK]
            bulk = audio_minima_bulk if self.name == "audio" else text_minima_bulk
            self._found = bulk(self.tables, q)
            self._start = start
        return self._found, step - start

    def minimum(self, step: int) -> np.ndarray:
        """Per-code minimum distance at ``step``, (n_present,)."""
        found, row = self._chunk(step)
        return found.minimum[row]

    def tied(self, step: int, i: int) -> np.ndarray:
        """Indices into ``tables.candidates`` of present code ``i``'s windows at its minimum,
        ascending."""
        found, row = self._chunk(step)
        return self.tables.order[found.tied(row, i)]


def _both_chunks(audio: BulkModality, text: BulkModality, step: int) -> None:
    """Compute both modalities' chunk of ``step`` at once: the text products in a thread (numpy
    and the BLAS release the GIL) while the audio distances (rapidfuzz, numpy) run here, so that
    the cores the text workers leave idle in between are used. Each result is what computing it
    alone gives."""
    if step % QUERY_CHUNK:
        return
    with ThreadPoolExecutor(1) as pool:
        text_done = pool.submit(text.minimum, step)
        audio.minimum(step)
        text_done.result()


class ReferenceModality:
    """Per-code minima and the candidates at them, every step, from the plain loop (the
    oracle)."""

    def __init__(self, tables: SearchTables, name: str, features: np.ndarray) -> None:
        self.name = name
        self._minimum, self._tied = _reference_minima(tables, features, name)

    def minimum(self, step: int) -> np.ndarray:
        return self._minimum[step]

    def tied(self, step: int, i: int) -> np.ndarray:
        return np.asarray(self._tied[step][i], dtype=np.int64)


def _tied_positions(
    tables: SearchTables, found: BulkModality | ReferenceModality | None, s: int, i: int
) -> np.ndarray:
    """Database positions of present code ``i`` at its minimum at step ``s``, ascending (pose
    alone: every candidate of the code)."""
    if found is None:
        lo, hi = _code_range(tables, i)
        return tables.sorted_positions[lo:hi]
    return tables.candidates[found.tied(s, i)]


def _key(tables: SearchTables, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (unit quaternions) and angular velocities of positions' first frames,
    (n, J, 4) and (n, J, 3) float64, from the stored float16 keys."""
    keys = np.asarray(tables.keys[np.asarray(positions, dtype=np.int64)], dtype=np.float64)
    q = keys[..., :4]
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    return q / np.where(norm > 0, norm, 1.0), keys[..., 4:]


def _joined(
    tables: SearchTables, positions: np.ndarray, onto: tuple[np.ndarray, np.ndarray] | None
) -> int:
    """Of equally good ``positions`` (ascending), the one whose first frame joins best onto the
    key ``onto`` (:func:`_key` of one position; :func:`~qpg_cli.inertialize.pose_difference`);
    the first among equals, and the first of all without ``onto`` (no join)."""
    if onto is None or len(positions) == 1:
        return int(positions[0])
    q, w = _key(tables, positions)
    return int(positions[int(np.argmin(pose_difference(*onto, q, w)))])


def _continues(tables: SearchTables, position: int) -> bool:
    """Whether the step from candidate ``position`` is followed by more of its take: then the
    next position is a candidate too (its 4 codes lie in the take)."""
    k = int(np.searchsorted(tables.candidates, position + 1))
    return k < len(tables.candidates) and int(tables.candidates[k]) == position + 1


def search_codes(
    tables: SearchTables,
    query: Query,
    *,
    seed: int = 0,
    use_audio: bool = True,
    use_text: bool = True,
    use_phase: bool = True,
    engine: str = "fast",
    join: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> SearchResult:
    """Choose database codes for an utterance.

    Parameters
    ----------
    tables : SearchTables
    query : Query
        Per-code features; a modality is used only if its flag is on and its features are given.
    seed : int
        Picks the initial database position (code and phase seed come from the same place).
    use_audio, use_text, use_phase : bool
        The paper's ablations. Phase guidance compares the audio and text winners when both
        modalities are on, else the top two of the one modality; without phase the audio winner
        is taken (text winner when audio is off), and with both modalities the combined score
        20·(rank_pose + rank_audio + rank_text) + rank_usage decides, the position coming from
        the modality in which that code ranks better (audio on ties).
    engine : {"fast", "reference"}
    join : bool
        Of a code's candidates at its minimum, take the one whose first frame joins best onto
        the frame after the last step (``tables.keys``); False: the first in database order.

    Returns
    -------
    SearchResult
        ``codes`` has exactly ``query.n_codes`` entries.

    Notes
    -----
    The last emitted code is never chosen again, except in a database whose candidates all start
    with that one code: there it continues itself (every flag combination, both engines).
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, not {engine!r}")
    audio_on = use_audio and query.audio_windows is not None
    text_on = use_text and query.text_vectors is not None
    step_codes = _step_codes(query.n_codes)

    def padded(features: np.ndarray) -> np.ndarray:
        # The last partial step reads the last code's features (the output is trimmed anyway).
        return features[np.minimum(step_codes, len(features) - 1)]

    per_step = BulkModality if engine == "fast" else ReferenceModality
    aud = per_step(tables, "audio", padded(query.audio_windows)) if audio_on else None
    txt = per_step(tables, "text", padded(query.text_vectors)) if text_on else None
    found = {"audio": aud, "text": txt, "pose": None}

    rng = np.random.default_rng(seed)
    seed_pos = int(tables.candidates[rng.integers(len(tables.candidates))])
    last_code = int(tables.codes[seed_pos])
    seed_phase = _phase_rows(tables, seed_pos)
    # what the next step joins onto: the first frame of the code after the last one emitted
    # (a candidate's next code is in its take)
    onto = seed_pos + 1 if join else -1
    emitted: list[int] = []
    steps: list[Step] = []
    for s, q_code in enumerate(step_codes):
        if isinstance(aud, BulkModality) and isinstance(txt, BulkModality):
            _both_chunks(aud, txt, s)
        pose = _pose_rank(tables, last_code)
        pose_score = FREQ_WEIGHT_DEN * pose + tables.freq_rank[tables.present]
        mask = _continuable(tables, last_code)
        cands: list[tuple[str, int]] = []  # (modality, present index)
        if audio_on and text_on and use_phase:
            a = _modal_winners(tables, pose_score, aud.minimum(s), mask, 1)
            t = _modal_winners(tables, pose_score, txt.minimum(s), mask, 1)
            cands = [("audio", a[0]), ("text", t[0])]
        elif audio_on and text_on:
            rank_a, rank_t = stable_rank(aud.minimum(s)), stable_rank(txt.minimum(s))
            score = pose_score + FREQ_WEIGHT_DEN * rank_a + FREQ_WEIGHT_DEN * rank_t
            score = np.where(mask, score, np.iinfo(np.int64).max)
            best = int(np.argsort(score, kind="stable")[0])
            cands = [("text" if rank_t[best] < rank_a[best] else "audio", best)]
        elif audio_on or text_on:
            name, one = ("audio", aud) if audio_on else ("text", txt)
            top = 2 if use_phase else 1
            winners = _modal_winners(tables, pose_score, one.minimum(s), mask, top)
            cands = [(name, i) for i in winners]
        else:
            order = np.argsort(np.where(mask, pose_score, np.iinfo(np.int64).max), kind="stable")
            cands = [("pose", int(order[0]))]

        tied = [_tied_positions(tables, found[m], s, i) for m, i in cands]
        chosen_among = onto >= 0 and any(len(t) > 1 for t in tied)
        key = _key(tables, np.array([onto])) if chosen_among else None  # read once a step
        positions = [_joined(tables, t, key) for t in tied]
        phase_d: dict[str, float] | None = None
        choice = 0
        if use_phase and len(cands) == 2:
            d = [phase_distance(seed_phase, _phase_rows(tables, p)) for p in positions]
            same = cands[0][0] == cands[1][0]
            labels = [f"{m}{k + 1}" if same else m for k, (m, _) in enumerate(cands)]
            phase_d = dict(zip(labels, d, strict=True))
            choice = 1 if d[1] < d[0] else 0
        modality, ci = cands[choice]
        pos = positions[choice]
        chunk = [int(c) for c in tables.codes[pos : pos + CODES_PER_STEP]]
        emitted.extend(chunk)
        last_code = chunk[-1]
        tail = pos + CODES_PER_STEP - 1
        seed_phase = _phase_rows(tables, tail)
        # at a take's end there is no next code: its last code's first frame, 8 frames early
        if join:
            onto = tail + 1 if _continues(tables, pos) else tail
        steps.append(
            Step(
                index=s,
                query_code=int(q_code),
                winner=modality,
                position=pos,
                codes=chunk,
                audio_distance=int(aud.minimum(s)[ci]) if audio_on else None,
                text_distance=float(txt.minimum(s)[ci]) if text_on else None,
                phase_distances=phase_d,
            )
        )
        if progress is not None:
            progress(s + 1, len(step_codes))

    return SearchResult(
        codes=np.asarray(emitted[: query.n_codes], dtype=np.int64),
        steps=steps,
        seed_position=seed_pos,
    )


# ----------------------------------------------------------------------------------------------
# Reference engine: one plain loop over every database window, per step


def _reference_minima(
    tables: SearchTables, features: np.ndarray, modality: str
) -> tuple[np.ndarray, list[list[list[int]]]]:
    """Per-code minima by a plain loop over all candidates, and per step and present code the
    candidates (indices into ``tables.candidates``) at the minimum (the oracle for the bulk
    path)."""
    present_index = {int(c): i for i, c in enumerate(tables.present)}
    n_present = len(tables.present)
    n_steps = len(features)
    minimum = np.zeros((n_steps, n_present), dtype=np.uint8 if modality == "audio" else np.float32)
    tied: list[list[list[int]]] = []
    db_windows = [list(map(int, tables.audio_windows[p])) for p in tables.candidates]
    db_rows = [int(tables.text_index[p]) for p in tables.candidates]
    db_vectors = tables.text_vectors.astype(np.float32) if modality == "text" else None
    scale = np.float32(TEXT_GRID**-2)  # as text_distance: 1 − dot / 2048², in float32
    for s in range(n_steps):
        best: dict[int, tuple[float, list[int]]] = {}
        if modality == "audio":
            query = list(map(int, features[s]))
        else:
            query = np.asarray(features[s], dtype=np.float32)
        for n, p in enumerate(tables.candidates):
            if modality == "audio":
                d: float = Levenshtein.distance(query, db_windows[n])
            else:
                d = float(np.float32(1.0) - np.dot(db_vectors[db_rows[n]], query) * scale)
            code = int(tables.codes[p])
            if code not in best or d < best[code][0]:
                best[code] = (d, [n])
            elif d == best[code][0]:
                best[code][1].append(n)
        at = [[] for _ in range(n_present)]
        for code, (d, ns) in best.items():
            minimum[s, present_index[code]] = d
            at[present_index[code]] = ns
        tied.append(at)
    return minimum, tied
