"""``qpg match``: what a user gets from speech (and text), and the method's claims on demo data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from click.testing import CliRunner

from qpg_cli.audio import load_audio
from qpg_cli.bvh import read_bvh
from qpg_cli.cli import main
from qpg_cli.database import open_database
from qpg_cli.errors import DatabaseError, OutputError
from qpg_cli.match import Matcher, match_many, match_speech
from qpg_cli.options import MatchOptions
from qpg_cli.transcript import read_transcript


@pytest.fixture(scope="module")
def test_take(demo_corpus: Path) -> Path:
    """The demo corpus's test take (stem path)."""
    (wav,) = sorted(demo_corpus.glob("*/*_0_1_1.wav"))
    return wav.with_suffix("")


def run(args: list[str]):
    return CliRunner().invoke(main, args)


def test_fast_engine_equals_reference_engine(demo_db, test_take, tmp_path):
    wav = test_take.with_suffix(".wav")
    short = tmp_path / "short.wav"
    sf.write(short, load_audio(wav)[: 16000 * 8], 16000)
    grid = test_take.with_suffix(".TextGrid")
    out = {}
    for engine in ("fast", "reference"):
        out[engine] = match_speech(
            short,
            grid,
            out=tmp_path / f"{engine}.bvh",
            db=demo_db,
            options=MatchOptions(engine=engine),
        )
    assert np.array_equal(out["fast"].search.codes, out["reference"].search.codes)
    assert (tmp_path / "fast.bvh").read_bytes() == (tmp_path / "reference.bvh").read_bytes()


def test_one_matcher_for_many_recordings_writes_what_match_speech_writes(
    demo_db, test_take, tmp_path
):
    wav, grid = test_take.with_suffix(".wav"), test_take.with_suffix(".TextGrid")
    short = tmp_path / "short.wav"
    sf.write(short, load_audio(wav)[: 16000 * 5], 16000)
    jobs = [  # a transcript, none, an ablation, another length: the cached parts must not leak
        (wav, grid, MatchOptions()),
        (short, None, MatchOptions()),
        (wav, grid, MatchOptions(use_audio=False, seed=3)),
        (short, grid, MatchOptions(fps=30.0)),
    ]
    with Matcher(demo_db) as matcher:
        for i, (speech, words, options) in enumerate(jobs):
            matcher.match(speech, words, out=tmp_path / f"batch{i}.bvh", options=options)
    for i, (speech, words, options) in enumerate(jobs):
        alone = match_speech(
            speech, words, out=tmp_path / f"alone{i}.bvh", db=demo_db, options=options
        )
        assert (tmp_path / f"batch{i}.bvh").read_bytes() == alone.out.read_bytes()


def test_match_many_writes_what_match_writes_and_reports_the_failures(demo_db, test_take, tmp_path):
    clips = tmp_path / "clips"
    clips.mkdir()
    audio = load_audio(test_take.with_suffix(".wav"))
    sf.write(clips / "with_words.wav", audio[: 16000 * 6], 16000)
    words = read_transcript(test_take.with_suffix(".TextGrid")).clip(6.0)[0]
    (clips / "with_words.tsv").write_text(
        "".join(f"{w.start}\t{w.end}\t{w.text}\n" for w in words.words)
    )
    sf.write(clips / "audio_only.wav", audio[16000 * 6 : 16000 * 9], 16000)
    (clips / "broken.wav").write_bytes(b"not audio")
    inputs = [clips / n for n in ("with_words.wav", "broken.wav", "audio_only.wav")]
    out = tmp_path / "out"
    result = run(["match-many", *map(str, inputs), "-d", str(out), "--db", str(demo_db)])
    assert result.exit_code == 2
    assert "1 of 3 recordings failed" in result.output and "broken.wav" in result.output
    assert "transcript with_words.tsv" in result.output and "transcript none" in result.output
    assert sorted(p.name for p in out.iterdir()) == ["audio_only.bvh", "with_words.bvh"]
    for stem, grid in (("with_words", clips / "with_words.tsv"), ("audio_only", None)):
        alone = match_speech(clips / f"{stem}.wav", grid, out=tmp_path / "alone.bvh", db=demo_db)
        assert (out / f"{stem}.bvh").read_bytes() == alone.out.read_bytes()
    # two recordings that would write one output are refused before any work
    other = tmp_path / "other"
    other.mkdir()
    sf.write(other / "with_words.wav", audio[:16000], 16000)
    again = run(["match-many", str(inputs[0]), str(other / "with_words.wav"), "-d",
                 str(tmp_path / "out2"), "--db", str(demo_db)])  # fmt: skip
    assert again.exit_code == 2 and "would both write" in again.output
    assert not (tmp_path / "out2").exists()


