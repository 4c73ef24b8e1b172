"""``qpg build-db --models-from DB``: one speaker's database on the models of all speakers.

The models (VQ-VAE, PAE, normalisation, audio tokenizer) are the source's, byte for byte; only
the chosen takes are encoded and indexed, to the very codes, phases and audio windows the
source has for them. A source that does not fit the corpus is refused in one line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from qpg_cli.build import build_database
from qpg_cli.build.source import MODEL_OBJECTS
from qpg_cli.bvh import read_bvh
from qpg_cli.cli import main
from qpg_cli.database import open_database
from qpg_cli.demo_corpus import write_demo_corpus


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two speakers (1 and 2), each one 8-s take per split."""
    root = tmp_path_factory.mktemp("models-from") / "corpus"
    write_demo_corpus(root, speakers=2, takes=3, seconds=8.0, seed=3)
    return root


@pytest.fixture(scope="module")
def all_db(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The models trained on both speakers."""
    out = tmp_path_factory.mktemp("models-from-all") / "all.h5"
    build_database(corpus, out=out, preset="tiny", epochs=1, progress=False)
    return out


@pytest.fixture(scope="module")
def one_db(corpus: Path, all_db: Path) -> Path:
    """Speaker 2 alone, on ``all_db``'s models (built with the command)."""
    out = all_db.with_name("speaker-2.h5")
    result = _invoke("build-db", corpus, "--models-from", all_db, "--speakers", "2", "-o", out)
    assert result.exit_code == 0, result.output
    return out


def _invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


def _error(result) -> str:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert lines[-1].startswith("error: "), result.output
    return lines[-1]


#: The VQ-VAE's attributes that describe the database's own takes (its reconstruction error).
_QUALITY = {"val_error_deg", "baseline_error_deg", "val_error_norm", "error_split"}


def _values(h5: h5py.File, name: str) -> list:
    """Every attribute (but :data:`_QUALITY`) and dataset value under ``name``, in name order."""
    obj = h5[name]
    out = [(name, k, str(obj.attrs[k])) for k in sorted(obj.attrs) if k not in _QUALITY]
    if isinstance(obj, h5py.Dataset):
        return [*out, (name, "", obj[()].tobytes())]
    for key in sorted(obj):
        out += _values(h5, f"{name}/{key}")
    return out


def test_the_models_are_the_sources_and_the_takes_only_the_chosen_speakers(all_db, one_db):
    with h5py.File(all_db) as a, h5py.File(one_db) as b:
        for name in MODEL_OBJECTS:
            assert _values(a, name) == _values(b, name), name
    with open_database(all_db) as big, open_database(one_db) as small:
        assert {t.speaker for t in small.takes} == {2}
        assert small.speakers == [2]
        assert len(small.takes) == sum(t.speaker == 2 for t in big.takes)
        stems = {t.stem: i for i, t in enumerate(big.takes)}
        for i, take in enumerate(small.takes):
            j = stems[take.stem]
            assert take.split == big.takes[j].split
            # the same model on the same features: the same codes, take by take
            assert np.array_equal(small.take_codes(i), big.take_codes(j))
            if take.split != "train":
                continue
            rows = slice(take.db_start, take.db_start + take.n_codes)
            big_rows = slice(big.takes[j].db_start, big.takes[j].db_start + take.n_codes)
            assert np.array_equal(small.audio_windows[rows], big.audio_windows[big_rows])
            frames = slice(8 * rows.start, 8 * rows.stop)
            big_frames = slice(8 * big_rows.start, 8 * big_rows.stop)
            assert np.array_equal(small.phase[frames], big.phase[big_frames])
            # the same contexts, embedded in other batches (the distinct contexts of another
            # set of takes): equal up to the last step of the int16 grid
            ours = small.text_vectors[small.text_index[rows]].astype(np.int32)
            theirs = big.text_vectors[big.text_index[big_rows]].astype(np.int32)
            assert np.abs(ours - theirs).max() <= 1 and np.mean(ours != theirs) < 1e-3


def test_info_says_where_the_models_came_from(all_db, one_db):
    with open_database(all_db) as db:
        fingerprint = db.fingerprint
    with open_database(one_db) as db:
        source = db.config["models_from"]
        assert db.config["preset"] == "tiny" and db.config["speakers"] == [2]
    assert source["path"] == str(all_db.resolve()) and source["fingerprint"] == fingerprint
    assert len(source["models"]) == 16
    line = next(x for x in _invoke("info", one_db).output.splitlines() if x.startswith("models"))
    assert line == (
        f"models    from {all_db.resolve()} (corpus fingerprint {fingerprint}, "
        f"models {source['models']})"
    )
    own = _invoke("info", all_db).output.splitlines()
    assert "models    trained on this corpus" in own


def test_both_ways_search_only_the_speakers_takes_on_their_skeleton(
    all_db, one_db, corpus, tmp_path
):
    """The database of all speakers with --speaker 2, and speaker 2's own: every step comes from
    one of speaker 2's training takes and the output has speaker 2's skeleton. (The two
    searches need not choose the same steps: the code use that breaks ties of the combined rank
    is each database's own, and the text vectors may differ in the last grid step.)"""
    speech = corpus / "2" / "2_bruno_0_1_1.wav"  # held out (test split)
    words = speech.with_suffix(".TextGrid")
    with open_database(one_db) as db:
        own = {t.stem for t in db.takes if t.split == "train"}
        skeleton = db.speaker_template(2).skeleton
    assert own and all(stem.startswith("2_") for stem in own)
    for name, db in (("big", all_db), ("small", one_db)):
        bvh, trace = tmp_path / f"{name}.bvh", tmp_path / f"{name}.json"
        result = _invoke(
            "match", speech, words, "--db", db, "--speaker", 2, "-o", bvh, "--trace", trace
        )
        assert result.exit_code == 0, result.output
        steps = json.loads(trace.read_text())["steps"]
        assert steps and {step["take"] for step in steps} <= own, name
        assert read_bvh(bvh).skeleton == skeleton


def test_a_build_on_the_same_models_is_deterministic(corpus, all_db, one_db, tmp_path):
    again = tmp_path / "again.h5"
    build_database(corpus, out=again, speakers=[2], models_from=all_db, progress=False)
    # the same command (the config names the same source) gives the same bytes
    with open_database(again) as db, open_database(one_db) as first:
        assert db.config == first.config
    assert again.read_bytes() == one_db.read_bytes()


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--preset", "cpu"], "--preset cannot be given with --models-from"),
        (["--epochs", "3"], "--epochs cannot be given with --models-from"),
        (["--qpgesture-compat-euler"], "built without --qpgesture-compat-euler"),
    ],
    ids=["preset", "epochs", "compat-euler"],
)
def test_settings_that_contradict_the_source_are_refused(corpus, all_db, tmp_path, extra, expected):
    out = tmp_path / "x.h5"
    result = _invoke("build-db", corpus, "--models-from", all_db, "-o", out, *extra)
    assert expected in _error(result)
    assert not out.exists() and not out.with_name("x.h5.partial").exists()


