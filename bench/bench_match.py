"""Time the search and ``qpg match`` (targets: 24 s of speech on 100,000 windows in under 0.5 s).

Usage: .venv/bin/python bench/bench_match.py [--sizes 10k,100k,500k,2M] [--quick] [--db DB.h5]
       [--reference-steps N] [--repeat 3] [--runs 3] [--speaker-windows 108k] [--tables DIR]
       [--seconds 24] [--no-match] [--tokens stroke|kmeans]

1. **Search against database size.** For every size, search tables with the shapes of a real
   database are generated (``size`` candidate windows in 60-s takes of 450 codes, 512 codes with
   Zipf-like use, 11-symbol audio windows cut by ``audio_windows`` from a stream of tokens at
   100 Hz — the default stroke tokenizer's 4 symbols, or with ``--tokens kmeans`` 2 × 320
   k-means entries — one distinct 384-d context vector per two codes on the text grid (int16), phase
   (8P, 16) float32 left in its file (memory-mapped; ``qpg match`` reads its rows from the
   database), and the join keys (P, 51, 7) float16, read row by row as ``qpg match`` reads them),
   written to a temporary folder (or kept in ``--tables DIR`` and reused), and searched for a
   24-s utterance (180 codes, 45 steps) by ``--runs`` fresh subprocesses (3 by default; the
   first search of a process is what ``qpg match`` runs) that load them. It prints, as the range
   over the runs with the load average at each run's start, the time to prepare the tables, the
   first search and the warm one (best of ``--repeat`` up to 200k windows, one run above), the
   audio and text distances of the warm search timed alone, the search's working memory
   (tracemalloc peak) and the subprocess's resident memory after its imports and at its peak
   (``VmHWM``). At the largest size the same runs search one speaker's share of the windows
   (``--speaker-windows``, 108k by default: a 4-hour BEAT speaker), as ``qpg match --speaker``
   does: the candidates of consecutive takes, the other tables whole.
2. **Fast against reference engine**, on the same database (the size nearest 100,000) and the same
   input, in the same run: the reference engine loops over every window in Python, so it runs on
   the first ``--reference-steps`` steps of the utterance (all 45 by default, 4 with ``--quick``),
   and the fast engine is timed on exactly those steps too. Both must choose identical codes.
3. **The whole ``qpg match``** of a 24-s clip as a subprocess (start-up, database load, audio
   tokens, text embedding, search, decoding and BVH writing), on a database given by ``--db`` or
   else built in a temporary folder (``qpg demo-corpus`` of 2 speakers × 6 takes of 60 s, then
   ``qpg build-db --preset tiny --epochs 2``: few epochs, since model quality does not change the
   time), and the same steps timed one by one in a fresh interpreter.

``--quick`` runs 10k and 100k windows, 4 reference steps and one repeat (about a minute, plus the
demo database build).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

from qpg_cli.constants import CODE_SECONDS, CODES_PER_STEP, EMBEDDING_DIM
from qpg_cli.database import ScatteredRows
from qpg_cli.options import MatchOptions
from qpg_cli.search import (
    Query,
    SearchTables,
    SymbolIndex,
    audio_minima_bulk,
    candidate_windows,
    search_codes,
    text_minima_bulk,
    to_text_grid,
)
from qpg_cli.tokens.windows import ENTRIES, GROUPS, audio_windows, code_token, windows_pack

CODEBOOK = 512
TAKE_CODES = 450  # a 60-s take: 450 codes of 2/15 s
PHASE_COLUMNS = 16  # phase and amplitude of 8 phase channels
MOTION_JOINTS = 51  # joints whose motion the demo database stores (arms, hands and fingers)
CONTEXTS_PER_CODE = 0.5  # ~2.5 words/s enter and leave a ±0.47-s context: a new one every 2 codes
TABLE_FIELDS = (
    "codes",
    "candidates",
    "code_distance",
    "usage",
    "phase",
    "audio_windows",
    "text_vectors",
    "text_index",
    "keys",
)
INDEX_FIELDS = ("symbols", "offsets", "cells", "width")


def parse_size(text: str) -> int:
    """``"100k"`` -> 100000, ``"2M"`` -> 2000000, ``"5000"`` -> 5000."""
    text = text.strip()
    scale = {"k": 1_000, "K": 1_000, "m": 1_000_000, "M": 1_000_000}.get(text[-1:], 1)
    number = text[:-1] if scale > 1 else text
    return int(round(float(number) * scale))


def format_size(n: int) -> str:
    if n >= 1_000_000 and n % 100_000 == 0:
        return f"{n / 1_000_000:g}M"
    if n >= 1_000 and n % 100 == 0:
        return f"{n / 1_000:g}k"
    return str(n)


# ----------------------------------------------------------------------------------------------
# Synthetic tables with the shapes of a real database


def take_lengths(windows: int) -> np.ndarray:
    """Codes per take so that exactly ``windows`` positions start a 4-code continuation."""
    per_take = TAKE_CODES - (CODES_PER_STEP - 1)
    n_takes = -(-windows // per_take)
    lengths = np.full(n_takes, TAKE_CODES, dtype=np.int64)
    lengths[-1] = windows - per_take * (n_takes - 1) + CODES_PER_STEP - 1
    return lengths


ZIPF_OFFSET = 2.0
PAUSE_SHARE = 0.01  # fraction of frames in pauses, which hold one symbol for their whole length
POPULARITY = np.random.default_rng(320).permuted(np.tile(np.arange(ENTRIES), (GROUPS, 1)), axis=1)


def token_stream(n: int, *, rng: np.random.Generator) -> np.ndarray:
    """Audio tokens (n, 2) that hold each value for a few frames, with Zipf-like entry use.

    Real tokens come in runs (a phone lasts several 10-ms frames), use some entries far more than
    others, and pauses hold one symbol for long. Which windows share symbols with a query sets the
    cost of the audio search (only those with two or more equal pairs are compared, see
    ``SymbolIndex``), so entry use and pauses are calibrated on it: a query window of these
    tables shares a symbol with 7-10 % of the windows and needs 1.5-4 % compared (the table
    prints both), more than the 4.2 % and 0.4 % of held-out takes on the demo database, so the
    benchmark errs on the slow side.
    """
    weights = 1.0 / (np.arange(ENTRIES) + ZIPF_OFFSET)
    weights /= weights.sum()
    out = np.empty((n, GROUPS), dtype=np.int32)
    for g in range(GROUPS):
        runs = rng.geometric(0.3, size=n // 2 + 16)  # mean 3.3 frames
        while runs.sum() < n:
            runs = np.concatenate([runs, rng.geometric(0.3, size=n // 2 + 16)])
        # the same entries are popular in every take (one tokenizer): one fixed popularity order
        values = POPULARITY[g][rng.choice(ENTRIES, size=len(runs), p=weights)]
        out[:, g] = np.repeat(values, runs)[:n]
    # pauses of 0.2-1 s, PAUSE_SHARE of the frames: both groups at their most popular entry
    pause = np.zeros(n, dtype=bool)
    t = int(rng.integers(0, 300))
    while t < n:
        length = int(rng.integers(20, 100))
        pause[t : t + length] = True
        t += length + int(rng.integers(1, 2 * 60 / PAUSE_SHARE * (1 - PAUSE_SHARE)))
    out[pause] = POPULARITY[:, 0]
    return out


# The default (stroke) tokens as a semi-Markov chain over their 4 symbols, measured on the demo
# database's training audio: pause (0, 0), then speech at stroke level 0, 1, 2 ((1, 0) .. (1, 2)).
STROKE_TOKENS = np.array([[0, 0], [1, 0], [1, 1], [1, 2]], dtype=np.int32)
STROKE_MEAN_RUN = np.array([80.0, 21.0, 1.6, 8.9])  # frames of 10 ms
STROKE_NEXT = np.array(  # transition counts between runs (from row to column)
    [[0, 114, 4, 50], [164, 0, 508, 112], [1, 576, 0, 358], [3, 94, 423, 0]], dtype=np.float64
)
STROKE_NEXT /= STROKE_NEXT.sum(axis=1, keepdims=True)


def stroke_token_stream(n: int, *, rng: np.random.Generator) -> np.ndarray:
    """Stroke-tokenizer tokens (n, 2): runs of the 4 symbols with the demo database's lengths
    and transitions. The number of distinct windows sets the cost of the audio search: 7152
    windows cut from these streams hold 56 % distinct ones, more than the demo database's 46 %,
    so the benchmark errs on the slow side (99k windows: 29 %, 2M: 9 %)."""
    states, total, state = [], 0, int(rng.integers(0, 4))
    while total < n:
        length = int(rng.geometric(1.0 / STROKE_MEAN_RUN[state]))
        states.append((state, length))
        total += length
        state = int(rng.choice(4, p=STROKE_NEXT[state]))
    values = np.array([st for st, _ in states])
    runs = np.array([ln for _, ln in states])
    return STROKE_TOKENS[np.repeat(values, runs)[:n]]


TOKEN_KINDS = {"stroke": (stroke_token_stream, 3), "kmeans": (token_stream, ENTRIES)}


def unit_grid_vectors(n: int, *, rng: np.random.Generator, out: np.ndarray | None = None):
    """``n`` random unit vectors of 384 dimensions on the text grid (int16), made in blocks."""
    out = np.empty((n, EMBEDDING_DIM), dtype=np.int16) if out is None else out
    for lo in range(0, n, 65536):
        x = rng.standard_normal((min(65536, n - lo), EMBEDDING_DIM))
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        out[lo : lo + len(x)] = to_text_grid(x)
    return out


def context_rows(n_codes: int, *, rng: np.random.Generator, start: int = 0) -> np.ndarray:
    """Context row of each code: a new distinct context at about every second code."""
    change = rng.random(n_codes) < CONTEXTS_PER_CODE
    change[0] = True
    return start + np.cumsum(change) - 1


def synthetic_tables(
    windows: int, *, rng: np.random.Generator, tokens: str = "stroke"
) -> dict[str, np.ndarray]:
    """Arrays of :class:`SearchTables` for a database of ``windows`` candidate windows, with
    audio windows of the ``tokens`` tokenizer (see :data:`TOKEN_KINDS`).

    Built block by block in their final dtypes, so that generating them needs little more memory
    than the tables themselves.
    """
    lengths = take_lengths(windows)
    p = int(lengths.sum())
    use = 1.0 / (np.arange(CODEBOOK) + 10.0)
    use = rng.permutation(use / use.sum())
    codes = rng.choice(CODEBOOK, size=p, p=use).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    position = np.arange(p) - np.repeat(starts, lengths)
    candidates = np.flatnonzero(position + CODES_PER_STEP <= np.repeat(lengths, lengths))
    signatures = rng.standard_normal((CODEBOOK, 64))
    sq = np.einsum("ij,ij->i", signatures, signatures)
    code_distance = np.sqrt(np.maximum(sq[:, None] + sq[None] - 2 * signatures @ signatures.T, 0))
    phase = np.empty((8 * p, PHASE_COLUMNS), dtype=np.float32)
    rng.standard_normal(dtype=np.float32, out=phase)
    windows_out = np.empty((p, 11), dtype=np.int32)
    text_index = np.empty(p, dtype=np.int64)
    n_rows = 0
    stream, entries = TOKEN_KINDS[tokens]
    for start, n in zip(starts, lengths, strict=True):
        take_tokens = stream(int(code_token(int(n))) + 1, rng=rng)
        windows_out[start : start + n] = audio_windows(take_tokens, n_codes=int(n), entries=entries)
        rows = context_rows(int(n), rng=rng, start=n_rows)
        text_index[start : start + n] = rows
        n_rows = int(rows[-1]) + 1
    # build-db stores the distinct contexts sorted by their words: a take's rows lie all over
    # the table, not together
    text_index = rng.permutation(n_rows)[text_index]
    return {
        "codes": codes,
        "candidates": candidates,
        "code_distance": code_distance.astype(np.float32),
        "usage": np.bincount(codes, minlength=CODEBOOK).astype(np.int64),
        "phase": phase,
        "audio_windows": windows_out,
        "text_vectors": unit_grid_vectors(n_rows, rng=rng),
        "text_index": text_index,
    }


def synthetic_query(
    seconds: float, *, rng: np.random.Generator, tokens: str = "stroke"
) -> dict[str, np.ndarray]:
    """Per-code audio windows and context vectors of an utterance of ``seconds``."""
    n_codes = max(1, round(seconds / CODE_SECONDS))
    stream, entries = TOKEN_KINDS[tokens]
    query_tokens = stream(int(code_token(n_codes)) + 1, rng=rng)
    rows = context_rows(n_codes, rng=rng)
    vectors = unit_grid_vectors(int(rows[-1]) + 1, rng=rng)[rows]
    windows = audio_windows(query_tokens, n_codes=n_codes, entries=entries)
    return {"q_audio": windows, "q_text": vectors}


def write_arrays(folder: Path, arrays: dict[str, np.ndarray]) -> None:
    for name, arr in arrays.items():
        np.save(folder / f"{name}.npy", arr, allow_pickle=False)


def write_keys(folder: Path, n_positions: int, *, rng: np.random.Generator) -> None:
    """Random join keys (unit quaternions and angular velocities of :data:`MOTION_JOINTS`
    joints, float16) straight into a mapped file: at 2M positions they are 1.4 GB."""
    keys = np.lib.format.open_memmap(
        folder / "keys.npy", mode="w+", dtype=np.float16, shape=(n_positions, MOTION_JOINTS, 7)
    )
    for lo in range(0, n_positions, 65536):
        block = rng.standard_normal((min(65536, n_positions - lo), MOTION_JOINTS, 7))
        block[..., :4] /= np.linalg.norm(block[..., :4], axis=-1, keepdims=True)
        keys[lo : lo + len(block)] = block
    keys.flush()
    del keys


#: Tables memory-mapped, never loaded whole: ``qpg match`` reads a few of their rows per step from
#: the database file.
MAPPED = ("phase",)


def read_keys(path: Path) -> ScatteredRows:
    """The join keys, read row by row from the file as ``GestureDatabase.motion_keys`` reads
    them from the database (not mapped: there each row touched brought megabytes of the file
    in)."""
    header = np.load(path, mmap_mode="r")  # where the values lie, and their shape
    offset, shape, dtype = header.offset, header.shape, header.dtype
    del header
    fd = os.open(path, os.O_RDONLY)  # open for the worker's life, as the database's handle
    return ScatteredRows(fd, offset, shape, dtype, name="keys", path=path)


def read_arrays(folder: Path, names) -> dict[str, np.ndarray]:
    """The arrays, in memory, but the tables of :data:`MAPPED` memory-mapped and the keys read
    row by row (:func:`read_keys`)."""
    out = {}
    for n in names:
        path, mode = folder / f"{n}.npy", "r" if n in MAPPED else None
        out[n] = read_keys(path) if n == "keys" else np.load(path, mmap_mode=mode)
    return out


# ----------------------------------------------------------------------------------------------
# Worker: one database size, in a fresh process (its peak memory is its own)


def _query(arrays: dict[str, np.ndarray], n_codes: int) -> Query:
    return Query(
        n_codes=n_codes,
        audio_windows=arrays["q_audio"][:n_codes],
        text_vectors=arrays["q_text"][:n_codes],
    )


def _timed(fn, repeat: int) -> tuple[float, object]:
    """Best seconds of ``repeat`` calls (what the code costs; other jobs only add) and a result."""
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def rss_mb(field: str = "VmHWM") -> float:
    """Resident memory of this process in MB: peak (``VmHWM``) or current (``VmRSS``).

    /proc is read rather than ``ru_maxrss``, which Linux carries over from the forking parent
    into the child across exec; ``VmHWM`` belongs to this process image alone.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def speaker_share(candidates: np.ndarray, windows: int) -> np.ndarray:
    """The candidates of consecutive takes in the middle of the database holding about
    ``windows`` of them: one speaker's share, as ``qpg match --speaker`` searches it (a BEAT
    database lists a speaker's takes one after another)."""
    take = np.asarray(candidates) // TAKE_CODES
    n_takes = int(take[-1]) + 1
    wanted = min(-(-windows // (TAKE_CODES - CODES_PER_STEP + 1)), n_takes)
    first = (n_takes - wanted) // 2
    return candidates[(take >= first) & (take < first + wanted)]


def run_worker(folder: Path, *, repeat: int, reference_steps: int, speaker: int = 0) -> dict:
    """Load the tables of ``folder``, time the searches and report as a dict. With ``speaker``,
    only :func:`speaker_share` of about that many candidates is searched."""
    load = os.getloadavg()[0]
    base_mb = rss_mb("VmRSS")
    arrays = read_arrays(folder, (*TABLE_FIELDS, "q_audio", "q_text"))
    if speaker:
        arrays["candidates"] = speaker_share(arrays["candidates"], speaker)
    t0 = time.perf_counter()
    # what qpg match does with a database: prepare the tables and hand them the stored symbol
    # index (k-means tokens; stroke tokens have none: the first search finds their distinct
    # windows; one speaker's search builds its own index, as load_search_tables does)
    tables = SearchTables(**{k: arrays.pop(k) for k in TABLE_FIELDS})
    index = None
    if (folder / "index_cells.npy").exists() and not speaker:
        stored = read_arrays(folder, [f"index_{k}" for k in INDEX_FIELDS])
        index = SymbolIndex.from_arrays({k: stored[f"index_{k}"] for k in INDEX_FIELDS})
        tables.use_index(index)
    prepare = time.perf_counter() - t0
    query = _query(arrays, len(arrays["q_audio"]))
    steps = np.arange(-(-query.n_codes // CODES_PER_STEP)) * CODES_PER_STEP

    # The first search as qpg match runs it: untraced (tracemalloc hooks every Python object's
    # allocation, such as the window strings the first search makes, and added 0.3-0.5 s of CPU
    # to it at 2M windows); its working memory is traced on fresh tables at the end.
    t0, cpu0 = time.perf_counter(), time.process_time()
    first = search_codes(tables, query)
    first_s, first_cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    cpu0 = time.process_time()
    search_s, result = _timed(lambda: search_codes(tables, query), repeat)
    search_cpu_s = (time.process_time() - cpu0) / repeat
    audio_s, _ = _timed(lambda: audio_minima_bulk(tables, query.audio_windows[steps]), 1)
    n = len(tables.candidates)
    if tables.distinct_windows is None:
        used = tables.symbol_index  # stored, or built by the first search
        share = np.mean([len(used.sharing(w)) for w in query.audio_windows[steps]]) / n
        compared = np.mean([len(used.matches(w)[0]) for w in query.audio_windows[steps]]) / n
    else:  # every distinct window is compared once
        share = compared = len(tables.distinct_windows[0]) / n
    text_s, _ = _timed(lambda: text_minima_bulk(tables, query.text_vectors[steps]), 1)
    deterministic = bool(np.array_equal(first.codes, result.codes))
    peak_mb = rss_mb("VmHWM")
    # every array the tables hold (inputs and derived; the phase stays in its file), the window
    # strings the object array points to, and the symbol index
    table_bytes = sum(
        v.nbytes
        for v in vars(tables).values()
        if isinstance(v, np.ndarray) and not isinstance(v, np.memmap)
    )
    # what the search prepared on first use: the distinct windows' runs per code and the
    # candidates' text blocks (their contexts, when copied: one speaker's)
    for v in (*(tables._pairs or ()), *(vars(tables._text).values() if tables._text else ())):
        if isinstance(v, np.ndarray) and v is not tables.text_vectors:
            table_bytes += v.nbytes
    # the strings made so far (the searches convert only what they compare; strings() with no
    # rows would convert them all)
    made = tables.strings(tables.converted())
    table_bytes += sum(sys.getsizeof(s) for s in made)
    index_build_s = None
    if tables._index is not None:
        used = tables._index  # stored, or built by the first search (one speaker's)
        table_bytes += used.symbols.nbytes + used.offsets.nbytes + used.cells.nbytes
        # what preparing would cost without the stored index (after the peak: not part of it)
        t0 = time.perf_counter()
        SymbolIndex.build(candidate_windows(tables.codes, tables.candidates, tables.audio_windows))
        index_build_s = time.perf_counter() - t0
    else:
        strings, inverse = tables.distinct_windows
        table_bytes += inverse.nbytes + sum(sys.getsizeof(s) for s in strings)

    out = {
        "windows": len(tables.candidates),
        "speaker": speaker,
        "load": load,
        "codes_sha1": hashlib.sha1(first.codes.tobytes()).hexdigest(),
        "positions": len(tables.codes),
        "contexts": len(tables.text_blocks.vectors),
        "steps": len(steps),
        "prepare_s": prepare,
        "index_build_s": index_build_s,
        "first_s": first_s,
        "first_cpu_s": first_cpu_s,
        "search_s": search_s,
        "search_cpu_s": search_cpu_s,
        "audio_s": audio_s,
        "text_s": text_s,
        "share": float(share),
        "compared": float(compared),
        "deterministic": deterministic,
        "tables_mb": table_bytes / 2**20,
        "base_mb": base_mb,
        "peak_mb": peak_mb,
    }
    if reference_steps > 0:
        short = _query(arrays, min(query.n_codes, reference_steps * CODES_PER_STEP))
        t0 = time.perf_counter()
        ref = search_codes(tables, short, options=MatchOptions(engine="reference"))
        out["reference_s"] = time.perf_counter() - t0
        out["fast_same_s"], fast = _timed(lambda: search_codes(tables, short), repeat)
        out["reference_steps"] = len(ref.steps)
        out["identical"] = bool(
            np.array_equal(ref.codes, fast.codes)
            and [s.position for s in ref.steps] == [s.position for s in fast.steps]
        )
    # the working memory of a first search (what it prepares on first use included): a search
    # on fresh tables under tracemalloc, after the peak was read (the tables were allocated
    # before tracing began)
    fresh = SearchTables(**{k: getattr(tables, k) for k in TABLE_FIELDS})
    if index is not None:
        fresh.use_index(index)
    tracemalloc.start()
    search_codes(fresh, query)
    out["work_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return out


def write_tables(folder: Path, windows: int, *, seconds: float, seed: int, tokens: str) -> float:
    """Generate the tables of one size into ``folder``; seconds taken."""
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    tables = synthetic_tables(windows, rng=rng, tokens=tokens)
    if not windows_pack(tables["audio_windows"]):
        # the symbol index is built with the database (build-db stores it in /audio/index)
        index = SymbolIndex.build(
            candidate_windows(tables["codes"], tables["candidates"], tables["audio_windows"])
        )
        write_arrays(folder, {f"index_{k}": v for k, v in index.to_arrays().items()})
        del index
    n_positions = len(tables["codes"])
    write_arrays(folder, tables)
    del tables
    write_keys(folder, n_positions, rng=rng)
    write_arrays(folder, synthetic_query(seconds, rng=rng, tokens=tokens))
    (folder / "complete").write_text("")
    return time.perf_counter() - t0


def run_worker_process(folder: Path, *, repeat: int, reference_steps: int, speaker: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", str(folder), "--repeat", str(repeat)]
    cmd += ["--reference-steps", str(reference_steps), "--speaker-windows", str(speaker)]
    return json_child(cmd, what=f"worker for {folder}")


def measure_size(
    windows: int,
    *,
    seconds: float,
    repeat: int,
    runs: int,
    reference_steps: int,
    seed: int,
    tokens: str,
    speaker: int = 0,
    keep: Path | None = None,
) -> list[list[dict]]:
    """Generate the tables of one size (or reuse them from ``keep``) and measure them in
    ``runs`` fresh subprocesses each; with ``speaker``, as many more that search one speaker's
    share. Returns the reports: one list of ``runs`` per kind (all windows, the speaker's)."""
    with tempfile.TemporaryDirectory(prefix="qpg-bench-match-") as work:
        folder = Path(work)
        if keep is not None:
            folder = keep / f"{tokens}-{windows}-seed{seed}-{seconds:g}s"
            folder.mkdir(parents=True, exist_ok=True)
        generate_s = 0.0
        if not (folder / "complete").exists():
            generate_s = write_tables(folder, windows, seconds=seconds, seed=seed, tokens=tokens)
        kinds = [0, speaker] if speaker else [0]
        reports: list[list[dict]] = [[] for _ in kinds]
        for run in range(runs):  # alternate the kinds: a load change hits both alike
            for k, share in enumerate(kinds):
                steps = reference_steps if run == 0 and not share else 0
                reports[k].append(
                    run_worker_process(folder, repeat=repeat, reference_steps=steps, speaker=share)
                )
    for kind in reports:
        kind[0]["generate_s"] = generate_s
    return reports


# ----------------------------------------------------------------------------------------------
# The whole qpg match, on a real demo database


def qpg_command() -> list[str]:
    exe = Path(sys.executable).with_name("qpg")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("qpg")
    if found is None:
        raise SystemExit("the qpg command is not installed (run make install)")
    return [found]


def run_checked(cmd: list[str], *, what: str, env: dict | None = None) -> tuple[float, str, str]:
    """Run a command that must succeed: its wall seconds, standard output and standard error."""
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, env=env)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"{what} failed ({' '.join(cmd)}):\n{done.stdout}{done.stderr[-3000:]}")
    return wall, done.stdout, done.stderr


def json_child(cmd: list[str], *, what: str, env: dict | None = None) -> dict:
    """Run a measuring child process that must succeed; the JSON object of its last line."""
    _, stdout, _ = run_checked(cmd, what=what, env=env)
    return json.loads(stdout.strip().splitlines()[-1])


def build_demo_database(folder: Path) -> Path:
    qpg = qpg_command()
    corpus, db = folder / "corpus", folder / "demo.h5"
    dt, _, _ = run_checked(
        [*qpg, "demo-corpus", str(corpus), "--speakers", "2", "--takes", "6", "--seconds", "60"],
        what="qpg demo-corpus",
    )
    print(f"  qpg demo-corpus (2 speakers x 6 takes x 60 s): {dt:.1f} s")
    dt, _, _ = run_checked(
        [*qpg, "build-db", str(corpus), "-o", str(db), "--preset", "tiny", "--epochs", "2"],
        what="qpg build-db",
    )
    print(f"  qpg build-db --preset tiny --epochs 2: {dt:.1f} s")
    return db


def write_clip(folder: Path, seconds: float) -> tuple[Path, Path]:
    """A held-out demo take (test take number, another seed) of ``seconds``."""
    from qpg_cli.demo_corpus import SPEAKERS, plan_take, write_demo_take

    stem = write_demo_take(plan_take(SPEAKERS[0], 1, seconds=seconds, seed=99), folder)
    return stem.with_suffix(".wav"), stem.with_suffix(".TextGrid")


# Run by a fresh interpreter: the imports of qpg match are timed before this file (which imports
# numpy, rapidfuzz and torch itself) is loaded.
MATCH_WORKER = (
    "import sys, time; t0 = time.perf_counter(); import qpg_cli.match, qpg_cli.decode; "
    "import_s = time.perf_counter() - t0; sys.path.insert(0, sys.argv[1]); import bench_match; "
    "bench_match.match_worker_main(sys.argv[2:], import_s=import_s)"
)


def match_worker_main(argv: list[str], *, import_s: float) -> None:
    """Print the step timings of :func:`run_match_worker` as one JSON line."""
    db, wav, transcript, out = (Path(a) for a in argv)
    print(json.dumps(run_match_worker(db, wav, transcript, out, import_s=import_s)))


def run_match_worker(db: Path, wav: Path, transcript: Path, out: Path, *, import_s: float) -> dict:
    """The steps of ``qpg match`` one by one, cold, in this (fresh) process."""
    from qpg_cli import match as qmatch
    from qpg_cli.audio import SAMPLE_RATE, load_audio
    from qpg_cli.bvh import write_bvh
    from qpg_cli.constants import FEATURE_FPS, FRAMES_PER_CODE
    from qpg_cli.database import open_database
    from qpg_cli.decode import decode_motion
    from qpg_cli.options import DEFAULT_DECODE
    from qpg_cli.text import SentenceEmbedder, code_contexts, embed_unique
    from qpg_cli.tokens.frames import frame_features
    from qpg_cli.transcript import read_transcript

    seconds: dict[str, float] = {"import qpg_cli.match (h5py, no torch)": import_s}
    t0 = time.perf_counter()
    database = open_database(db)
    wav_data = load_audio(wav, sr=SAMPLE_RATE)
    words = read_transcript(transcript)
    seconds["open db, read audio + words"] = time.perf_counter() - t0
    duration = len(wav_data) / SAMPLE_RATE
    n_codes = max(1, -(-max(1, round(duration * FEATURE_FPS)) // FRAMES_PER_CODE))
    t = time.perf_counter()
    frame_features(np.zeros(1600, dtype=np.float32))  # librosa imports its parts on first use
    seconds["librosa first use (imports)"] = time.perf_counter() - t
    t = time.perf_counter()
    tokenizer = qmatch.load_tokenizer(database)
    windows = audio_windows(
        tokenizer.tokenize(wav_data), n_codes=n_codes, entries=tokenizer.entries
    )
    seconds["audio tokens + windows"] = time.perf_counter() - t
    t = time.perf_counter()
    embedder = SentenceEmbedder()
    embedder.embed([""])  # the sentence model's import and load, timed apart from the embedding
    seconds["sentence model import + load"] = time.perf_counter() - t
    t = time.perf_counter()
    unique, index = embed_unique(code_contexts(list(words.words), n_codes=n_codes), embedder)
    vectors = to_text_grid(unique)[index]
    seconds[f"embed {len(unique)} contexts"] = time.perf_counter() - t
    t = time.perf_counter()
    tables = qmatch.load_search_tables(database)
    seconds["load search tables"] = time.perf_counter() - t
    t = time.perf_counter()
    query = Query(n_codes=n_codes, audio_windows=windows, text_vectors=vectors)
    result = search_codes(tables, query)
    seconds["search"] = time.perf_counter() - t
    t = time.perf_counter()
    motion = decode_motion(
        database,
        result.codes,
        duration=duration,
        mode=DEFAULT_DECODE,  # as qpg match decodes
        positions=np.array([step.position for step in result.steps], dtype=np.int64),
    )
    write_bvh(out, motion)
    seconds["decode + write BVH"] = time.perf_counter() - t
    seconds["total"] = sum(seconds.values())
    info = {
        "windows": len(tables.candidates),
        "hours": len(tables.codes) * CODE_SECONDS / 3600,
        "contexts": len(tables.text_vectors),
        "preset": database.config.get("preset", "?"),
    }
    database.close()
    return {"seconds": seconds, **info}


def bench_qpg_match(db: Path | None, *, seconds: float, repeat: int) -> None:
    with tempfile.TemporaryDirectory(prefix="qpg-bench-match-db-") as work:
        folder = Path(work)
        if db is None:
            print("building a demo database:")
            db = build_demo_database(folder)
        wav, transcript = write_clip(folder / "clip", seconds)
        cmd = [*qpg_command(), "match", str(wav), str(transcript), "--db", str(db)]
        walls = []
        for i in range(repeat):
            out = str(folder / f"out{i}.bvh")
            walls.append(run_checked([*cmd, "-o", out], what="qpg match")[0])
        same = all(
            (folder / f"out{i}.bvh").read_bytes() == (folder / "out0.bvh").read_bytes()
            for i in range(repeat)
        )
        steps = json_child(
            [sys.executable, "-c", MATCH_WORKER, str(Path(__file__).resolve().parent)]
            + [str(p) for p in (db, wav, transcript, folder / "steps.bvh")],
            what="match breakdown",
        )
        same_steps = (folder / "steps.bvh").read_bytes() == (folder / "out0.bvh").read_bytes()
    print(
        f"database {db.name}: preset {steps['preset']}, {steps['windows']} windows "
        f"({steps['hours'] * 60:.1f} min), {steps['contexts']} distinct contexts"
    )
    runs = ", ".join(f"{w:.2f}" for w in walls)
    print(
        f"qpg match of a {seconds:g}-s clip (wav + TextGrid), whole command as a subprocess: "
        f"{min(walls):.2f} s best of {repeat} ({runs} s); target < 15 s; "
        + (f"outputs byte-identical: {'yes' if same else 'NO'}" if repeat > 1 else "one run")
    )
    print("the same steps one by one, in a fresh process:")
    for name, value in steps["seconds"].items():
        print(f"  {name:>36}: {value:6.2f} s")
    print(f"  (steps give the same BVH as qpg match: {'yes' if same_steps else 'NO'})")


# ----------------------------------------------------------------------------------------------


def span(values: list[float], digits: int) -> str:
    """``lo-hi`` of the values (one value if all are equal at that precision)."""
    lo, hi = f"{min(values):.{digits}f}", f"{max(values):.{digits}f}"
    return lo if lo == hi else f"{lo}-{hi}"


def print_size_table(rows: list[list[dict]], seconds: float) -> None:
    """One line per size (and per speaker share), each value the range over its runs."""
    steps = rows[0][0]["steps"]
    runs = max(len(r) for r in rows)
    print(
        f"search of {seconds:g} s of speech ({steps} steps, fast engine, both modalities, phase), "
        f"time in s (warm: best of the repeats), memory in MB; ranges over {runs} fresh "
        "process(es) per row"
    )
    header = (
        f"{'windows':>13} {'hours':>5} {'contexts':>8} {'share':>6} {'comp':>5} {'load':>9} "
        f"{'prepare':>9} {'index':>5} {'first':>11} {'cpu':>11} {'search':>11} {'cpu':>11} "
        f"{'audio':>11} {'text':>11} {'loop':>5} {'tables':>6} {'work':>5} {'base':>4} "
        f"{'peak':>9}"
    )
    print(header)
    for reports in rows:
        r = reports[0]

        def col(key: str, digits: int, reports=reports) -> str:
            return span([x[key] for x in reports], digits)

        hours = r["positions"] * CODE_SECONDS / 3600
        loop = max(min(x["search_s"] - x["audio_s"] - x["text_s"] for x in reports), 0.0)
        index_s = "-" if r["index_build_s"] is None else f"{r['index_build_s']:.2f}"
        name = format_size(r["windows"])
        if r["speaker"]:
            name = f"speaker {name}"
        print(
            f"{name:>13} {hours:5.1f} {r['contexts']:8d} "
            f"{100 * r['share']:5.1f}% {100 * r['compared']:4.1f}% {col('load', 2):>9} "
            f"{col('prepare_s', 2):>9} {index_s:>5} {col('first_s', 3):>11} "
            f"{col('first_cpu_s', 3):>11} {col('search_s', 3):>11} {col('search_cpu_s', 3):>11} "
            f"{col('audio_s', 3):>11} {col('text_s', 3):>11} "
            f"{loop:5.3f} {r['tables_mb']:6.0f} {r['work_mb']:5.0f} {r['base_mb']:4.0f} "
            f"{col('peak_mb', 0):>9}"
        )
    print(
        "  hours: motion of the database (a speaker's row: the same tables, its share of the\n"
        "  candidates searched); contexts: those multiplied by the text term (a speaker's: the\n"
        "  ones its candidates use); share: windows sharing an audio symbol with a query; comp:\n"
        "  those compared (2+ equal pairs); with stroke tokens both are the distinct windows,\n"
        "  each compared once; load: 1-minute load average at each run's start;\n"
        "  prepare: SearchTables() + reading the stored symbol index (k-means tokens; with stroke\n"
        "  tokens the first search finds the distinct windows); index: building the index instead\n"
        "  (what a k-means database without /audio/index costs, not counted in prepare);\n"
        "  first: first search (cold caches, what qpg match runs); search: warm; cpu: the\n"
        "  process's CPU seconds (all threads) of each, what a busy machine stretches least;\n"
        "  loop = search - audio - text (best run); tables: arrays, index, text blocks and the\n"
        "  window strings converted; work: tracemalloc peak of a first search (on fresh tables,\n"
        "  after the other measurements); base: resident after\n"
        "  the imports (numpy, h5py, rapidfuzz); peak: peak resident memory of the measuring\n"
        "  process (imports, tables, searches)"
    )
    if not all(x["deterministic"] for reports in rows for x in reports):
        print("  WARNING: repeated searches gave different codes")
    if any(len({x["codes_sha1"] for x in reports}) > 1 for reports in rows):
        print("  WARNING: fresh processes gave different codes")


def print_reference(r: dict) -> None:
    ratio = r["reference_s"] / r["fast_same_s"]
    per_step_ref = r["reference_s"] / r["reference_steps"]
    print(
        f"fast vs reference engine on {format_size(r['windows'])} windows, same input, "
        f"first {r['reference_steps']} of {r['steps']} steps:"
    )
    print(
        f"  reference {r['reference_s']:.2f} s ({per_step_ref:.3f} s/step, "
        f"~{per_step_ref * r['steps']:.1f} s for all {r['steps']} steps), "
        f"fast {r['fast_same_s']:.4f} s: {ratio:.0f}x faster (target >= 100x); "
        f"identical codes and positions: {'yes' if r['identical'] else 'NO'}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", help="database sizes in windows [10k,100k,500k,2M]")
    parser.add_argument("--quick", action="store_true", help="10k,100k, 4 reference steps")
    parser.add_argument("--db", type=Path, help="time qpg match on this database")
    parser.add_argument("--reference-steps", type=int, help="steps for the reference engine")
    parser.add_argument("--repeat", type=int, help="warm runs per measurement [3; 1 if --quick]")
    parser.add_argument(
        "--runs", type=int, help="fresh processes per size (first searches) [3; 1 if --quick]"
    )
    parser.add_argument(
        "--speaker-windows",
        default="108k",
        help="at the largest size, also search one speaker's share of this many windows "
        "[108k: a 4-hour speaker; 0: not]",
    )
    parser.add_argument(
        "--tables", type=Path, help="keep the generated tables in this folder and reuse them"
    )
    parser.add_argument("--seconds", type=float, default=24.0, help="utterance length [24]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--tokens",
        choices=sorted(TOKEN_KINDS),
        default="stroke",
        help="audio tokens of the synthetic tables [stroke, the default tokenizer's]",
    )
    parser.add_argument("--no-match", action="store_true", help="skip the qpg match part")
    parser.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    repeat = args.repeat or (1 if args.quick else 3)
    try:
        speaker = parse_size(args.speaker_windows)
    except ValueError:
        parser.error(f"--speaker-windows takes a number like 108k, not {args.speaker_windows!r}")
    if args.worker is not None:
        report = run_worker(
            args.worker,
            repeat=repeat,
            reference_steps=max(args.reference_steps or 0, 0),
            speaker=speaker,
        )
        print(json.dumps(report))
        return 0
    runs = max(args.runs or (1 if args.quick else 3), 1)

    try:
        sizes = [
            parse_size(s)
            for s in (args.sizes or ("10k,100k" if args.quick else "10k,100k,500k,2M")).split(",")
        ]
    except ValueError:
        parser.error(f"--sizes takes numbers like 10k,100k,2M, not {args.sizes!r}")
    if any(s < 1 for s in sizes):
        parser.error("sizes must be positive")
    ref_size = min(sizes, key=lambda s: abs(np.log(s / 100_000)))
    ref_steps = (
        args.reference_steps if args.reference_steps is not None else (4 if args.quick else 45)
    )
    print(
        f"{os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}; numpy {np.__version__}; "
        f"python {sys.version.split()[0]}"
    )
    rows = []
    for size in sizes:
        print(f"measuring {format_size(size)} windows ...", file=sys.stderr, flush=True)
        rows += measure_size(
            size,
            seconds=args.seconds,
            # large tables: one warm run (the first, traced run has warmed the caches)
            repeat=repeat if args.repeat or size <= 200_000 else 1,
            runs=runs,
            reference_steps=ref_steps if size == ref_size else 0,
            seed=args.seed,
            tokens=args.tokens,
            speaker=speaker if size == max(sizes) and 0 < speaker < size else 0,
            keep=args.tables,
        )
    print(f"audio tokens of the synthetic tables: {args.tokens}")
    print_size_table(rows, args.seconds)
    print()
    for r in (x for reports in rows for x in reports):
        if "reference_s" in r:
            print_reference(r)
    if not args.no_match:
        print()
        bench_qpg_match(
            args.db, seconds=args.seconds, repeat=max(repeat, 2) if not args.quick else 1
        )
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