def test_match_many_in_python_reports_each_recording_and_goes_on(
    demo_db, test_take, tmp_path, monkeypatch
):
    clips = tmp_path / "clips"
    clips.mkdir()
    audio = load_audio(test_take.with_suffix(".wav"))
    for name in ("a", "b", "c"):
        sf.write(clips / f"{name}.wav", audio[: 16000 * 2], 16000)
    (clips / "b.txt").write_text("so then we went home")
    real = Matcher._match  # what match_many runs for each recording, its options checked once

    def match(self, speech, *args, **kw):  # what a parser could raise on input nobody foresaw
        if Path(speech).stem == "c":
            raise ValueError("unforeseen\nsecond line")
        return real(self, speech, *args, **kw)

    monkeypatch.setattr(Matcher, "_match", match)
    seen = []
    inputs = [clips / "a.wav", str(clips / "b.wav"), clips / "c.wav"]
    out = tmp_path / "out"
    report = match_many(inputs, out_dir=out, db=demo_db, traces=True, on_done=seen.append)
    assert seen == [*report.results, *report.failures]  # each as soon as it is done
    assert [(r.speech.name, r.transcript) for r in report.results] == [
        ("a.wav", None),
        ("b.wav", clips / "b.txt"),
    ]
    assert report.results[1].result.out == out / "b.bvh"
    (failure,) = report.failures
    assert isinstance(failure.error, ValueError) and failure.speech == clips / "c.wav"
    c = clips / "c.wav"
    assert failure.message == (
        f"{c}: cannot be used: ValueError: unforeseen (check {c}; --debug shows where)"
    )
    assert sorted(p.name for p in out.iterdir()) == [
        "a.bvh",
        "a.trace.json",
        "b.bvh",
        "b.trace.json",
    ]
    with pytest.raises(ValueError, match="unforeseen"):  # debug: the traceback, not a report
        match_many([c], out_dir=tmp_path / "out2", db=demo_db, debug=True)


def test_same_seed_gives_a_byte_identical_bvh_and_other_seeds_differ(demo_db, test_take, tmp_path):
    wav, grid = test_take.with_suffix(".wav"), test_take.with_suffix(".TextGrid")
    paths = [tmp_path / f"{i}.bvh" for i in range(3)]
    for path, seed in zip(paths, (5, 5, 6), strict=True):
        result = run(["match", str(wav), str(grid), "-o", str(path), "--db", str(demo_db),
                      "--seed", str(seed)])  # fmt: skip
        assert result.exit_code == 0, result.output
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()


@pytest.mark.parametrize("threads", [2, 4])
def test_the_bvh_does_not_depend_on_the_machine_s_thread_count(
    demo_db, test_take, tmp_path, threads
):
    # BLAS splits a matrix product over its threads and sums in another order: the numpy
    # models run on one thread so that a 2-core laptop and a 16-core server write the same bytes
    from threadpoolctl import threadpool_info, threadpool_limits

    wav, grid = test_take.with_suffix(".wav"), test_take.with_suffix(".TextGrid")
    with threadpool_limits(limits=1, user_api="blas"):
        match_speech(wav, grid, out=tmp_path / "one.bvh", db=demo_db)
    with threadpool_limits(limits=threads, user_api="blas"):
        match_speech(wav, grid, out=tmp_path / "many.bvh", db=demo_db)
        blas = [p for p in threadpool_info() if p["user_api"] == "blas"]
        assert all(p["num_threads"] == threads for p in blas)  # restored after the match
    assert (tmp_path / "one.bvh").read_bytes() == (tmp_path / "many.bvh").read_bytes()


