"""The audio term in bulk: per code, the least Levenshtein distance of each query window to
the code's windows."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from rapidfuzz.distance import Levenshtein
from rapidfuzz.process import cdist

from ..tokens.windows import windows_to_strings
from .tables import BulkMinima, SearchTables, code_range

AUDIO_GROUP = 8  # queries compared in one rapidfuzz call, with the union of their windows
DENSE_SHARE = 0.5  # a group sharing symbols with more of the windows than this scans them all


@dataclass
class DistinctAudioMinima(BulkMinima):
    """Audio minima from the distances of the distinct queries to the distinct windows.

    ``distances`` (S', D) uint8 holds them; ``query_of`` (S,) says which distinct query each
    step has.
    """

    distances: np.ndarray = field(default_factory=lambda: np.empty((0, 0), np.uint8))
    query_of: np.ndarray = field(default_factory=lambda: np.empty(0, np.int64))

    def tied(self, row: int, i: int) -> np.ndarray:
        lo, hi = code_range(self.tables, i)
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
        lo, hi = code_range(self.tables, i)
        m = self.minimum[row, i]
        if m >= self.tables.audio_windows.shape[1]:
            # W, the largest distance, is the minimum: every window of the code is at W
            return np.arange(lo, hi)
        rows, dist = self.matches[row]  # only a compared window can be nearer than W
        a, b = np.searchsorted(rows, [lo, hi])
        return rows[a:b][dist[a:b] == m].astype(np.int64)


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
