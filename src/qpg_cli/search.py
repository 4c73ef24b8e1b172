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

Ties are broken deterministically: sorts are stable, a per-code minimum keeps the first database
position (take order, then time), and among equal scores the lower code id wins. Scores are kept
as integers (20·rank_pose + rank_usage + 20·rank_modality, i.e. the 0.05 weight times 20), so both
engines compare exactly the same numbers. Codes absent from the database are never candidates.

Two engines compute the same result:

* ``"fast"`` (default): the audio and text distances of all steps do not depend on the path taken,
  so they are computed in bulk, 64 steps at a time (``rapidfuzz.process.cdist`` over the windows
  that share a symbol with the queries, one matrix product, one ``reduceat`` per query or block
  of candidates), and only the cheap per-step choice runs sequentially;
* ``"reference"``: a plain loop over every database window at every step, kept as the correctness
  oracle and the benchmark baseline.

Text vectors live on an integer grid (see :func:`to_text_grid`), which makes every float32 dot
product exact whatever the summation order, so the two engines' text distances agree bit for bit.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from rapidfuzz.distance import Levenshtein
from rapidfuzz.process import cdist

from .constants import ENGINES
from .tokens.windows import windows_pack, windows_to_strings

CODES_PER_STEP = 4
FREQ_WEIGHT_DEN = 20  # frequency weight 0.05 = 1 / 20
PHASE_WINDOW = 8  # N_phase
PHASE_STRIDE = 3  # N_stride
TEXT_GRID = 2048
QUERY_CHUNK = 64  # steps whose distances are computed together (bounds the working memory)
AUDIO_GROUP = 8  # queries compared in one rapidfuzz call, with the union of their windows
DENSE_SHARE = 0.5  # a group sharing symbols with more of the windows than this scans them all
SEGMENT_BLOCK = 1 << 18  # candidates per reduction block (whole codes)
TEXT_BLOCK = 16384  # contexts widened to float32 at a time (a few MB: stays in cache)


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
    return np.argsort(np.asarray(codes)[np.asarray(candidates)], kind="stable")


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

    The audio symbol index (:attr:`symbol_index`) is built on first use, unless one stored with
    the database is handed over with :meth:`use_index`.
    """

    codes: np.ndarray
    candidates: np.ndarray
    code_distance: np.ndarray
    usage: np.ndarray
    phase: np.ndarray
    audio_windows: np.ndarray
    text_vectors: np.ndarray
    text_index: np.ndarray
    cand_code: np.ndarray = field(init=False)
    order: np.ndarray = field(init=False)
    present: np.ndarray = field(init=False)
    seg_start: np.ndarray = field(init=False)
    freq_rank: np.ndarray = field(init=False)
    seg_of: np.ndarray = field(init=False)
    _strings: np.ndarray | None = field(init=False, default=None)
    _rows: np.ndarray | None = field(init=False, default=None)
    _index: SymbolIndex | None = field(init=False, default=None)
    _distinct: tuple[np.ndarray, np.ndarray] | None = field(init=False, default=None)
    _packs: bool | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.codes = np.asarray(self.codes, dtype=np.int64)
        self.candidates = np.asarray(self.candidates, dtype=np.int64)
        if self.candidates.size == 0:
            raise ValueError("the database has no position with a 4-code continuation")
        self.cand_code = self.codes[self.candidates]
        self.order = candidate_order(self.codes, self.candidates)
        self.present, self.seg_start = np.unique(self.cand_code[self.order], return_index=True)
        sizes = np.diff(np.append(self.seg_start, len(self.order)))
        self.seg_of = np.repeat(np.arange(len(self.present), dtype=np.int32), sizes)
        k = self.code_distance.shape[0]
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
            found = windows[self.candidates[self.order[rows]], cols]
            if not np.array_equal(found, np.repeat(index.symbols[picks], hi - lo)):
                raise ValueError("the symbol index does not describe these audio windows")
        self._index = index

    def strings(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Candidate audio windows as rapidfuzz strings (object array), in code order.

        ``rows`` (code-ordered candidate indices) picks some; only windows a search compares are
        ever converted, once each (a query compares a few per cent of them).
        """
        if self._strings is None:
            self._strings = np.full(len(self.order), None, dtype=object)
        picked = slice(None) if rows is None else rows  # all of them: a view, not a copy
        missing = np.flatnonzero(np.equal(self._strings[picked], None))
        if len(missing):
            cells = missing if rows is None else rows[missing]
            self._strings[cells] = windows_to_strings(self._sorted_windows(cells))
        return self._strings[picked]

    def converted(self) -> np.ndarray:
        """The code-ordered rows whose window strings :meth:`strings` has made so far."""
        if self._strings is None:
            return np.empty(0, dtype=np.int64)
        return np.flatnonzero(np.not_equal(self._strings, None))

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
                sorted_windows = self._sorted_windows()
                base = int(windows.max(initial=0)) + 1
                packed = sorted_windows[:, 0].astype(np.int64)
                for column in sorted_windows.T[1:]:
                    packed = packed * base + column
                # equal packed values are equal windows, so any occurrence can represent its
                # group: one unstable argsort, about twice as fast as np.unique's stable one
                order = np.argsort(packed)
                ranked = packed[order]
                new = np.r_[True, ranked[1:] != ranked[:-1]]
                inverse = np.empty(len(packed), dtype=np.int32)
                inverse[order] = np.cumsum(new, dtype=np.int32) - 1
                strings = np.array(windows_to_strings(sorted_windows[order[new]]), dtype=object)
                self._distinct = (strings, inverse)
        return self._distinct if self._packs else None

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
        order = self.order if rows is None else self.order[rows]
        return np.asarray(self.audio_windows)[self.candidates[order]]

    @property
    def sorted_rows(self) -> np.ndarray:
        """Text-vector row of every candidate, in code order (built on first use)."""
        if self._rows is None:
            self._rows = self.text_index[self.candidates[self.order]]
        return self._rows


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


