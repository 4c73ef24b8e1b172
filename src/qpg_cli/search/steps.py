"""The step loop: a sequence of database codes for an utterance, one 4-code step at a time."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from ..constants import CODES_PER_STEP
from ..inertialize import pose_difference
from ..options import MatchOptions
from .audio_minima import audio_minima_bulk
from .order import stable_rank
from .phase import phase_distance
from .reference import ReferenceModality
from .tables import BulkMinima, Query, SearchTables, code_range
from .text_minima import text_minima_bulk

FREQ_WEIGHT_DEN = 20  # frequency weight 0.05 = 1 / 20
QUERY_CHUNK = 64  # steps whose distances are computed together (bounds the working memory)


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


def _tied_positions(
    tables: SearchTables, found: BulkModality | ReferenceModality | None, s: int, i: int
) -> np.ndarray:
    """Database positions of present code ``i`` at its minimum at step ``s``, ascending (pose
    alone: every candidate of the code)."""
    if found is None:
        lo, hi = code_range(tables, i)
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
    options: MatchOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> SearchResult:
    """Choose database codes for an utterance.

    Parameters
    ----------
    tables : SearchTables
    query : Query
        Per-code features; a modality is used only if its flag is on and its features are given.
    options : MatchOptions, optional
        What the search reads of them (None: the defaults):

        - ``seed`` picks the initial database position (code and phase seed come from the same
          place);
        - ``use_audio``, ``use_text``, ``use_phase``, the paper's ablations. Phase guidance
          compares the audio and text winners when both modalities are on, else the top two of
          the one modality; without phase the audio winner is taken (text winner when audio is
          off), and with both modalities the combined score 20·(rank_pose + rank_audio +
          rank_text) + rank_usage decides, the position coming from the modality in which that
          code ranks better (audio on ties);
        - ``engine``, fast or reference (the same result);
        - ``decode.joins_ties``: of a code's candidates at its minimum, take the one whose first
          frame joins best onto the frame after the last step (``tables.keys``); else the first
          in database order.

    Returns
    -------
    SearchResult
        ``codes`` has exactly ``query.n_codes`` entries.

    Notes
    -----
    The last emitted code is never chosen again, except in a database whose candidates all start
    with that one code: there it continues itself (every flag combination, both engines).
    """
    options = options if options is not None else MatchOptions()
    seed, engine, join = options.seed, options.engine, options.decode.joins_ties
    use_audio, use_text, use_phase = options.use_audio, options.use_text, options.use_phase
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
