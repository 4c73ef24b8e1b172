"""The text term in bulk: per code, the least cosine distance of each query context to the
code's contexts."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..blas import one_blas_thread
from .grid import text_distance
from .tables import BulkMinima, SearchTables
from .text_blocks import TextBlocks

TEXT_BLOCK = 1024  # contexts widened to float32 at a time (1.5 MB: stays in cache)
TEXT_WORKERS = 4  # threads of the text products at most (one BLAS thread each)


def _available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on every platform
        return os.cpu_count() or 1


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
