"""``qpg match --speaker``: one speaker's takes searched, the output on that speaker's skeleton."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import httpx
import numpy as np
import pytest
from click.testing import CliRunner

from qpg_cli.build import build_database
from qpg_cli.bvh import read_bvh, write_bvh
from qpg_cli.cli import main
from qpg_cli.database import SCHEMA_VERSION, database_summary, open_database
from qpg_cli.decode import decode_motion
from qpg_cli.demo_corpus import demo_skeleton, write_demo_corpus
from qpg_cli.errors import DatabaseError, InputError
from qpg_cli.match import (
    Matcher,
    load_search_tables,
    match_many,
    match_speech,
    speech_query,
)
from qpg_cli.options import DecodeMode, MatchOptions
from qpg_cli.search import search_codes
from serve_helpers import ServerProcess

SPEAKERS = (1, 2)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two speakers (1 and 2, of different body sizes), each one 8-s take per split."""
    root = tmp_path_factory.mktemp("speakers") / "corpus"
    write_demo_corpus(root, speakers=2, takes=3, seconds=8.0, seed=3)
    return root


@pytest.fixture(scope="module")
def two_db(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("speakers-db") / "two.h5"
    build_database(corpus, out=out, preset="tiny", epochs=1, progress=False)
    return out


@pytest.fixture(scope="module")
def two_kmeans_db(corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same with the k-means tokens, whose stored symbol index covers every speaker."""
    out = tmp_path_factory.mktemp("speakers-kmeans") / "two.h5"
    build_database(corpus, out=out, preset="tiny", epochs=1, audio_tokens="kmeans", progress=False)
    return out


@pytest.fixture(scope="module")
def speech(corpus: Path) -> Path:
    """A held-out take of speaker 2 (test split)."""
    return corpus / "2" / "2_bruno_0_1_1.wav"


def invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


def _train_take(corpus: Path, speaker: int) -> Path:
    return next((corpus / str(speaker)).glob(f"{speaker}_*_0_9_9.bvh"))


def test_the_database_stores_each_speakers_bone_offsets(two_db, corpus):
    with open_database(two_db) as db:
        assert db.speakers == list(SPEAKERS)
        for speaker in SPEAKERS:
            stored = db.speaker_template(speaker).skeleton
            take = read_bvh(_train_take(corpus, speaker)).skeleton
            assert np.array_equal(stored.bone_offsets(), take.bone_offsets())
            assert stored.same_topology(db.template.skeleton)
        assert db.speaker_template(None) is db.template


@pytest.mark.parametrize("speaker", SPEAKERS)
def test_every_step_comes_from_that_speakers_takes_in_both_engines(
    two_db, speech, tmp_path, speaker
):
    codes = {}
    for engine in ("fast", "reference"):
        out, trace = tmp_path / f"{engine}.bvh", tmp_path / f"{engine}.json"
        result = invoke(
            "match", speech, speech.with_suffix(".TextGrid"), "--db", two_db, "-o", out,
            "--trace", trace, "--speaker", speaker, "--engine", engine,
        )  # fmt: skip
        assert result.exit_code == 0, result.output
        record = json.loads(trace.read_text())
        assert record["speaker"] == speaker
        assert record["steps"]
        for step in record["steps"]:
            assert step["speaker"] == speaker
            assert step["take"].startswith(f"{speaker}_")
        codes[engine] = [c for step in record["steps"] for c in step["codes"]]
    assert codes["fast"] == codes["reference"]


def test_the_restricted_search_honours_the_speaker_with_an_index_too(two_kmeans_db, speech):
    """k-means windows: the stored index covers every speaker, one speaker's is built."""
    from qpg_cli.audio import load_audio

    with open_database(two_kmeans_db) as db:
        assert db.audio_index is not None
        query = speech_query(db, load_audio(speech), None)
        for speaker in SPEAKERS:
            tables = load_search_tables(db, speaker)
            own = {i for i, t in enumerate(db.takes) if t.speaker == speaker}
            assert set(db.code_take[tables.candidates].tolist()) <= own
            results = [
                search_codes(tables, query, options=MatchOptions(engine=engine))
                for engine in ("fast", "reference")
            ]
            assert np.array_equal(results[0].codes, results[1].codes)
            for step in results[0].steps:
                assert int(db.code_take[step.position]) in own


def test_the_bvh_has_the_chosen_speakers_offsets(two_db, speech, corpus, tmp_path):
    offsets = {}
    for speaker in SPEAKERS:
        out = tmp_path / f"{speaker}.bvh"
        match_speech(speech, out=out, db=two_db, options=MatchOptions(speaker=speaker))
        skeleton = read_bvh(out).skeleton
        offsets[speaker] = skeleton.bone_offsets()
        # the corpus's own skeleton of that speaker (the demo speakers differ in size)
        expected = read_bvh(_train_take(corpus, speaker)).skeleton.bone_offsets()
        np.testing.assert_allclose(offsets[speaker], expected, atol=5e-7)
        np.testing.assert_allclose(
            offsets[speaker], demo_skeleton(speaker).bone_offsets(), atol=5e-7
        )
    assert not np.allclose(offsets[1], offsets[2])


def test_without_speaker_the_output_is_the_template_one(two_db, speech, tmp_path):
    """No --speaker: every take searched, the template skeleton, the bytes of before (the
    search on the whole tables and the VQ-VAE's decode on /skeleton, written as such)."""
    out = tmp_path / "cli.bvh"
    trace = tmp_path / "t.json"
    result = invoke(
        "match", speech, "--db", two_db, "-o", out, "--trace", trace, "--decode", "vqvae"
    )
    assert result.exit_code == 0, result.output
    assert json.loads(trace.read_text())["speaker"] is None
    from qpg_cli.audio import load_audio

    with open_database(two_db) as db:
        wav = load_audio(speech)
        tables = load_search_tables(db)
        assert np.array_equal(tables.candidates, db.candidates)
        # the VQ-VAE's decode takes the first of equally near positions (no join)
        vqvae = MatchOptions(decode=DecodeMode.VQVAE)
        codes = search_codes(tables, speech_query(db, wav, None), options=vqvae).codes
        motion = decode_motion(db, codes, duration=len(wav) / 16000, mode=vqvae.decode)
        expected = tmp_path / "expected.bvh"
        write_bvh(expected, motion)
        hierarchy = db.h5["skeleton/hierarchy"][()].decode()
    assert out.read_bytes() == expected.read_bytes()
    assert out.read_text().startswith(hierarchy + "\n")


def test_one_matcher_serves_every_speaker_as_match_speech_does(two_db, speech, tmp_path):
    with Matcher(two_db) as matcher:
        for speaker in (1, None, 2, 1):
            via = tmp_path / f"matcher-{speaker}.bvh"
            options = MatchOptions(speaker=speaker)
            matcher.match(speech, out=via, options=options)
            alone = tmp_path / f"alone-{speaker}.bvh"
            match_speech(speech, out=alone, db=two_db, options=options)
            assert via.read_bytes() == alone.read_bytes()
    many = tmp_path / "many"  # without its transcript, as above
    options = MatchOptions(speaker=2, use_text=False)
    report = match_many([speech], out_dir=many, db=two_db, options=options, traces=True)
    assert not report.failures
    assert (tmp_path / "many" / f"{speech.stem}.bvh").read_bytes() == (
        tmp_path / "alone-2.bvh"
    ).read_bytes()
    assert json.loads((tmp_path / "many" / f"{speech.stem}.trace.json").read_text())["speaker"] == 2


@pytest.mark.parametrize("command", ["match", "match-many"])
def test_an_unknown_speaker_is_one_line_listing_the_speakers(two_db, speech, tmp_path, command):
    out = ["-o", tmp_path / "x.bvh"] if command == "match" else ["-d", tmp_path / "many"]
    result = invoke(command, speech, "--db", two_db, *out, "--speaker", 7)
    assert result.exit_code == 2, result.output
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: ")
    assert "speaker 7" in result.stderr and "1, 2" in result.stderr
    assert not (tmp_path / "x.bvh").exists()
    assert not list((tmp_path).glob("many/*.bvh"))
    with pytest.raises(InputError, match=r"speakers with searchable takes: 1, 2"):
        match_speech(speech, out=tmp_path / "y.bvh", db=two_db, options=MatchOptions(speaker=3))
    with pytest.raises(InputError, match="whole number"):
        match_speech(speech, out=tmp_path / "y.bvh", db=two_db, options=MatchOptions(speaker=1.5))


def test_info_lists_the_speakers_and_their_hours(two_db):
    result = invoke("info", two_db)
    assert result.exit_code == 0, result.output
    line = next(x for x in result.output.splitlines() if x.startswith("speakers"))
    assert "2 with searchable motion" in line
    assert "1 (0.00222 h, 1 take)" in line and "2 (0.00222 h, 1 take)" in line
    with open_database(two_db) as db:
        summary = database_summary(db)
    hours = 480 / 60 / 3600  # one 8-s training take each
    assert [s["speaker"] for s in summary["speakers"]] == list(SPEAKERS)
    for row in summary["speakers"]:
        assert row["takes"] == 1 and row["hours"] == pytest.approx(hours)


def test_an_older_database_gets_the_rebuild_message(two_db, speech, tmp_path):
    old = tmp_path / "old.h5"
    shutil.copy(two_db, old)
    with h5py.File(old, "a") as f:  # what schema 2 wrote: no per-speaker skeletons
        del f["skeleton/speakers"], f["skeleton/offsets"]
        f.attrs["schema_version"] = SCHEMA_VERSION - 1
    for args in (("info", old), ("match", speech, "--db", old, "-o", tmp_path / "o.bvh")):
        result = invoke(*args, *(("--speaker", 1) if args[0] == "match" else ()))
        assert result.exit_code == 2, result.output
        assert result.stderr.count("\n") == 1
        assert f"schema version {SCHEMA_VERSION - 1}" in result.stderr
        assert "rebuild it with" in result.stderr
    # this version's number without the tables: refused, naming the table
    with h5py.File(old, "a") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION
    with pytest.raises(DatabaseError, match=r"/skeleton/speakers is missing.*rebuild"):
        open_database(old)


@pytest.mark.parametrize(
    ("damage", "words"),
    [
        (lambda f: _replace(f, "skeleton/speakers", np.array([1, 3])), "speakers with searchable"),
        (lambda f: _replace(f, "skeleton/offsets", f["skeleton/offsets"][:, :-1]), "end sites"),
        (lambda f: _replace(f, "skeleton/offsets", f["skeleton/offsets"][:1]), "skeleton/offsets"),
    ],
)
def test_damaged_speaker_tables_are_refused(two_db, tmp_path, damage, words):
    bad = tmp_path / "bad.h5"
    shutil.copy(two_db, bad)
    with h5py.File(bad, "a") as f:
        damage(f)
    with pytest.raises(DatabaseError, match="rebuild") as info:
        open_database(bad)
    assert words in str(info.value)


def _replace(f: h5py.File, name: str, data: np.ndarray) -> None:
    data = np.asarray(data)
    del f[name]
    f[name] = data


def test_bone_offsets_round_trip():
    skeleton = demo_skeleton(1)
    offsets = skeleton.bone_offsets()
    assert offsets.shape == (
        len(skeleton.joints) + sum(j.end_site is not None for j in skeleton.joints),
        3,
    )
    assert skeleton.with_bone_offsets(offsets) == skeleton
    other = demo_skeleton(2)
    assert skeleton.with_bone_offsets(other.bone_offsets()) == other
    with pytest.raises(ValueError):
        skeleton.with_bone_offsets(offsets[:-1])


def test_the_service_takes_a_speaker_as_qpg_match_does(two_db, speech, tmp_path):
    server = ServerProcess(["--db", str(two_db)])
    try:
        files = {"speech": (speech.name, speech.read_bytes())}
        response = httpx.post(
            f"{server.url}/v1/match", files=files, data={"speaker": "2"}, timeout=300
        )
        assert response.status_code == 200, response.text
        match_speech(speech, out=tmp_path / "two.bvh", db=two_db, options=MatchOptions(speaker=2))
        assert response.content == (tmp_path / "two.bvh").read_bytes()
        unknown = httpx.post(
            f"{server.url}/v1/match", files=files, data={"speaker": "7"}, timeout=300
        )
        assert unknown.status_code == 400
        assert "has no speaker 7 (its speakers with searchable takes: 1, 2)" in unknown.text
    finally:
        server.stop()