@pytest.mark.parametrize("seconds", [0.3, 3.0, 60.0])
def test_output_length_follows_the_input_whatever_it_is(demo_db, test_take, tmp_path, seconds):
    audio = load_audio(test_take.with_suffix(".wav"))
    n = int(seconds * 16000)
    clip = np.resize(audio, n)  # tiles the take for 60 s
    wav = tmp_path / "in.wav"
    sf.write(wav, clip, 16000)
    result = match_speech(wav, out=tmp_path / "out.bvh", db=demo_db)
    motion = read_bvh(tmp_path / "out.bvh")
    assert abs(motion.num_frames - seconds * 60) <= 1
    assert motion.frame_time_text is not None and abs(motion.frame_time - 1 / 60) < 1e-6
    assert result.n_frames == motion.num_frames
    assert len(motion.skeleton.joints) == 75  # the corpus's own skeleton


def test_other_output_fps(demo_db, test_take, tmp_path):
    wav = tmp_path / "in.wav"
    sf.write(wav, load_audio(test_take.with_suffix(".wav"))[: 16000 * 5], 16000)
    match_speech(wav, out=tmp_path / "out.bvh", db=demo_db, options=MatchOptions(fps=30))
    motion = read_bvh(tmp_path / "out.bvh")
    assert abs(motion.num_frames - 150) <= 1 and abs(motion.fps - 30) < 1e-3
    for command in (["match", str(wav), "-o"], ["match-many", str(wav), "-d"]):
        result = run([*command, str(tmp_path / "zero"), "--fps", "0", "--db", str(demo_db)])
        assert result.exit_code == 2 and "fps 0 is outside 1 to 1000" in result.output
        assert not (tmp_path / "zero").exists()


@pytest.mark.parametrize(
    "name", ["2_scott_0_2_2.wav", "2_scott_0_1_1.wav", "2_scott_0_103_103_28s.mp3-named-wav.wav"]
)
def test_real_beat_speech_as_input(demo_db, samples, tmp_path, name):
    wav = samples / "beat" / name
    duration = len(load_audio(wav)) / 16000
    result = run(["match", str(wav), "-o", str(tmp_path / "out.bvh"), "--db", str(demo_db)])
    assert result.exit_code == 0, result.output
    assert abs(read_bvh(tmp_path / "out.bvh").num_frames - duration * 60) <= 1


def test_plain_text_transcript_is_aligned(demo_db, test_take, tmp_path):
    words = read_transcript(test_take.with_suffix(".TextGrid")).words
    text = tmp_path / "words.txt"
    text.write_text(" ".join(w.text for w in words) + "\n")
    trace = tmp_path / "trace.json"
    match_speech(test_take.with_suffix(".wav"), text, out=tmp_path / "o.bvh", db=demo_db,
                 trace=trace)  # fmt: skip
    assert json.loads(trace.read_text())["aligner"] in ("pocketsphinx", "syllable-spread")