def _segments(tables: SearchTables, block: int) -> list[tuple[int, int]]:
    """Runs of whole codes ``[first present index, end)`` of about ``block`` candidates each."""
    bounds = [0]
    target = block
    for i, start in enumerate(tables.seg_start[1:], start=1):
        if start >= target:
            bounds.append(i)
            target = start + block
    bounds.append(len(tables.present))
    return list(itertools.pairwise(bounds))


def _per_code(tables: SearchTables, values: Callable[[int, int], np.ndarray], ufunc) -> np.ndarray:
    """Reduce ``values(lo, hi)`` (S, hi − lo), candidates in code order, to (S, n_present).

    Blocks of whole codes bound the working memory; each block is one ``reduceat``.
    """
    ends = np.append(tables.seg_start, len(tables.order))
    parts = []
    for a, b in _segments(tables, SEGMENT_BLOCK):
        lo, hi = int(ends[a]), int(ends[b])
        parts.append(ufunc.reduceat(values(lo, hi), tables.seg_start[a:b] - lo, axis=1))
    return np.concatenate(parts, axis=1)


def audio_minima_bulk(
    tables: SearchTables, windows: np.ndarray
) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """Per-code minimum Levenshtein distance of every query window, in bulk.

    With a small alphabet (:attr:`SearchTables.distinct_windows`), each distinct window is
    compared once and every candidate takes its window's distance. Otherwise only the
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
    minimum : (S, n_present) uint8
    matches : list of S pairs (rows, distance)
        Code-ordered candidates (ascending int32) and their distances (uint8) to each query:
        all those nearer than ``W`` and maybe some at ``W``; every other candidate is at ``W``.
    """
    windows = np.asarray(windows)
    width = tables.audio_windows.shape[1]
    if windows.ndim != 2 or windows.shape[1] != width:
        raise ValueError(f"query windows must have shape (S, {width}), got {windows.shape}")
    n = len(tables.order)
    queries = windows_to_strings(windows)
    every = np.arange(n, dtype=np.int32)
    nothing = (np.empty(0, np.int32), np.empty(0, np.uint8))
    matches: list[tuple[np.ndarray, np.ndarray]] = [nothing] * len(windows)
    distinct = tables.distinct_windows
    if distinct is not None:
        # a small alphabet: every query against every distinct window in one call (no union of
        # candidates to share, so no groups), then every candidate by lookup
        strings, inverse = distinct
        d = cdist(queries, strings, scorer=Levenshtein.distance, dtype=np.uint8, workers=-1)
        matches = [(every, row) for row in d[:, inverse]]
    else:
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
    return minimum, matches


def text_products_bulk(tables: SearchTables, vectors: np.ndarray) -> np.ndarray:
    """Dot products of every query vector with every distinct context, in grid units.

    The int16 contexts are widened block by block into one reused float32 buffer (small enough
    to stay in cache) and multiplied by all queries at once.

    Parameters
    ----------
    vectors : (S, E) int16
        Query context vectors on the text grid.

    Returns
    -------
    products : (S, U) float32
        Integer-valued, exact.
    """
    queries = np.asarray(vectors, dtype=np.float32)
    contexts = tables.text_vectors
    n_rows = len(contexts)
    out = np.empty((len(queries), n_rows), dtype=np.float32)
    buffer = np.empty((min(TEXT_BLOCK, n_rows), contexts.shape[1]), dtype=np.float32)
    for lo in range(0, n_rows, TEXT_BLOCK):
        block = buffer[: min(TEXT_BLOCK, n_rows - lo)]
        np.copyto(block, contexts[lo : lo + len(block)], casting="unsafe")
        np.matmul(queries, block.T, out=out[:, lo : lo + len(block)])
    return out


