"""The candidates' context vectors laid out in blocks for the text products."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .order import stable_order

TEXT_ROWS = 32768  # contexts per product block, reduced to per-code maxima while in cache
COMPACT_SHARE = 0.75  # candidates using fewer of the contexts than this: multiply only those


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
    def build(
        cls, *, vectors: np.ndarray, rows: np.ndarray, seg_of: np.ndarray, n_present: int
    ) -> TextBlocks:
        """Lay out the contexts of a search's candidates.

        Parameters
        ----------
        vectors : (U, E) int16
            The context table (:attr:`SearchTables.text_vectors`).
        rows : (N,) int
            Context row of every candidate, in code order (:attr:`SearchTables.sorted_rows`).
        seg_of : (N,) int
            Present-code index of every code-ordered candidate (:attr:`SearchTables.seg_of`).
        n_present : int
            Codes present among the candidates.
        """
        n_table = len(vectors)
        used = np.zeros(n_table, dtype=bool)
        used[rows] = True
        if np.count_nonzero(used) < COMPACT_SHARE * n_table:
            rows = (np.cumsum(used) - 1)[rows]
            vectors = np.take(vectors, np.flatnonzero(used), axis=0)
        block = TEXT_ROWS
        n_blocks = max(-(-len(vectors) // block), 1)
        # sorted by block, code, then row: a run's gather reads its block in ascending order
        # (twice as fast as in database order); a maximum does not depend on the order
        local = rows % block
        key = ((rows // block) * n_present + seg_of) * block + local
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
