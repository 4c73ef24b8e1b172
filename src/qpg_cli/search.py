"""Phase-guided motion matching over a gesture database: the search itself, on arrays only.

This module knows nothing of files. It turns per-code query features of an utterance (audio-token
windows and text-context vectors, one per output code) into a sequence of database codes, following
the clean per-step algorithm of QPGesture (algorithm.md §6.9):

* each step emits 4 codes (0.533 s); the loop runs continuously over the whole utterance;
* pose term: rank of the signature distance from the last emitted code (which is masked, so a code
  is never continued by itself) plus 0.05 × the rank of the code's usage (frequent codes favoured);
* audio term: per code, the minimum Levenshtein distance between the query window and every
  database window of that code; text term: likewise with the cosine distance of context vectors;
* each modality's winner is the code with the best combined rank; phase guidance (§5.4) picks
  between the audio and the text winner; the winner's 4-code continuation is emitted.

Ties are broken deterministically: sorts are stable, a per-code minimum keeps the first database
position (take order, then time), and among equal scores the lower code id wins. Scores are kept
as integers (20·rank_pose + rank_usage + 20·rank_modality, i.e. the 0.05 weight times 20), so both
engines compare exactly the same numbers. Codes absent from the database are never candidates.

Two engines compute the same result:

* ``"fast"`` (default): the audio and text distances of all steps do not depend on the path taken,
  so they are computed up front in bulk (one ``rapidfuzz.process.cdist`` call, one matrix product),
  and only the cheap per-step choice runs sequentially;
* ``"reference"``: a plain loop over every database window at every step, kept as the correctness
  oracle and the benchmark baseline.

Text vectors live on a 1/2048 grid (see :func:`to_text_grid`), which makes every float32 dot product
exact whatever the summation order, so the two engines' text distances agree bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from rapidfuzz.distance import Levenshtein
from rapidfuzz.process import cdist

from .models.audio_tokens import windows_to_strings

CODES_PER_STEP = 4
FREQ_WEIGHT_DEN = 20  # frequency weight 0.05 = 1 / 20
PHASE_WINDOW = 8  # N_phase
PHASE_STRIDE = 3  # N_stride
TEXT_GRID = 2048
ENGINES = ("fast", "reference")


def to_text_grid(vectors: np.ndarray) -> np.ndarray:
    """Round unit vectors to multiples of 1/2048, stored as float16 (exactly representable).

    With components k/2048 and norms close to 1, every partial sum of a dot product is a multiple
    of 2⁻²² below 2 in magnitude, which float32 represents exactly: dot products are then exact and
    independent of summation order (BLAS blocking, FMA). The rounding changes a cosine by ~1e-4.
    """
    return (np.round(np.asarray(vectors, dtype=np.float64) * TEXT_GRID) / TEXT_GRID).astype(
        np.float16
    )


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
    phase : (8P, 2M) float16 or float32
        Per-frame phase features; position ``p`` covers rows ``8p .. 8p+7``.
    audio_windows : (P, W) int32
        Audio-token window of every position.
    text_vectors : (U, E) float16
        Distinct context vectors on the text grid; ``text_index`` (P,) maps positions to rows.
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
    _strings: list[str] | None = field(init=False, default=None)
    _rows: np.ndarray | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self.codes = np.asarray(self.codes, dtype=np.int64)
        self.candidates = np.asarray(self.candidates, dtype=np.int64)
        if self.candidates.size == 0:
            raise ValueError("the database has no position with a 4-code continuation")
        self.cand_code = self.codes[self.candidates]
        # Candidates grouped by code; within a code, database order (stable sort).
        self.order = np.argsort(self.cand_code, kind="stable")
        self.present, self.seg_start = np.unique(self.cand_code[self.order], return_index=True)
        k = self.code_distance.shape[0]
        usage = np.asarray(self.usage, dtype=np.float64)
        g = 1.0 - usage / max(usage.sum(), 1.0)
        self.freq_rank = np.full(k, k, dtype=np.int64)
        self.freq_rank[self.present] = stable_rank(g[self.present])

    @property
    def sorted_strings(self) -> list[str]:
        """Candidate audio windows as rapidfuzz strings, in code order (built on first use)."""
        if self._strings is None:
            self._strings = windows_to_strings(self.audio_windows[self.candidates[self.order]])
        return self._strings

    @property
    def sorted_rows(self) -> np.ndarray:
        """Text-vector row of every candidate, in code order (built on first use)."""
        if self._rows is None:
            self._rows = self.text_index[self.candidates[self.order]]
        return self._rows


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
    text_vectors : (n_codes, E) float32 or None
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
        two frames (N_phase 8, N_stride 3; algorithm.md §5.4).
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
# Bulk distances (fast engine)


def audio_minima_bulk(
    tables: SearchTables, windows: np.ndarray, *, chunk: int = 64
) -> tuple[np.ndarray, None]:
    """Per-code minimum Levenshtein distance for every query window, in bulk.

    The candidates' strings are kept in code order, so one ``np.minimum.reduceat`` gives every
    code's minimum; the first position reaching it is looked up later, only for the one or two
    codes a step considers (:func:`_first_candidate`).

    Parameters
    ----------
    windows : (S, W) int
        One audio window per step.

    Returns
    -------
    minimum : (S, n_present) uint8, None
    """
    queries = windows_to_strings(windows)
    mins = []
    for start in range(0, len(queries), chunk):  # many queries per call: rapidfuzz's fast path
        dist = cdist(
            queries[start : start + chunk],
            tables.sorted_strings,
            scorer=Levenshtein.distance,
            dtype=np.uint8,
            workers=-1,
        )
        mins.append(np.minimum.reduceat(dist, tables.seg_start, axis=1))
    return np.concatenate(mins), None


def _text_distances(tables: SearchTables, queries: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """1 − cosine between queries (E, S) float32 and the context rows ``rows``: (len(rows), S).

    Vectors stay float16 in memory and are widened block by block; on the text grid the float32
    products are exact, so every path computes the same numbers.
    """
    block = 65536
    out = np.empty((len(rows), queries.shape[1]), dtype=np.float32)
    for b in range(0, len(rows), block):
        out[b : b + block] = tables.text_vectors[rows[b : b + block]].astype(np.float32) @ queries
    return np.float32(1.0) - out


def text_minima_bulk(
    tables: SearchTables, vectors: np.ndarray, *, chunk: int = 64
) -> tuple[np.ndarray, None]:
    """Per-code minimum cosine distance for every query context vector, in bulk.

    Parameters
    ----------
    vectors : (S, E) float32 on the text grid

    Returns
    -------
    minimum : (S, n_present) float32, None
    """
    unique = np.arange(len(tables.text_vectors))
    mins = []
    for start in range(0, len(vectors), chunk):
        queries = np.asarray(vectors[start : start + chunk], np.float32).T
        dist = _text_distances(tables, queries, unique)[tables.sorted_rows]  # (N, s), code order
        mins.append(np.minimum.reduceat(dist, tables.seg_start, axis=0).T)
    return np.concatenate(mins), None


def _first_candidate(
    tables: SearchTables, modality: str, i: int, query: np.ndarray, minimum: float
) -> int:
    """Index into ``tables.candidates`` of present code ``i``'s first window at ``minimum``."""
    lo = int(tables.seg_start[i])
    hi = int(tables.seg_start[i + 1]) if i + 1 < len(tables.seg_start) else len(tables.order)
    if modality == "audio":
        (q,) = windows_to_strings(np.asarray(query)[None])
        d = cdist([q], tables.sorted_strings[lo:hi], scorer=Levenshtein.distance, dtype=np.uint8)
        d = d[0]
    else:
        q = np.asarray(query, np.float32)[:, None]
        d = _text_distances(tables, q, tables.sorted_rows[lo:hi])[:, 0]
    return int(tables.order[lo + int(np.flatnonzero(d == minimum)[0])])