def text_minima_bulk(tables: SearchTables, products: np.ndarray) -> np.ndarray:
    """Per-code minimum cosine distance from :func:`text_products_bulk`: (S, n_present) float32."""
    rows = tables.sorted_rows
    best = _per_code(tables, lambda lo, hi: np.take(products, rows[lo:hi], axis=1), np.maximum)
    return text_distance(best)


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
    time, in bulk, when the loop first reaches a chunk; the first database position at a code's
    minimum is looked up only for the codes a step compares (one or two).

    Parameters
    ----------
    tables : SearchTables
    name : {"audio", "text"}
    features : (S, W) audio windows or (S, E) int16 context vectors, one per step
    """

    def __init__(self, tables: SearchTables, name: str, features: np.ndarray) -> None:
        self.tables, self.name, self.features = tables, name, features
        self._start = -1
        self._minimum = np.empty((0, 0))
        self._products: np.ndarray | None = None
        self._matches: list[tuple[np.ndarray, np.ndarray]] = []

    def _chunk(self, step: int) -> int:
        start = step - step % QUERY_CHUNK
        if start != self._start:
            q = self.features[start : start + QUERY_CHUNK]
            if self.name == "audio":
                self._minimum, self._matches = audio_minima_bulk(self.tables, q)
            else:
                self._products = text_products_bulk(self.tables, q)
                self._minimum = text_minima_bulk(self.tables, self._products)
            self._start = start
        return step - start

    def minimum(self, step: int) -> np.ndarray:
        """Per-code minimum distance at ``step``, (n_present,)."""
        row = self._chunk(step)  # first: it may compute a new chunk
        return self._minimum[row]

    def first(self, step: int, i: int) -> int:
        """Index into ``tables.candidates`` of present code ``i``'s first window at its minimum."""
        t = self.tables
        row = self._chunk(step)
        lo = int(t.seg_start[i])
        hi = int(t.seg_start[i + 1]) if i + 1 < len(t.seg_start) else len(t.order)
        m = self._minimum[row, i]
        if self.name == "text":
            d = text_distance(self._products[row, t.sorted_rows[lo:hi]])
            return int(t.order[lo + int(np.flatnonzero(d == m)[0])])
        rows, dist = self._matches[row]
        a, b = np.searchsorted(rows, [lo, hi])
        rows, dist = rows[a:b], dist[a:b]
        width = t.audio_windows.shape[1]
        if m < width:  # only a compared window can be nearer than W
            return int(t.order[rows[np.flatnonzero(dist == m)[0]]])
        # at W: the code's first window that was not compared (W by definition) or compared at W
        options = [int(r) for r in rows[dist == width][:1]]
        gaps = np.flatnonzero(rows != lo + np.arange(len(rows)))
        first_other = lo + (int(gaps[0]) if len(gaps) else len(rows))
        if first_other < hi:
            options.append(first_other)
        return int(t.order[min(options)])


class ReferenceModality:
    """Per-code minima and first positions of every step, from the plain loop (the oracle)."""

    def __init__(self, tables: SearchTables, name: str, features: np.ndarray) -> None:
        self.name = name
        self._minimum, self._first = _reference_minima(tables, features, name)

    def minimum(self, step: int) -> np.ndarray:
        return self._minimum[step]

    def first(self, step: int, i: int) -> int:
        return int(self._first[step][i])


def _position(
    tables: SearchTables, found: BulkModality | ReferenceModality | None, s: int, i: int
) -> int:
    """Database position of present code ``i`` as found at step ``s`` (pose: first occurrence)."""
    if found is None:
        return int(tables.candidates[tables.order[tables.seg_start[i]]])
    return int(tables.candidates[found.first(s, i)])


def search_codes(
    tables: SearchTables,
    query: Query,
    *,
    seed: int = 0,
    use_audio: bool = True,
    use_text: bool = True,
    use_phase: bool = True,
    engine: str = "fast",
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
    emitted: list[int] = []
    steps: list[Step] = []
    for s, q_code in enumerate(step_codes):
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

        positions = [_position(tables, found[m], s, i) for m, i in cands]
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
) -> tuple[np.ndarray, np.ndarray]:
    """Per-code minima by a plain loop over all candidates (the oracle for the bulk path)."""
    present_index = {int(c): i for i, c in enumerate(tables.present)}
    n_present = len(tables.present)
    n_steps = len(features)
    minimum = np.zeros((n_steps, n_present), dtype=np.uint8 if modality == "audio" else np.float32)
    first = np.zeros((n_steps, n_present), dtype=np.int64)
    db_windows = [list(map(int, tables.audio_windows[p])) for p in tables.candidates]
    db_rows = [int(tables.text_index[p]) for p in tables.candidates]
    db_vectors = tables.text_vectors.astype(np.float32) if modality == "text" else None
    scale = np.float32(TEXT_GRID**-2)  # as text_distance: 1 − dot / 2048², in float32
    for s in range(n_steps):
        best: dict[int, tuple[float, int]] = {}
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
            if code not in best or d < best[code][0]:  # strict: first occurrence wins ties
                best[code] = (d, n)
        for code, (d, n) in best.items():
            minimum[s, present_index[code]] = d
            first[s, present_index[code]] = n
    return minimum, first
