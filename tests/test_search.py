"""The search on synthetic tables: both engines agree, flags do what they say, invariants hold."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from rapidfuzz.distance import Levenshtein
from rapidfuzz.process import cdist

from qpg_cli import search
from qpg_cli.constants import CODES_PER_STEP
from qpg_cli.options import DecodeMode, MatchOptions
from qpg_cli.search import (
    Query,
    SearchTables,
    SymbolIndex,
    candidate_windows,
    phase_distance,
    search_codes,
    stable_rank,
    text_distance,
    to_text_grid,
)
from qpg_cli.tokens.windows import windows_to_strings


def random_keys(rng: np.random.Generator, p: int, joints: int = 5) -> np.ndarray:
    """Join keys of ``p`` positions: unit quaternions and angular velocities, float16 as stored."""
    keys = rng.normal(size=(p, joints, 7))
    keys[..., :4] /= np.linalg.norm(keys[..., :4], axis=-1, keepdims=True)
    return keys.astype(np.float16)


def make_tables(rng: np.random.Generator, *, takes=6, codes_per_take=60, k=48, vocab=12):
    """Tables shaped like a real database, with small alphabets so that ties are frequent."""
    p = takes * codes_per_take
    codes = rng.integers(0, k - 8, size=p)  # the last 8 codes never occur
    position = np.tile(np.arange(codes_per_take), takes)
    candidates = np.flatnonzero(position + CODES_PER_STEP <= codes_per_take)
    signatures = rng.normal(size=(k, 9))
    code_distance = np.linalg.norm(signatures[:, None] - signatures[None], axis=-1)
    usage = np.bincount(codes, minlength=k)
    phase = rng.normal(size=(8 * p, 4)).astype(np.float32)
    audio_windows = rng.integers(0, vocab, size=(p, 11)).astype(np.int32)
    contexts = rng.normal(size=(20, 16))
    contexts /= np.linalg.norm(contexts, axis=1, keepdims=True)
    text_vectors = to_text_grid(contexts)  # int16 grid units, as the database holds them
    text_index = rng.integers(0, 20, size=p)
    return SearchTables(
        keys=random_keys(rng, p),
        codes=codes,
        candidates=candidates,
        code_distance=code_distance.astype(np.float32),
        usage=usage,
        phase=phase,
        audio_windows=audio_windows,
        text_vectors=text_vectors,
        text_index=text_index,
    )


def make_query(rng, tables, n_codes, *, vocab=12):
    windows = rng.integers(0, vocab, size=(n_codes, 11)).astype(np.int32)
    vectors = tables.text_vectors[rng.integers(0, len(tables.text_vectors), size=n_codes)]
    return Query(n_codes=n_codes, audio_windows=windows, text_vectors=vectors)


FLAGS = list(itertools.product([True, False], repeat=3))


def joined(join: bool) -> DecodeMode:
    """A decode mode whose search joins tied positions (``join``) or takes the first."""
    return DecodeMode.FRAMES if join else DecodeMode.VQVAE


REFERENCE = MatchOptions(engine="reference")


@pytest.mark.parametrize("join", [True, False])
@pytest.mark.parametrize(("use_audio", "use_text", "use_phase"), FLAGS)
def test_fast_engine_equals_reference(rng, use_audio, use_text, use_phase, join):
    tables = make_tables(rng)
    query = make_query(rng, tables, 37)
    kw = MatchOptions(
        seed=3, use_audio=use_audio, use_text=use_text, use_phase=use_phase, decode=joined(join)
    )
    fast = search_codes(tables, query, options=kw.replace(engine="fast"))
    ref = search_codes(tables, query, options=kw.replace(engine="reference"))
    assert np.array_equal(fast.codes, ref.codes)
    assert [s.position for s in fast.steps] == [s.position for s in ref.steps]
    assert [s.winner for s in fast.steps] == [s.winner for s in ref.steps]


@pytest.mark.parametrize("n_codes", [1, 3, 4, 5, 37, 64])
def test_output_has_exactly_the_codes_asked_for(rng, n_codes):
    tables = make_tables(rng)
    result = search_codes(tables, make_query(rng, tables, n_codes))
    assert result.codes.shape == (n_codes,)
    assert len(result.steps) == -(-n_codes // CODES_PER_STEP)


def test_search_is_deterministic_and_seed_matters(rng):
    tables = make_tables(rng)
    query = make_query(rng, tables, 40)
    a = search_codes(tables, query, options=MatchOptions(seed=1))
    b = search_codes(tables, query, options=MatchOptions(seed=1))
    assert np.array_equal(a.codes, b.codes)
    seeds = {
        search_codes(tables, query, options=MatchOptions(seed=s)).seed_position for s in range(8)
    }
    assert len(seeds) > 1


def test_chunks_are_database_continuations_of_present_codes(rng):
    tables = make_tables(rng)
    result = search_codes(tables, make_query(rng, tables, 40))
    present = set(tables.present.tolist())
    previous_last = int(tables.codes[result.seed_position])
    for step in result.steps:
        p = step.position
        assert p in set(tables.candidates.tolist())
        assert step.codes == tables.codes[p : p + CODES_PER_STEP].tolist()
        assert step.codes[0] in present
        assert step.codes[0] != previous_last  # the current code is never continued by itself
        previous_last = step.codes[-1]


@pytest.mark.parametrize("ends", ["same code", "other codes"])
@pytest.mark.parametrize(("use_audio", "use_text", "use_phase"), FLAGS)
def test_a_database_of_one_code_continues_that_code(rng, ends, use_audio, use_text, use_phase):
    """Every candidate starts with code 5: masking the last code would leave no winner, so the
    only code continues itself, in both engines (the take ends, never a candidate's start, may
    hold other codes: then the last emitted code is not a present one)."""
    tables = make_tables(rng, takes=3, codes_per_take=20, k=16)
    codes = np.full_like(tables.codes, 5)
    if ends == "other codes":
        codes[np.setdiff1d(np.arange(len(codes)), tables.candidates)] = 2
    one = SearchTables(
        codes=codes,
        candidates=tables.candidates,
        code_distance=tables.code_distance,
        usage=np.bincount(codes, minlength=16),
        phase=tables.phase,
        audio_windows=tables.audio_windows,
        text_vectors=tables.text_vectors,
        text_index=tables.text_index,
        keys=tables.keys,
    )
    assert one.present.tolist() == [5]
    query = make_query(rng, one, 23)
    kw = MatchOptions(seed=1, use_audio=use_audio, use_text=use_text, use_phase=use_phase)
    fast = search_codes(one, query, options=kw.replace(engine="fast"))
    ref = search_codes(one, query, options=kw.replace(engine="reference"))
    assert np.array_equal(fast.codes, ref.codes) and len(fast.codes) == 23
    assert [s.position for s in fast.steps] == [s.position for s in ref.steps]
    assert [s.winner for s in fast.steps] == [s.winner for s in ref.steps]
    for step in fast.steps:
        assert step.position in set(one.candidates.tolist())
        assert step.codes == codes[step.position : step.position + CODES_PER_STEP].tolist()
        assert step.codes[0] == 5


def test_no_text_means_no_step_is_won_by_text(rng):
    tables = make_tables(rng)
    query = make_query(rng, tables, 40)
    full = search_codes(tables, query)
    assert {s.winner for s in full.steps} <= {"audio", "text"}
    no_text = search_codes(tables, query, options=MatchOptions(use_text=False))
    assert {s.winner for s in no_text.steps} == {"audio"}
    no_audio = search_codes(tables, query, options=MatchOptions(use_audio=False))
    assert {s.winner for s in no_audio.steps} == {"text"}
    assert all(s.text_distance is None for s in no_text.steps)


def test_audio_winner_matches_query_window_when_it_exists(rng):
    """A query window copied from the database is found at distance 0 (audio only, no phase)."""
    tables = make_tables(rng)
    src = tables.candidates[::7][:10]
    windows = tables.audio_windows[np.repeat(src, CODES_PER_STEP)]
    query = Query(n_codes=len(windows), audio_windows=windows, text_vectors=None)
    result = search_codes(tables, query, options=MatchOptions(use_text=False, use_phase=False))
    assert all(s.audio_distance is not None for s in result.steps)
    # with the pose term the winner need not be distance 0, but the per-code minimum found for the
    # source code must be 0: check through the best-possible distance of each step
    assert min(s.audio_distance for s in result.steps) == 0


def test_phase_distance_prefers_a_continuous_junction():
    t = np.arange(16)[:, None] / 16.0
    smooth = np.concatenate([np.sin(2 * np.pi * t), np.cos(2 * np.pi * t)], axis=1)
    seed, head = smooth[:8], smooth[8:]
    jump = -head
    assert phase_distance(seed, head) < phase_distance(seed, jump)
    assert phase_distance(np.zeros((8, 2)), np.zeros((8, 2))) == 1.0  # defined, not NaN


def test_text_grid_dot_products_are_exact(rng):
    v = rng.normal(size=(50, 384))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    g = to_text_grid(v)
    assert g.dtype == np.int16
    blas = g.astype(np.float32) @ g[0].astype(np.float32)
    exact = g.astype(np.int64) @ g[0].astype(np.int64)  # integer arithmetic: the truth
    assert np.array_equal(blas.astype(np.int64), exact)
    # and the grid's cosine is the real one to ~1e-3
    np.testing.assert_allclose(1 - text_distance(blas), v @ v[0], atol=2e-3)


@pytest.mark.parametrize("vocab", [12, 300, 3000])
@pytest.mark.parametrize(("dense_share", "audio_group"), [(0.0, 8), (0.15, 1), (1.0, 3)])
@pytest.mark.parametrize(
    ("query_chunk", "text_rows", "text_block", "workers"),
    [(2, 7, 3, 1), (3, 1, 1, 3), (64, 1 << 15, 2048, 4)],
)
def test_bulk_blocks_do_not_change_the_result(
    rng, monkeypatch, query_chunk, text_rows, text_block, workers, dense_share, audio_group, vocab
):
    """Chunks of steps, blocks of contexts and their threads, and comparing only the windows that
    share a symbol (or all) are ways to compute the same numbers: codes, positions and distances
    stay the same."""
    tables = make_tables(rng, vocab=vocab)
    query = make_query(rng, tables, 41, vocab=vocab)
    ref = search_codes(tables, query, options=REFERENCE)
    monkeypatch.setattr(search.steps, "QUERY_CHUNK", query_chunk)
    monkeypatch.setattr(search.text_blocks, "TEXT_ROWS", text_rows)
    monkeypatch.setattr(search.text_minima, "TEXT_BLOCK", text_block)
    monkeypatch.setattr(search.text_minima, "TEXT_WORKERS", workers)
    monkeypatch.setattr(search.text_minima, "_available_cores", lambda: 4)
    monkeypatch.setattr(search.audio_minima, "DENSE_SHARE", dense_share)
    monkeypatch.setattr(search.audio_minima, "AUDIO_GROUP", audio_group)
    fast = search_codes(tables, query)
    assert np.array_equal(fast.codes, ref.codes)
    assert [s.position for s in fast.steps] == [s.position for s in ref.steps]
    assert [s.audio_distance for s in fast.steps] == [s.audio_distance for s in ref.steps]
    assert [s.text_distance for s in fast.steps] == [s.text_distance for s in ref.steps]


@pytest.mark.parametrize("workers", [1, 2, 3])
def test_text_minima_are_the_exact_integer_maxima_on_any_thread_count(rng, monkeypatch, workers):
    """The per-code text minima are the distances of the largest integer dot products, bit for
    bit, whatever the blocks, threads (each with one BLAS thread) and BLAS threads around them:
    checked against products in int64 arithmetic, with 384-d contexts so that the BLAS
    blocks and sums for real."""
    contexts = rng.normal(size=(900, 384))
    contexts /= np.linalg.norm(contexts, axis=1, keepdims=True)
    base = make_tables(rng, takes=10, codes_per_take=120)
    tables = SearchTables(
        **{
            **{k: getattr(base, k) for k in ("codes", "candidates", "code_distance", "usage")},
            "phase": base.phase,
            "audio_windows": base.audio_windows,
            "text_vectors": to_text_grid(contexts),
            "text_index": rng.integers(0, 900, size=len(base.codes)),
            "keys": base.keys,
        }
    )
    queries = tables.text_vectors[rng.integers(0, 900, size=30)]
    queries[7] = queries[3]  # a repeated query is computed once, and given to both steps
    exact = queries.astype(np.int64) @ tables.text_vectors.astype(np.int64).T
    per_candidate = exact[:, tables.sorted_rows]
    truth = np.maximum.reduceat(per_candidate, tables.seg_start, axis=1)
    monkeypatch.setattr(search.text_blocks, "TEXT_ROWS", 128)  # 8 blocks
    monkeypatch.setattr(search.text_minima, "TEXT_BLOCK", 50)
    monkeypatch.setattr(search.text_minima, "TEXT_WORKERS", workers)
    monkeypatch.setattr(search.text_minima, "_available_cores", lambda: 4)
    found = search.text_minima_bulk(tables, queries)
    assert np.array_equal(found.minimum, text_distance(truth))
    for row, i in [(0, 0), (7, 5), (29, len(tables.present) - 1)]:
        lo = tables.seg_start[i]
        hi = tables.seg_start[i + 1] if i + 1 < len(tables.present) else len(tables.order)
        at = lo + np.flatnonzero(per_candidate[row, lo:hi] == truth[row, i])
        assert np.array_equal(found.tied(row, i), at)  # every one, in database order


def test_one_speakers_search_multiplies_only_its_contexts(rng):
    """A search of some takes' candidates (qpg match --speaker) multiplies only the contexts
    they use, so its cost follows their number, and chooses as the reference engine does."""
    tables = make_tables(rng, takes=8, codes_per_take=60)
    tables.text_index = np.arange(len(tables.codes)) // 3  # 160 contexts, 20 per take
    contexts = rng.normal(size=(160, 16))
    tables.text_vectors = to_text_grid(contexts / np.linalg.norm(contexts, axis=1, keepdims=True))
    take = tables.candidates // 60
    kept = {k: getattr(tables, k) for k in ("codes", "code_distance", "usage", "phase")}
    kept |= {k: getattr(tables, k) for k in ("audio_windows", "text_vectors", "text_index", "keys")}
    one = SearchTables(candidates=tables.candidates[take % 4 == 1], **kept)  # 2 of the 8 takes
    assert len(one.text_blocks.vectors) == len(np.unique(one.text_index[one.candidates]))
    assert len(one.text_blocks.vectors) < 0.3 * len(tables.text_vectors)
    query = make_query(rng, one, 37)
    fast = search_codes(one, query)
    ref = search_codes(one, query, options=REFERENCE)
    assert [s.position for s in fast.steps] == [s.position for s in ref.steps]
    assert [s.text_distance for s in fast.steps] == [s.text_distance for s in ref.steps]
    assert {p // 60 for p in (s.position for s in fast.steps)} <= {1, 5}


@pytest.mark.parametrize("n_keys", [7, 2**62])
def test_stable_order_is_a_stable_argsort(rng, n_keys):
    """The one-sort grouping (n_keys · N fits an int64) and the argsort it falls back to."""
    keys = rng.integers(0, 7, size=1000)
    order, ranked = search.stable_order(keys, n_keys)
    assert np.array_equal(order, np.argsort(keys, kind="stable"))
    assert np.array_equal(ranked, np.sort(keys))


@pytest.mark.parametrize("vocab", [15, 60, 400])
def test_symbol_index_leaves_only_multiple_matches_to_compare(rng, vocab):
    """What the index says without computing a distance must be the Levenshtein truth."""
    windows = rng.integers(0, vocab, size=(300, 11))
    index = SymbolIndex.build(windows)
    strings = windows_to_strings(windows)
    for query in rng.integers(0, vocab + 20, size=(25, 11)):
        (q,) = windows_to_strings(query[None])
        truth = cdist([q], strings, scorer=Levenshtein.distance)[0]
        sharing = np.flatnonzero(np.isin(windows, query).any(axis=1))
        assert index.sharing(query).tolist() == sharing.tolist()
        compare, near = index.matches(query)
        assert np.all(np.diff(compare) > 0) and np.all(np.diff(near) > 0)
        assert not np.intersect1d(compare, near).size
        assert (truth[near] == 10).all()  # one equal pair, same position: W - 1
        rest = np.setdiff1d(np.arange(300), np.concatenate([compare, near]))
        assert (truth[rest] == 11).all()  # no pair, or one pair at another position: W


def test_a_stored_symbol_index_gives_the_same_search(rng):
    built = make_tables(rng, vocab=300)  # a large alphabet: the index is the fast path
    assert built.distinct_windows is None
    query = make_query(rng, built, 40, vocab=300)
    windows = candidate_windows(built.codes, built.candidates, built.audio_windows)
    arrays = SymbolIndex.build(windows).to_arrays()
    stored = SymbolIndex.from_arrays({k: v.copy() for k, v in arrays.items()})
    names = ("codes", "candidates", "code_distance", "usage", "phase", "audio_windows")
    kept = {k: getattr(built, k) for k in (*names, "text_vectors", "text_index", "keys")}
    with_index = SearchTables(**kept)
    with_index.use_index(stored)
    assert with_index.symbol_index is stored
    a, b = search_codes(built, query), search_codes(with_index, query)
    assert np.array_equal(a.codes, b.codes)
    assert [s.audio_distance for s in a.steps] == [s.audio_distance for s in b.steps]
    # an index of other windows is refused: another shape, or the same shape, other symbols
    narrow = SearchTables(**{**kept, "audio_windows": kept["audio_windows"][:, :9]})
    with pytest.raises(ValueError, match="cells of width"):
        narrow.use_index(stored)
    other = SearchTables(**{**kept, "audio_windows": kept["audio_windows"][::-1].copy()})
    with pytest.raises(ValueError, match="does not describe"):
        other.use_index(stored)


@pytest.mark.parametrize(("vocab", "packs"), [(4, True), (12, True), (52, True), (53, False)])
def test_small_alphabets_compare_each_distinct_window_once(rng, vocab, packs):
    """Windows that pack into an int64 (52 ** 11 < 2 ** 63 < 53 ** 11) are deduplicated: each
    candidate maps to its own window, and the search gives the reference engine's distances
    without building the symbol index."""
    tables = make_tables(rng, vocab=vocab)
    distinct = tables.distinct_windows
    assert (distinct is not None) == packs
    if not packs:
        return
    strings, inverse = distinct
    expected = windows_to_strings(
        candidate_windows(tables.codes, tables.candidates, tables.audio_windows)
    )
    assert [strings[i] for i in inverse] == expected
    assert len(set(strings)) == len(strings) <= len(expected)
    query = make_query(rng, tables, 41, vocab=vocab)
    fast, ref = search_codes(tables, query), search_codes(tables, query, options=REFERENCE)
    assert np.array_equal(fast.codes, ref.codes)
    assert [s.audio_distance for s in fast.steps] == [s.audio_distance for s in ref.steps]
    assert tables._index is None  # the index was never needed


def test_malformed_symbol_index_arrays_are_refused(rng):
    arrays = SymbolIndex.build(rng.integers(0, 30, size=(50, 11))).to_arrays()
    for broken in (
        {**arrays, "offsets": arrays["offsets"][:-1]},
        {**arrays, "symbols": arrays["symbols"][::-1]},
        {**arrays, "cells": arrays["cells"][:-1]},
        {**arrays, "width": np.int64(0)},
    ):
        with pytest.raises(ValueError, match="malformed"):
            SymbolIndex.from_arrays(broken)


def test_window_strings_are_converted_on_demand_and_match_the_table(rng):
    tables = make_tables(rng)
    rows = np.array([5, 0, 17, 5])
    some = tables.strings(rows)
    expected = windows_to_strings(
        candidate_windows(tables.codes, tables.candidates, tables.audio_windows)
    )
    assert list(some) == [expected[i] for i in rows]
    assert sum(x is not None for x in tables._strings) == 3  # only those converted
    assert list(tables.strings()) == expected


def test_phase_may_be_any_sliceable_table(rng, tmp_path):
    """An h5py dataset serves as the phase table (qpg match never loads it whole)."""
    h5py = pytest.importorskip("h5py")
    tables = make_tables(rng)
    query = make_query(rng, tables, 20)
    in_memory = search_codes(tables, query)
    with h5py.File(tmp_path / "phase.h5", "w") as f:
        f["phase"] = tables.phase
    with h5py.File(tmp_path / "phase.h5", "r") as f:
        tables.phase = f["phase"]
        from_file = search_codes(tables, query)
    assert np.array_equal(in_memory.codes, from_file.codes)


def test_stable_rank_breaks_ties_by_position():
    assert stable_rank(np.array([2, 1, 2, 1])).tolist() == [2, 0, 3, 1]


def test_the_context_table_is_mapped_from_the_open_file(demo_db, tmp_path):
    """The 0.8-GB table of a full-BEAT database is not copied: it is mapped read-only from the
    file handle the database holds (a file renamed over it since does not change it), with
    the stored values, and searches the same as a copy in memory."""
    h5py = pytest.importorskip("h5py")
    from qpg_cli.database import open_database
    from qpg_cli.match import load_search_tables

    with h5py.File(demo_db, "r") as f:
        stored = f["text/vectors"][()]
    moved = tmp_path / "db.h5"
    moved.write_bytes(demo_db.read_bytes())
    with open_database(moved) as db:
        other = tmp_path / "other.h5"
        with h5py.File(other, "w") as f:
            f["x"] = np.zeros(len(stored) * stored.shape[1] + 4096, np.int16) + 7
        other.replace(moved)  # the path now names another file; the open one is unchanged
        mapped = db.text_vectors
        assert not mapped.flags.writeable and not mapped.flags.owndata
        assert mapped.dtype == np.int16 and np.array_equal(mapped, stored)
        tables = load_search_tables(db)
        rng = np.random.default_rng(3)
        query = Query(
            n_codes=40,
            audio_windows=db.audio_windows[rng.integers(0, len(db.codes), 40)],
            text_vectors=stored[rng.integers(0, len(stored), 40)],
        )
        from_map = search_codes(tables, query)
        tables.text_vectors = stored.copy()
        tables._text = None
        from_copy = search_codes(tables, query)
    assert [s.position for s in from_map.steps] == [s.position for s in from_copy.steps]
    assert [s.text_distance for s in from_map.steps] == [s.text_distance for s in from_copy.steps]


@pytest.mark.parametrize("join", [True, False])
def test_equally_good_positions_go_to_the_one_that_joins_best(rng, join):
    """Of a winner code's candidates at its minimum, the search takes the one whose first frame
    joins best onto the frame after the last step (rotations and angular velocities), the first
    among equals; without ``join`` (a decode mode that does not join ties), the first: checked
    at every step against a plain recomputation, and the rule must have had a choice to make
    (else the test proves nothing)."""
    from qpg_cli.inertialize import pose_difference

    tables = make_tables(rng, takes=20, k=16, vocab=4)  # ~70 windows a code, 4 symbols: ties
    query = make_query(rng, tables, 120, vocab=4)
    options = MatchOptions(seed=2, use_text=False, use_phase=False, decode=joined(join))
    result = search_codes(tables, query, options=options)
    cand = set(tables.candidates.tolist())
    keys = tables.keys.astype(np.float64)
    q, w = keys[..., :4] / np.linalg.norm(keys[..., :4], axis=-1, keepdims=True), keys[..., 4:]
    onto = result.seed_position + 1
    chose_other_than_first = 0
    for step in result.steps:
        window = query.audio_windows[step.query_code]
        same_code = [p for p in tables.candidates if tables.codes[p] == tables.codes[step.position]]
        d = np.array(
            [Levenshtein.distance(list(window), list(tables.audio_windows[p])) for p in same_code]
        )
        tied = np.array(same_code)[d == d.min()]
        assert step.position in tied and d.min() == step.audio_distance
        cost = pose_difference(q[onto][None], w[onto][None], q[tied], w[tied])
        assert step.position == (tied[int(np.argmin(cost))] if join else tied[0])
        chose_other_than_first += tied[int(np.argmin(cost))] != tied[0]
        onto = step.position + 4 if step.position + 1 in cand else step.position + 3
    assert chose_other_than_first >= 5