# ----------------------------------------------------------------------------------------------
# The sequential part


def _pose_rank(tables: SearchTables, last_code: int) -> np.ndarray:
    """Rank of the signature distance from ``last_code`` among present codes, (n_present,).

    The last code itself is masked (ranked after every other code, never chosen).
    """
    d = tables.code_distance[last_code, tables.present].astype(np.float64)
    d[tables.present == last_code] = np.inf
    return stable_rank(d)


def _modal_winners(
    tables: SearchTables, pose_score: np.ndarray, minimum: np.ndarray, mask: np.ndarray, top: int
) -> list[int]:
    """Indices (into ``tables.present``) of the ``top`` best codes by combined integer score."""
    score = pose_score + FREQ_WEIGHT_DEN * stable_rank(minimum)
    score = np.where(mask, score, np.iinfo(np.int64).max)
    order = np.argsort(score, kind="stable")  # ties: lower code id (present is sorted)
    return [int(i) for i in order[:top] if mask[i]]


def _position(
    tables: SearchTables,
    found: tuple[np.ndarray, np.ndarray | None] | None,
    query: np.ndarray | None,
    step: int,
    modality: str,
    i: int,
) -> int:
    """Database position of present code ``i`` as found by ``modality`` at ``step``."""
    if modality == "pose":  # first database occurrence of the code
        return int(tables.candidates[tables.order[tables.seg_start[i]]])
    minimum, first = found
    if first is not None:  # the reference engine found it already
        return int(tables.candidates[first[step][i]])
    n = _first_candidate(tables, modality, i, query[step], minimum[step][i])
    return int(tables.candidates[n])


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
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, not {engine!r}")
    audio_on = use_audio and query.audio_windows is not None
    text_on = use_text and query.text_vectors is not None
    step_codes = _step_codes(query.n_codes)

    def padded(features: np.ndarray) -> np.ndarray:
        # The last partial step reads the last code's features (the output is trimmed anyway).
        return features[np.minimum(step_codes, len(features) - 1)]

    q_aud = padded(query.audio_windows) if audio_on else None
    q_txt = padded(query.text_vectors) if text_on else None
    if engine == "fast":
        aud = audio_minima_bulk(tables, q_aud) if audio_on else None
        txt = text_minima_bulk(tables, q_txt) if text_on else None
    else:
        aud = _reference_minima(tables, q_aud, "audio") if audio_on else None
        txt = _reference_minima(tables, q_txt, "text") if text_on else None

    rng = np.random.default_rng(seed)
    seed_pos = int(tables.candidates[rng.integers(len(tables.candidates))])
    last_code = int(tables.codes[seed_pos])
    seed_phase = tables.phase[8 * seed_pos : 8 * seed_pos + 8]
    emitted: list[int] = []
    steps: list[Step] = []
    for s, q_code in enumerate(step_codes):
        pose = _pose_rank(tables, last_code)
        pose_score = FREQ_WEIGHT_DEN * pose + tables.freq_rank[tables.present]
        mask = tables.present != last_code
        cands: list[tuple[str, int]] = []  # (modality, present index)
        if audio_on and text_on and use_phase:
            a = _modal_winners(tables, pose_score, aud[0][s], mask, 1)
            t = _modal_winners(tables, pose_score, txt[0][s], mask, 1)
            cands = [("audio", a[0]), ("text", t[0])]
        elif audio_on and text_on:
            score = (
                pose_score
                + FREQ_WEIGHT_DEN * stable_rank(aud[0][s])
                + FREQ_WEIGHT_DEN * stable_rank(txt[0][s])
            )
            score = np.where(mask, score, np.iinfo(np.int64).max)
            best = int(np.argsort(score, kind="stable")[0])
            ra, rt = stable_rank(aud[0][s])[best], stable_rank(txt[0][s])[best]
            cands = [("text" if rt < ra else "audio", best)]
        elif audio_on or text_on:
            name, (minimum, _) = ("audio", aud) if audio_on else ("text", txt)
            top = 2 if use_phase else 1
            cands = [(name, i) for i in _modal_winners(tables, pose_score, minimum[s], mask, top)]
        else:
            order = np.argsort(np.where(mask, pose_score, np.iinfo(np.int64).max), kind="stable")
            cands = [("pose", int(order[0]))]

        positions = [
            _position(tables, *((aud, q_aud) if m == "audio" else (txt, q_txt)), s, m, i)
            for m, i in cands
        ]
        phase_d: dict[str, float] | None = None
        choice = 0
        if use_phase and len(cands) == 2:
            d = [phase_distance(seed_phase, tables.phase[8 * p : 8 * p + 8]) for p in positions]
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
        seed_phase = tables.phase[8 * tail : 8 * tail + 8]
        steps.append(
            Step(
                index=s,
                query_code=int(q_code),
                winner=modality,
                position=pos,
                codes=chunk,
                audio_distance=int(aud[0][s][ci]) if audio_on else None,
                text_distance=float(txt[0][s][ci]) if text_on else None,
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
                vector = tables.text_vectors[db_rows[n]].astype(np.float32)
                d = float(np.float32(1.0) - np.dot(vector, query))
            code = int(tables.codes[p])
            if code not in best or d < best[code][0]:  # strict: first occurrence wins ties
                best[code] = (d, n)
        for code, (d, n) in best.items():
            minimum[s, present_index[code]] = d
            first[s, present_index[code]] = n
    return minimum, first