def test_trace_says_why_each_step_won(demo_db, test_take, tmp_path):
    trace = tmp_path / "trace.json"
    match_speech(test_take.with_suffix(".wav"), test_take.with_suffix(".TextGrid"),
                 out=tmp_path / "o.bvh", db=demo_db, trace=trace,
                 options=MatchOptions(seed=2))  # fmt: skip
    data = json.loads(trace.read_text())
    assert data["seed"] == 2 and data["fps"] == 60 and data["aligner"] == "timed"
    with open_database(demo_db) as db:
        assert data["database_fingerprint"] == db.fingerprint
        train = {t.stem for t in db.takes if t.split == "train"}
    assert data["frames"] == round(data["audio_duration"] * 60)
    assert len(data["steps"]) == -(-data["codes"] // 4)
    for step in data["steps"]:
        assert step["winner"] in ("audio", "text")
        assert step["take"] in train  # a test take can never retrieve itself
        assert len(step["codes"]) == 4
        assert set(step["phase_distance"]) == {"audio", "text"}


def test_ablation_flags(demo_db, test_take, tmp_path):
    wav, grid = test_take.with_suffix(".wav"), test_take.with_suffix(".TextGrid")
    winners = {}
    for flag in ("", "--no-text", "--no-audio", "--no-phase"):
        trace = tmp_path / f"t{flag}.json"
        args = ["match", str(wav), str(grid), "-o", str(tmp_path / "o.bvh"), "--db", str(demo_db),
                "--trace", str(trace)] + ([flag] if flag else [])  # fmt: skip
        assert run(args).exit_code == 0
        steps = json.loads(trace.read_text())["steps"]
        winners[flag] = {s["winner"] for s in steps}
        if flag == "--no-phase":
            assert all(s["phase_distance"] is None for s in steps)
    assert winners[""] == {"audio", "text"}
    assert winners["--no-text"] == {"audio"}
    assert winners["--no-audio"] == {"text"}


# --- bad input ---------------------------------------------------------------------------------


def test_silent_audio_gives_rest_motion_without_error(demo_db, tmp_path):
    wav = tmp_path / "silence.wav"
    sf.write(wav, np.zeros(16000 * 3, dtype=np.float32), 16000)
    result = run(["match", str(wav), "-o", str(tmp_path / "o.bvh"), "--db", str(demo_db)])
    assert result.exit_code == 0, result.output
    assert abs(read_bvh(tmp_path / "o.bvh").num_frames - 180) <= 1


def test_words_past_the_end_are_clipped_with_a_warning(demo_db, test_take, tmp_path):
    wav = tmp_path / "short.wav"
    sf.write(wav, load_audio(test_take.with_suffix(".wav"))[: 16000 * 5], 16000)
    warnings: list[str] = []
    result = match_speech(wav, test_take.with_suffix(".TextGrid"), out=tmp_path / "o.bvh",
                          db=demo_db, warn=warnings.append)  # fmt: skip
    assert any("past the end" in w for w in warnings)
    assert result.n_frames == 300


def test_missing_or_foreign_database(tmp_path, test_take, monkeypatch):
    wav = test_take.with_suffix(".wav")
    missing = tmp_path / "nope.h5"
    result = run(["match", str(wav), "-o", str(tmp_path / "o.bvh"), "--db", str(missing)])
    assert result.exit_code == 2 and "nope.h5" in result.output
    assert result.output.startswith("error: ") and result.output.count("\n") == 1
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("QPG_DB", raising=False)
    with pytest.raises(DatabaseError, match="no database"):
        match_speech(wav, out=tmp_path / "o.bvh")
    (tmp_path / "db").mkdir()
    (tmp_path / "db" / "a.h5").write_bytes(b"x")
    (tmp_path / "db" / "b.h5").write_bytes(b"x")
    with pytest.raises(DatabaseError, match="several"):
        match_speech(wav, out=tmp_path / "o.bvh")
    assert not (tmp_path / "o.bvh").exists()


def test_unwritable_output_is_refused_before_work_and_no_partial_bvh(demo_db, test_take, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(OutputError):
        match_speech(test_take.with_suffix(".wav"), out=blocker / "o.bvh", db=demo_db)
    bad_audio = tmp_path / "bad.wav"
    bad_audio.write_text("not audio")
    out = tmp_path / "o.bvh"
    result = run(["match", str(bad_audio), "-o", str(out), "--db", str(demo_db)])
    assert result.exit_code == 2 and "bad.wav" in result.output
    assert not out.exists() and not list(tmp_path.glob(".o.bvh*"))
