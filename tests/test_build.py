"""``qpg build-db``: the database a user gets, its quality, and every refusal."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner
from rapidfuzz.distance import Levenshtein

from qpg_cli.build import PRESETS, build_database
from qpg_cli.build import api as build_api
from qpg_cli.build import stages as build_stages
from qpg_cli.build.windows import FeatureReader, PhaseWindows, VQWindows
from qpg_cli.cli import main
from qpg_cli.constants import DEFAULT_PRESET, PRESET_NAMES
from qpg_cli.database import GROUPS, SCHEMA_VERSION, open_database
from qpg_cli.demo_corpus import write_demo_corpus
from qpg_cli.errors import CorpusError, DatabaseError, OutputError
from qpg_cli.features import mirror_features
from qpg_cli.match import load_search_tables, load_tokenizer
from qpg_cli.models import pae, vqvae
from qpg_cli.search import SymbolIndex, candidate_windows
from qpg_cli.tokens.kmeans import KMeansAudioTokenizer
from qpg_cli.transcript import read_transcript


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 8-s takes (train, val, test): enough for quick builds of the refusal tests."""
    root = tmp_path_factory.mktemp("small") / "small"
    write_demo_corpus(root, speakers=1, takes=3, seconds=8.0, seed=3)
    return root


def test_database_has_every_table_and_only_training_takes_are_searchable(demo_db):
    with open_database(demo_db) as db:
        assert all(g in db.h5 for g in GROUPS)
        splits = [t.split for t in db.takes]
        assert splits.count("train") == 8 and splits.count("val") == 1 and splits.count("test") == 1
        searchable = {db.takes[i].split for i in np.unique(db.code_take)}
        assert searchable == {"train"}
        assert all(t.db_start == -1 for t in db.takes if t.split != "train")
        # test takes keep their codes, for evaluation
        test = next(i for i, t in enumerate(db.takes) if t.split == "test")
        assert len(db.take_codes(test)) == db.takes[test].n_codes > 0
        p = len(db.codes)
        assert db.phase.shape == (8 * p, 16)
        assert db.audio_windows.shape == (p, 11)
        assert db.text_index.shape == (p,)
        assert db.text_index.max() < len(db.text_vectors)
        config = db.config
        assert config["preset"] == "tiny" and config["seed"] == 0
        assert len(config["fingerprint"]) == 16


def test_vqvae_beats_the_mean_pose_and_uses_many_codes(demo_db):
    with open_database(demo_db) as db:
        attrs = db.h5["models/vqvae"].attrs
        assert attrs["error_split"] == "val"
        # the tiny preset's few epochs on 5 minutes of corpus: well below the mean pose's error,
        # not near the cpu preset's (the demo's wrists and shoulders carry small idle motion
        # that no code sequence predicts: 7.3° against the mean pose's 8.6° here)
        assert attrs["val_error_deg"] < 0.9 * attrs["baseline_error_deg"]
        assert int((db.usage > 0).sum()) > 10


def test_reopening_gives_identical_tables(demo_db):
    with open_database(demo_db) as a, open_database(demo_db) as b:
        for name in ("codes", "candidates", "code_distance", "phase", "audio_windows"):
            assert np.array_equal(getattr(a, name), getattr(b, name))
        assert a.template.skeleton == b.template.skeleton