def test_a_source_that_is_no_database_or_the_output_is_refused(corpus, all_db, tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("not a database\n")
    error = _error(_invoke("build-db", corpus, "--models-from", text, "-o", tmp_path / "x.h5"))
    assert error.startswith(f"error: {text.resolve()}: ") and "HDF5" in error
    copy = tmp_path / "all.h5"
    shutil.copy(all_db, copy)
    before = copy.read_bytes()
    error = _error(_invoke("build-db", corpus, "--models-from", copy, "-o", copy))
    assert "--models-from" in error
    assert copy.read_bytes() == before


def test_a_source_of_another_skeleton_or_layout_is_refused(corpus, all_db, tmp_path):
    renamed = tmp_path / "renamed"
    shutil.copytree(corpus, renamed)
    for bvh in renamed.glob("*/*.bvh"):
        bvh.write_text(bvh.read_text().replace("RightHandPinky3", "RightHandPinkyTip", 1))
    error = _error(_invoke("build-db", renamed, "--models-from", all_db, "-o", tmp_path / "x.h5"))
    assert error.startswith(f"error: {all_db.resolve()}: cannot lend its models to this build")
    assert "other joints or channels" in error
    layout = tmp_path / "layout.h5"
    shutil.copy(all_db, layout)
    with h5py.File(layout, "a") as f:
        config = json.loads(f.attrs["config"])
        config["feature_fps"] = 30
        f.attrs["config"] = json.dumps(config)
    error = _error(_invoke("build-db", corpus, "--models-from", layout, "-o", tmp_path / "y.h5"))
    assert "its feature_fps is 30, this build's 60" in error
