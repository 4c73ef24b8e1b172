"""An inverted index of audio-token windows by symbol: which windows a query must be
compared with."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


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