@pytest.fixture(scope="module")
def kmeans_db(small_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A quick build of :func:`small_corpus` with the k-means audio tokens (2 × 320 entries)."""
    out = tmp_path_factory.mktemp("kmeans") / "kmeans.h5"
    build_database(
        small_corpus, out=out, preset="tiny", epochs=1, audio_tokens="kmeans", progress=False
    )
    return out


def test_small_alphabet_databases_store_no_symbol_index(demo_db):
    """The stroke tokens' windows are compared once per distinct window: nothing to index."""
    with open_database(demo_db) as db:
        assert db.audio_index is None and int(np.max(db.audio_windows)) <= 9
        tables = load_search_tables(db)
        strings, inverse = tables.distinct_windows
        # windows of 4 symbols repeat (measured: 68 % distinct here, 46 % in db/demo.h5)
        assert len(strings) < 0.8 * len(inverse)


def test_database_stores_the_symbol_index_of_its_search(kmeans_db, tmp_path):
    with open_database(kmeans_db) as db:
        stored = SymbolIndex.from_arrays(db.audio_index)
        built = load_search_tables(db).symbol_index
        windows = candidate_windows(db.codes, db.candidates, db.audio_windows)
    fresh = SymbolIndex.build(windows)
    for name in ("symbols", "offsets", "cells"):
        assert np.array_equal(getattr(stored, name), getattr(fresh, name))
        assert np.array_equal(getattr(built, name), getattr(fresh, name))
    # a database without it (written before it was stored) is indexed when loaded
    older = tmp_path / "older.h5"
    shutil.copy(kmeans_db, older)
    with h5py.File(older, "a") as f:
        del f["audio/index"]
    with open_database(older) as db:
        assert db.audio_index is None
        rebuilt = load_search_tables(db).symbol_index
        assert np.array_equal(rebuilt.cells, fresh.cells)
    broken = tmp_path / "broken.h5"
    shutil.copy(kmeans_db, broken)
    with h5py.File(broken, "a") as f:
        del f["audio/index/offsets"]
        f["audio/index/offsets"] = np.arange(3)
    # refused when the file is opened, before any search (the schema's shape rule A+1)
    with pytest.raises(DatabaseError, match=r"/audio/index/offsets has shape \(3,\)"):
        open_database(broken)


def test_kmeans_tokens_hear_the_same_word_as_closer_than_different_words(demo_corpus):
    """The k-means tokenizer (``--audio-tokens kmeans``) learnt from the corpus audio is
    phone-like: two utterances of one word are closer than two different words."""
    from qpg_cli.audio import load_audio

    takes = sorted(demo_corpus.glob("*/*.wav"))[:3]
    wavs = [load_audio(p) for p in takes]
    tokenizer = KMeansAudioTokenizer.fit(wavs, max_frames=40_000)
    occurrences: dict[str, list[list[int]]] = {}
    for wav_path, wav in zip(takes, wavs, strict=True):
        tokens = tokenizer.tokenize(wav)
        symbols = (tokens[:, 0].astype(int) * 320 + tokens[:, 1]).tolist()
        for w in read_transcript(wav_path.with_suffix(".TextGrid")).words:
            seq = symbols[int(w.start * 100) : int(w.end * 100)]
            if len(seq) >= 8:
                occurrences.setdefault(w.text, []).append(seq)
    words = [w for w, occ in occurrences.items() if len(occ) >= 2][:12]
    assert len(words) >= 4
    same = [Levenshtein.normalized_distance(*occurrences[w][:2]) for w in words]
    different = [
        Levenshtein.normalized_distance(occurrences[a][0], occurrences[b][0])
        for i, a in enumerate(words)
        for b in words[i + 1 :]
    ]
    assert np.mean(same) < np.mean(different) - 0.05


def test_default_audio_tokens_single_out_the_accents_gestures_follow(demo_db, tmp_path):
    """The default tokenizer, taught by the training takes' hand strokes, gives its top level
    to the stressed syllables of accented words (where the demo corpus's beats fall) far more
    often than to the other words' stressed syllables, on takes it never saw; and pauses get
    the pause symbol. (Tiny preset, measured: 96 % against 48 %, pauses 100 %.)"""
    from qpg_cli.audio import load_audio
    from qpg_cli.demo_corpus import plan_take

    with open_database(demo_db) as db:
        tokenizer = load_tokenizer(db)
        assert db.config["hyper_parameters"]["audio_tokens"] == "stroke"
    assert tokenizer.name == "stroke-prosody-v1" and tokenizer.entries == 3
    stems = write_demo_corpus(tmp_path, speakers=1, takes=2, seconds=30.0, seed=7)
    accented, other, pause = [], [], []
    for stem in stems:
        tokens = tokenizer.tokenize(load_audio(Path(stem).with_suffix(".wav")))
        plan = plan_take(1, int(Path(stem).name.split("_")[3]), seconds=30.0, seed=7)
        top = tokens[:, 1] == tokenizer.entries - 1
        in_word = np.zeros(len(tokens), dtype=bool)
        for w in plan.words:
            in_word[int(w.start * 100) : int(w.end * 100)] = True
            syllable = top[int(w.stress_onset * 100) : int(w.stress_end * 100)]
            (accented if w.accented else other).append(syllable.any())
        pause.append(tokens[~in_word, 0] == 0)
    hit, false_alarm = np.mean(accented), np.mean(other)
    assert hit > 0.8 and hit > 1.5 * false_alarm, (hit, false_alarm)
    assert np.concatenate(pause).mean() > 0.9


def test_info_describes_the_database(demo_db):
    result = CliRunner().invoke(main, ["info", str(demo_db)])
    assert result.exit_code == 0, result.output
    out = result.output
    needles = ("train", "test", "codebook", "perplexity", "reconstruction error", "°", "PAE loss")
    for needle in (*needles, "stroke-prosody-v1", "contexts", "each distinct window compared"):
        assert needle in out
    assert f"schema    {SCHEMA_VERSION}" in out


def test_the_presets_are_the_choices_the_cli_offers():
    assert tuple(PRESETS) == PRESET_NAMES and DEFAULT_PRESET in PRESETS


def test_training_budget_cuts_epochs_of_a_large_corpus_and_epochs_asked_for_are_kept(
    tmp_path, small_corpus, monkeypatch
):
    """A corpus whose epochs would pass the preset's budget of windows trains fewer of them
    (at least one); ``--epochs`` trains what it asks for."""
    from dataclasses import replace

    from qpg_cli.build.presets import budget_epochs

    assert budget_epochs(8, 2272, 72_000) == 8  # the demo database: the preset's epochs
    assert budget_epochs(8, 27_000, 72_000) == 2  # a 4-hour speaker
    assert budget_epochs(8, 500_000, 72_000) == 1  # all of BEAT: still one whole epoch
    assert budget_epochs(8, 500_000, None) == 8
    tight = replace(PRESETS["tiny"], vq_max_windows=1, pae_max_windows=1)
    monkeypatch.setitem(PRESETS, "tiny", tight)

    def epochs_trained(path: Path) -> tuple[int, int, dict]:
        with h5py.File(path, "r") as h5:
            vq = json.loads(h5["models/vqvae"].attrs["history"])
            phase = json.loads(h5["models/pae"].attrs["history"])
            config = json.loads(h5.attrs["config"])
        return len(vq), len(phase), config["hyper_parameters"]

    build_database(small_corpus, out=tmp_path / "cut.h5", preset="tiny", progress=False)
    vq, phase, stored = epochs_trained(tmp_path / "cut.h5")
    assert (vq, phase) == (1, 1) and stored["vq_max_windows"] == 1
    build_database(small_corpus, out=tmp_path / "asked.h5", preset="tiny", epochs=4, progress=False)
    vq, phase, stored = epochs_trained(tmp_path / "asked.h5")
    assert (vq, phase) == (4, 2) and stored["vq_max_windows"] is None


def test_no_usable_takes_names_the_folder_and_filters(tmp_path, small_corpus):
    with pytest.raises(CorpusError) as info:
        build_database(small_corpus, out=tmp_path / "x.h5", speakers=[99], preset="tiny")
    message = str(info.value)
    assert str(small_corpus) in message and "99" in message
    result = CliRunner().invoke(
        main, ["build-db", str(small_corpus), "-o", str(tmp_path / "x.h5"), "--speakers", "99"]
    )
    assert result.exit_code == 2
    assert result.output.startswith("error: ") and result.output.count("\n") == 1
    assert not (tmp_path / "x.h5").exists()


def test_unwritable_output_is_refused_before_any_work(tmp_path, small_corpus, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(build_api, "discover_takes", lambda *a, **k: pytest.fail("worked"))
    with pytest.raises(OutputError):
        build_database(small_corpus, out=blocker / "db.h5", preset="tiny")


def test_takes_without_transcript_build_with_empty_text_and_a_warning(tmp_path, small_corpus):
    corpus = tmp_path / "corpus"
    shutil.copytree(small_corpus, corpus)
    for grid in corpus.glob("*/*.TextGrid"):
        grid.unlink()
    warnings: list[str] = []
    out = tmp_path / "db.h5"
    report = build_database(
        corpus, out=out, preset="tiny", epochs=1, progress=False, warn=warnings.append
    )
    assert any("without a timed transcript" in w for w in warnings)
    # the stroke tokenizer then learns speech from the audio level, and says so
    assert any("no word times" in w and "audio level" in w for w in warnings)
    assert report.path == out
    with open_database(out) as db:
        assert not db.code_has_text.any()
        assert len(db.text_vectors) == 1  # the empty context, embedded once


def test_kmeans_audio_tokens_build_a_database_the_matcher_reads(tmp_path, small_corpus, kmeans_db):
    with open_database(kmeans_db) as db:
        tokenizer = load_tokenizer(db)
        assert isinstance(tokenizer, KMeansAudioTokenizer) and tokenizer.entries == 320
        assert db.config["hyper_parameters"]["audio_tokens"] == "kmeans"
        assert int(np.max(db.audio_windows)) <= 320 * 320  # real symbols and padding
    result = CliRunner().invoke(
        main, ["build-db", str(small_corpus), "-o", str(tmp_path / "x.h5"), "--audio-tokens", "x"]
    )
    assert result.exit_code == 2 and "--audio-tokens" in result.output
    assert not (tmp_path / "x.h5").exists()


def test_same_corpus_and_seed_give_a_byte_identical_database(tmp_path, small_corpus):
    paths = [tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "seed1.h5"]
    # --device auto trains on the CPU where torch sees no CUDA device, to the same bytes
    auto = "cpu" if torch.cuda.is_available() else "auto"
    for path, seed, device in zip(paths, (0, 0, 1), ("cpu", auto, "cpu"), strict=True):
        build_database(
            small_corpus,
            out=path,
            preset="tiny",
            epochs=1,
            seed=seed,
            device=device,
            progress=False,
        )
    a, b, other = (p.read_bytes() for p in paths)
    assert a == b
    assert a != other


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_device_cuda_without_a_gpu_is_one_line(tmp_path, small_corpus):
    out = tmp_path / "x.h5"
    result = CliRunner().invoke(
        main, ["build-db", str(small_corpus), "-o", str(out), "--device", "cuda"]
    )
    assert result.exit_code == 2
    assert result.output == "error: --device cuda was asked for but no CUDA device is available\n"
    assert not out.exists()


def test_interrupted_build_keeps_the_old_database_and_resumes(tmp_path, small_corpus, monkeypatch):
    out = tmp_path / "db.h5"
    out.write_bytes(b"old database")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(build_stages.pae, "train_pae", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_database(small_corpus, out=out, preset="tiny", epochs=1, progress=False)
    assert out.read_bytes() == b"old database"
    partial = out.with_name(out.name + ".partial")
    assert partial.exists()
    monkeypatch.undo()
    calls = []
    original = build_stages.vqvae.train_vqvae
    monkeypatch.setattr(
        build_stages.vqvae,
        "train_vqvae",
        lambda *a, **k: calls.append(1) or original(*a, **k),
    )
    build_database(small_corpus, out=out, preset="tiny", epochs=1, progress=False, resume=True)
    assert calls == []  # the finished VQ-VAE stage was reused
    assert not partial.exists()
    with open_database(out) as db:
        assert len(db.codes) > 0


def test_truncated_foreign_and_other_schema_databases_are_refused(tmp_path, demo_db):
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(demo_db.read_bytes()[:4096])
    with pytest.raises(DatabaseError, match="truncated"):
        open_database(truncated)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(DatabaseError, match="not a qpg database"):
        open_database(foreign)
    text = tmp_path / "text.h5"
    text.write_text("hello")
    with pytest.raises(DatabaseError, match="not an HDF5 file"):
        open_database(text)
    other = tmp_path / "other.h5"
    shutil.copy(demo_db, other)
    with h5py.File(other, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(DatabaseError) as info:
        open_database(other)
    assert str(SCHEMA_VERSION + 1) in str(info.value) and str(SCHEMA_VERSION) in str(info.value)


def test_config_records_every_setting(demo_db):
    with h5py.File(demo_db) as f:
        config = json.loads(f.attrs["config"])
    for key in ("preset", "hyper_parameters", "seed", "split", "fingerprint", "text_model"):
        assert key in config
    assert config["hyper_parameters"]["codebook_size"] > 0


@pytest.fixture
def feature_file(tmp_path, rng) -> tuple[h5py.File, list[np.ndarray]]:
    """Three takes of random (T, 135) float32 features in an HDF5 file, as the features stage
    writes them (one contiguous dataset per take), opened read-only."""
    takes = [rng.normal(size=(n, 135)).astype(np.float32) for n in (300, 241, 77)]
    with h5py.File(tmp_path / "features.h5", "w") as f:
        for index, features in enumerate(takes):
            f[f"work/features/{index}"] = features
    h5 = h5py.File(tmp_path / "features.h5", "r")
    yield h5, takes
    h5.close()


def test_windows_cut_per_batch_hold_the_whole_take_values(feature_file, rng):
    """The VQ-VAE and PAE train on windows read batch by batch from the scratch file: they must
    be bit for bit the windows of the whole normalised (and mirrored) takes."""
    h5, takes = feature_file
    reader = FeatureReader([h5[f"work/features/{i}"] for i in range(3)])
    mean = rng.normal(size=135).astype(np.float32)
    std = (0.5 + rng.random(135)).astype(np.float32)
    norm = [((t - mean) / std).astype(np.float32) for t in takes]
    mirrored = [((mirror_features(t) - mean) / std).astype(np.float32) for t in takes]
    windows = VQWindows(reader, [0, 1, 2], mean=mean, std=std, length=80, stride=48, mirror=True)
    with pytest.warns(UserWarning, match="2 of 6 sequences are shorter than 80"):
        whole = vqvae.make_windows(norm + mirrored, length=80, stride=48)
    assert windows.shape == whole.shape and len(windows) == len(whole)
    rows = rng.permutation(len(whole))[:40]
    assert np.array_equal(windows[rows], whole[rows])
    assert np.array_equal(windows[3:9], whole[3:9])
    phase = PhaseWindows(reader, [0, 2], mean=mean, std=std, window=61, stride=8)
    expected = np.concatenate(
        [
            pae.velocity_windows(norm[i], window=61, centers=np.arange(0, len(norm[i]), 8))
            for i in (0, 2)
        ]
    )
    assert len(phase) == len(expected) and phase.channels == 135
    rows = rng.permutation(len(expected))[:50]
    assert np.array_equal(phase.batch(rows).numpy(), expected[rows])
    reader.close()


@pytest.mark.parametrize("kind", ["vq", "phase"])
def test_batches_prepared_ahead_are_the_batches_asked_for(feature_file, rng, kind):
    """On a GPU the batches of an epoch's plan are cut in a background thread: the trainer gets
    the same values in plan order, and a batch outside the plan is still cut on demand."""
    h5, _ = feature_file
    reader = FeatureReader([h5[f"work/features/{i}"] for i in range(3)])
    stats = {"mean": np.zeros(135, np.float32), "std": np.ones(135, np.float32)}

    def make(ahead: bool) -> VQWindows | PhaseWindows:
        if kind == "vq":
            return VQWindows(reader, [0, 1], **stats, length=32, stride=8, ahead=ahead)
        return PhaseWindows(reader, [0, 2], **stats, window=21, stride=4, ahead=ahead)

    def get(windows: VQWindows | PhaseWindows, rows: np.ndarray) -> np.ndarray:
        return windows[rows] if kind == "vq" else windows.batch(rows).numpy()

    plain, ahead = make(False), make(True)
    order = rng.permutation(len(plain))
    plan = [order[i : i + 7] for i in range(0, len(order) - 6, 7)]
    ahead.plan(plan)
    for rows in plan[:3]:
        assert np.array_equal(get(ahead, rows), get(plain, rows))
    odd = order[:5]
    assert np.array_equal(get(ahead, odd), get(plain, odd))  # not the plan's next: cut now
    for rows in plan[3:]:
        assert np.array_equal(get(ahead, rows), get(plain, rows))
    ahead.plan(plan[:2])  # the next epoch: the previous thread is stopped first
    ahead.close()
    reader.close()
