"""Bad input a user can give: one line, exit code 2, no traceback; doubtful input: a warning.

Covers issue 13's "bad input" cases: a huge one-word transcript (pocketsphinx used to segfault),
deeply nested JSON, out-of-range seeds and frame rates (CLI and Python API alike), undecodable
files named like audio in ``qpg inspect``, and the warnings for overlapping TextGrid intervals,
gentle words without numeric times and takes whose audio and BVH lengths differ; and issue 23's
input cases: FIFOs, devices and folders as inputs (refused unopened, or a bounded wait for a
pipe's writer), a sparse WAV that declares hours, gentle starts that are no numbers.
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from cli_helpers import assert_one_error_line, invoke
from qpg_cli.audio import load_audio
from qpg_cli.beat_skeleton import beat_skeleton
from qpg_cli.bvh import BvhMotion, write_bvh
from qpg_cli.errors import AudioError, InputError, TranscriptError
from qpg_cli.transcript import read_transcript

QPG = [sys.executable, "-c", "from qpg_cli.cli import main; main()"]


def _speech(path: Path, seconds: float, rng: np.random.Generator) -> Path:
    """Noise bursts of 0.5 s with pauses between them: something an aligner can place words in."""
    n = int(seconds * 16000)
    bursts = (np.arange(n) // 8000) % 2
    sf.write(path, 0.1 * rng.standard_normal(n) * bursts, 16000, subtype="PCM_16")
    return path


@pytest.fixture
def clip(demo_corpus: Path, tmp_path: Path) -> Path:
    """Three seconds of a demo take's speech, as a recording of its own."""
    wav = sorted(demo_corpus.rglob("*.wav"))[0]
    out = tmp_path / "clip.wav"
    sf.write(out, load_audio(wav)[: 3 * 16000], 16000)
    return out


# --- transcripts and alignment ------------------------------------------------------------------


def test_match_refuses_a_two_megabyte_single_word_transcript(demo_db, clip, tmp_path):
    words = tmp_path / "words.txt"
    words.write_text("a" * 2_000_000)
    out = tmp_path / "out.bvh"
    # a real process: the crash this guards against was a segfault (exit 139), not an exception
    res = subprocess.run(
        [*QPG, "match", clip, words, "--db", demo_db, "-o", out],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert res.returncode == 2, res.stderr
    lines = res.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {words}: word 1 "), res.stderr
    assert "2000000 characters" in lines[0] and "NoneType" not in res.stderr
    assert not out.exists()


def test_aligner_never_gives_a_huge_word_to_pocketsphinx(tmp_path, rng):
    """Python callers can build a Transcript with any word: the aligner falls back, cleanly."""
    wav = _speech(tmp_path / "s.wav", 3.0, rng)
    script = (
        "import sys, math\n"
        "from qpg_cli.align import align_transcript\n"
        "from qpg_cli.audio import load_audio\n"
        "from qpg_cli.transcript import Transcript, Word\n"
        "words = (Word(math.nan, math.nan, 'a' * 2_000_000), Word(math.nan, math.nan, 'hello'))\n"
        "wav = load_audio(sys.argv[1])\n"
        "out, method = align_transcript(Transcript(words, False, 'plain'), wav)\n"
        "print(method, out.timed, len(out.words), out.words[-1].end <= 3.0)\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", script, wav], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr  # no segfault
    assert res.stdout.split()[1:] == ["True", "2", "True"], res.stdout
    assert "NoneType" not in res.stderr  # no internal message in the fallback's warning


def test_match_refuses_far_more_words_than_the_speech_holds(demo_db, clip, tmp_path):
    words = tmp_path / "words.txt"
    words.write_text("hello big world " * 200)  # 600 words for 3 s of speech
    out = tmp_path / "out.bvh"
    result = invoke("match", clip, words, "--db", demo_db, "-o", out)
    assert_one_error_line(result, f"{words}: has 600 words for 3.0 s of speech, more than 10")
    assert not out.exists()


def test_match_refuses_a_timed_transcript_with_far_more_words_than_the_speech(
    demo_db, clip, tmp_path
):
    words = tmp_path / "words.tsv"
    words.write_text("".join(f"{i / 200:.3f}\t{(i + 1) / 200:.3f}\tword\n" for i in range(600)))
    out = tmp_path / "out.bvh"
    result = invoke("match", clip, words, "--db", demo_db, "-o", out)
    assert_one_error_line(result, f"{words}: has 600 words for 3.0 s of speech, more than 10")
    assert not out.exists()


def test_a_transcript_that_never_ends_is_read_only_up_to_the_limit(tmp_path):
    # a pipe reports no size: the read itself is bounded (a writer that never stops, `<(yes)`)
    fifo = tmp_path / "words.txt"
    os.mkfifo(fifo)
    writer = subprocess.Popen(["sh", "-c", f"exec yes hello > '{fifo}'"], stderr=subprocess.DEVNULL)
    try:
        with pytest.raises(TranscriptError, match="too large for a transcript"):
            read_transcript(fifo)
    finally:
        writer.kill()
        writer.wait()
    # a device is refused by its name, unopened (/dev/zero would never end, /dev/tty would wait)
    with pytest.raises(TranscriptError) as refused:
        read_transcript(Path("/dev/zero"))
    assert str(refused.value) == (
        "/dev/zero: is a character device, expected a transcript file (give a regular file)"
    )


def test_deeply_nested_json_transcript_is_one_line(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text('{"words": ' + "[" * 100_000 + "]" * 100_000 + "}")
    assert_one_error_line(invoke("inspect", deep), f"{deep}: is JSON nested too deeply")


def test_match_many_reports_a_deep_json_and_goes_on(demo_db, clip, tmp_path):
    clips = tmp_path / "clips"
    clips.mkdir()
    bad, good = clips / "a.wav", clips / "b.wav"
    bad.write_bytes(clip.read_bytes())
    good.write_bytes(clip.read_bytes())
    (clips / "a.json").write_text('{"words": ' + "[" * 100_000 + "]" * 100_000 + "}")
    out = tmp_path / "out"
    result = invoke("match-many", bad, good, "-d", out, "--db", demo_db)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    errors = [ln for ln in result.stderr.splitlines() if ln.startswith("error: ")]
    assert (
        errors[0]
        == f"error: {clips / 'a.json'}: is JSON nested too deeply to be a gentle alignment"
    )
    assert errors[1].startswith("error: 1 of 2 recordings failed") and len(errors) == 2
    assert (out / "b.bvh").is_file() and not (out / "a.bvh").exists()  # the batch went on


def test_textgrid_with_overlapping_intervals_warns(tmp_path):
    grid = tmp_path / "words.TextGrid"
    intervals = [(0.0, 1.5, "hello"), (1.2, 2.0, "big"), (2.0, 3.0, "")]
    lines = [
        'File type = "ooTextFile"', 'Object class = "TextGrid"', "", "xmin = 0", "xmax = 3",
        "tiers? <exists>", "size = 1", "item []:", "    item [1]:",
        '        class = "IntervalTier"', '        name = "words"', "        xmin = 0",
        "        xmax = 3", f"        intervals: size = {len(intervals)}",
    ]  # fmt: skip
    for i, (a, b, text) in enumerate(intervals, start=1):
        lines += [f"        intervals [{i}]:", f"xmin = {a}", f"xmax = {b}", f'text = "{text}"']
    grid.write_text("\n".join(lines) + "\n")
    result = invoke("inspect", grid)
    assert result.exit_code == 0, result.output
    assert (
        f"warning: {grid}: 1 interval(s) of tier 'words' overlap the one before (first: "
        "interval 2 starts at 1.2 s, before interval 1 ends at 1.5 s)"
    ) in result.stderr
    # the Python API tells its warn callable
    told: list[str] = []
    assert [w.text for w in read_transcript(grid, warn=told.append).words] == ["hello", "big"]
    assert len(told) == 1 and "overlap" in told[0]


def test_gentle_json_with_non_numeric_times_warns(tmp_path):
    gentle = tmp_path / "words.json"
    words = [
        {"word": "hello", "case": "success", "start": 0.1, "end": 0.5},
        {"word": "big", "case": "success", "start": None, "end": None},
        {"word": "my", "case": "not-found-in-audio", "start": "soon", "end": "later"},
        {"word": "world", "case": "success", "start": 1.0, "end": 1.4},
    ]
    gentle.write_text(json.dumps({"transcript": "hello big my world", "words": words}))
    result = invoke("inspect", gentle)
    assert result.exit_code == 0, result.output
    assert (
        f"warning: {gentle}: 2 word(s) have no numeric start and end, so they are timed from "
        "their neighbours (first: words[1] ('big'): start None, end None)"
    ) in result.stderr
    assert "words: 4, span: 0.100-1.400 s" in result.stdout


@pytest.mark.parametrize("start", ["abc", True], ids=["text", "boolean"])
def test_gentle_json_with_a_start_that_is_no_number_warns_and_keeps_the_word(start, tmp_path):
    # the README's table: a warning naming the file (and the word), not a refusal of the file
    gentle = tmp_path / "words.json"
    words = [
        {"word": "hello", "case": "success", "start": 0.1, "end": 0.5},
        {"word": "big", "case": "success", "start": start, "end": 0.9},
        {"word": "world", "case": "success", "start": 1.0, "end": 1.4},
    ]
    gentle.write_text(json.dumps({"transcript": "hello big world", "words": words}))
    result = invoke("inspect", gentle)
    assert result.exit_code == 0, result.output
    assert (
        f"warning: {gentle}: 1 word(s) have no numeric start and end, so they are timed from "
        f"their neighbours (first: words[1] ('big'): start {start!r}, end 0.9)"
    ) in result.stderr
    assert "words: 3, span: 0.100-1.400 s" in result.stdout  # "big" kept, between its neighbours


# --- inputs that are not regular files ----------------------------------------------------------


def _qpg_waiting(seconds: float) -> list[str]:
    """The qpg command line, giving a FIFO input ``seconds`` for its writer (10 s by default)."""
    setup = f"import qpg_cli.inputs; qpg_cli.inputs.PIPE_WAIT_S = {seconds}; "
    return [sys.executable, "-c", setup + "from qpg_cli.cli import main; main()"]


def _run(*args: object, timeout: float = 120) -> subprocess.CompletedProcess:
    """qpg in a real process, which a regression that waits for ever cannot hang."""
    return subprocess.run([*QPG, *args], capture_output=True, text=True, timeout=timeout)


def _one_error_line(res: subprocess.CompletedProcess, expected: str) -> None:
    assert res.returncode == 2, res.stderr
    assert res.stderr.splitlines() == [f"error: {expected}"], res.stderr


@pytest.mark.parametrize("role", ["SPEECH", "TRANSCRIPT"])
def test_match_gives_a_fifo_without_a_writer_a_bounded_wait(role, demo_db, clip, tmp_path):
    # it used to wait for ever; a real process with a timeout, so a regression fails, not hangs
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    out = tmp_path / "out.bvh"
    inputs = [fifo] if role == "SPEECH" else [clip, fifo]
    command = [*_qpg_waiting(1), "match", *inputs, "--db", demo_db, "-o", out]
    res = subprocess.run(command, capture_output=True, text=True, timeout=300)
    _one_error_line(
        res,
        f"{fifo}: is a FIFO (named pipe) and nothing was written to it in 1 s (start the program "
        "that writes to it first, or give a regular file)",
    )
    assert not out.exists()


def test_match_still_reads_speech_and_transcript_from_bash_process_substitution(
    demo_db, clip, tmp_path
):
    words = tmp_path / "words.tsv"
    words.write_text("0.2\t0.6\thello\n0.8\t1.3\tbig\n1.5\t2.0\tworld\n")
    piped, direct = tmp_path / "piped.bvh", tmp_path / "direct.bvh"
    qpg = " ".join(f"'{a}'" for a in QPG)
    script = (
        f"{qpg} match <(cat '{clip}') <(cat '{words}') --db '{demo_db}' -o '{piped}' && "
        f"{qpg} match '{clip}' '{words}' --db '{demo_db}' -o '{direct}'"
    )
    res = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert piped.read_bytes() == direct.read_bytes()  # the pipes gave the same speech and words


def test_db_and_inspect_refuse_what_is_not_a_regular_file_unopened(tmp_path):
    fifo = tmp_path / "fifo.h5"
    os.mkfifo(fifo)
    speech = tmp_path / "a.wav"
    sf.write(speech, np.zeros(16000, dtype=np.float32), 16000)
    hint = "give the file itself: a pipe can only be read once, from start to end"
    for args in (["match", speech, "--db", fifo, "-o", tmp_path / "o.bvh"], ["info", fifo]):
        # --db said "database file not found"
        _one_error_line(
            _run(*args), f"{fifo}: is a FIFO (named pipe), expected a database file ({hint})"
        )
    expected = "expected a BVH, audio or transcript file or a corpus folder"
    _one_error_line(_run("inspect", fifo), f"{fifo}: is a FIFO (named pipe), {expected} ({hint})")
    _one_error_line(
        _run("inspect", "/dev/null"),
        f"/dev/null: is a character device, {expected} (give a regular file)",
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.wav", "fifo.h5"]


def test_a_corpus_with_a_fifo_among_its_files_is_scanned_without_opening_it(tmp_path, rng):
    corpus = tmp_path / "corpus"
    corpus.mkdir()
    _speech(corpus / "2_scott_0_1_1.wav", 1.0, rng)
    os.mkfifo(corpus / "2_scott_0_1_1.txt")  # a candidate transcript: its head used to be read
    os.mkfifo(corpus / "2_scott_0_2_2.wav")
    res = _run("inspect", corpus)
    assert res.returncode == 0, res.stderr
    assert (
        f"  missing audio: 1 take (2_scott_0_2_2: {corpus / '2_scott_0_2_2.wav'} is a FIFO "
        "(named pipe))"
    ) in res.stdout.splitlines()
    assert f"2_scott_0_1_1: {corpus / '2_scott_0_1_1.txt'} is a FIFO (named pipe)" in res.stdout


# --- audio headers that declare more than the file holds -----------------------------------------


def _wav_header(data_bytes: int) -> bytes:
    """A 44-byte PCM16 mono 16-kHz WAV header whose data chunk claims ``data_bytes``."""
    fmt = struct.pack("<IHHIIHH", 16, 1, 1, 16000, 32000, 2, 16)
    return (
        b"RIFF"
        + struct.pack("<I", 36 + data_bytes)
        + b"WAVEfmt "
        + fmt
        + b"data"
        + struct.pack("<I", data_bytes)
    )


def test_a_sparse_wav_that_declares_hours_is_refused_before_decoding(tmp_path):
    wav = tmp_path / "huge.wav"
    wav.write_bytes(_wav_header(2**31))
    os.truncate(wav, 44 + 2**31)  # sparse: 2 GiB of "samples" that take no room on disk
    expected = (
        f"{wav}: declares 18.6 h of audio (1073741824 samples at 16000 Hz), more than the 3 h "
        "qpg reads"
    )
    # decoding it used to allocate 4 GiB: a real process with less memory than that, so the old
    # behaviour fails quickly instead of filling a shared machine's memory
    script = (
        "import resource, sys\n"
        "resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))\n"
        "from qpg_cli.audio import load_audio\n"
        "from qpg_cli.errors import AudioError\n"
        "try:\n"
        "    load_audio(sys.argv[1])\n"
        "except AudioError as exc:\n"
        "    sys.exit(f'error: {exc}')\n"
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    res = subprocess.run(
        [sys.executable, "-c", script, wav], capture_output=True, text=True, timeout=300, env=env
    )
    assert res.returncode == 1 and res.stderr.startswith(f"error: {expected} ("), res.stderr
    assert_one_error_line(invoke("inspect", wav), expected)  # the header alone says it


# --- seeds, frame rates and other numeric options -------------------------------------------------


@pytest.mark.parametrize("seed", ["-7", str(2**32)])
@pytest.mark.parametrize(
    "command",
    [
        ["match", "{d}/a.wav", "-o", "{d}/out.bvh", "--db", "{d}/db.h5"],
        ["match-many", "{d}/a.wav", "-d", "{d}/out", "--db", "{d}/db.h5"],
        ["build-db", "{d}/corpus", "-o", "{d}/out.h5"],
        ["demo-corpus", "{d}/out"],
        ["eval-plan", "{d}/db.h5", "{d}/corpus", "-d", "{d}/out"],
        ["score", "{d}/gt", "{d}/pred", "-o", "{d}/out"],
    ],
    ids=lambda c: c[0] if isinstance(c, list) else c,
)
def test_every_seed_option_refuses_what_no_generator_takes(command, seed, tmp_path):
    args = [a.format(d=tmp_path) for a in command]
    result = invoke(*args, "--seed", seed)
    assert_one_error_line(result, f"seed {seed} is outside 0 to 4294967295", "--seed")
    assert list(tmp_path.iterdir()) == []  # refused before anything was made


def test_python_api_refuses_bad_seeds_and_frame_rates(demo_db, clip, tmp_path):
    from qpg_cli.build import build_database
    from qpg_cli.demo_corpus import write_demo_corpus
    from qpg_cli.evaluate import ScoreParams, plan_evaluation
    from qpg_cli.match import Matcher, match_speech
    from qpg_cli.options import MatchOptions

    out = tmp_path / "out.bvh"
    calls = [
        lambda: match_speech(clip, out=out, db=demo_db, options=MatchOptions(seed=-7)),
        lambda: build_database(tmp_path / "corpus", out=tmp_path / "x.h5", seed=-7),
        lambda: write_demo_corpus(tmp_path / "demo", seed=-7),
        lambda: plan_evaluation(demo_db, tmp_path / "corpus", seed=-7),
        lambda: ScoreParams(seed=-7),
    ]
    for call in calls:
        with pytest.raises(InputError, match="seed -7 is outside 0 to 4294967295"):
            call()
    with pytest.raises(InputError, match="not a whole number"):
        match_speech(clip, out=out, db=demo_db, options=MatchOptions(seed=1.5))  # type: ignore[arg-type]
    with pytest.raises(InputError, match="fps 1e"):
        match_speech(clip, out=out, db=demo_db, options=MatchOptions(fps=1e9))
    with Matcher(demo_db) as matcher:
        for bad in ({"fps": 1e9}, {"fps": math.nan}, {"seed": -7}):
            with pytest.raises(InputError):
                matcher.match(clip, out=out, options=MatchOptions(**bad))
    assert not out.exists() and not (tmp_path / "demo").exists()


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (
            ["match", "{d}/a.wav", "-o", "{d}/o.bvh", "--fps", "1e9"],
            "fps 1e+09 is outside 1 to 1000",
        ),
        (["match", "{d}/a.wav", "-o", "{d}/o.bvh", "--fps", "0.5"], "fps 0.5 is outside 1 to 1000"),
        (["match-many", "{d}/a.wav", "-d", "{d}/o", "--fps", "1e9"], "fps 1e+09 is outside"),
        (["score", "{d}/gt", "{d}/p", "-o", "{d}/o", "--fps", "1e9"], "fps = 1000000000.0"),
        (["render", "{d}/m.bvh", "-o", "{d}/v.mp4", "--fps", "1e9"], "is outside 1..120"),
        (["render", "{d}/m.bvh", "-o", "{d}/v.mp4", "--size", "99999x99999"], "is outside 160x90"),
        (["demo-corpus", "{d}/o", "--seconds", "1e9"], "a demo take lasts 3 to 600 s"),
        (["demo-corpus", "{d}/o", "--seconds", "nan"], "a demo take lasts 3 to 600 s"),
        (["demo-corpus", "{d}/o", "--takes", "0"], "cannot make 0 takes"),
        (["demo-corpus", "{d}/o", "--speakers", "11"], "cannot make 11 demo speakers"),
        (["build-db", "{d}/c", "-o", "{d}/o.h5", "--epochs", "0"], "--epochs must be at least 1"),
    ],
    ids=lambda v: " ".join(v[:1] + v[-2:]) if isinstance(v, list) else None,
)
def test_numeric_options_out_of_range_are_one_line(args, expected, tmp_path):
    result = invoke(*(a.format(d=tmp_path) for a in args))
    assert_one_error_line(result, expected)
    assert list(tmp_path.iterdir()) == []


# --- inspect ------------------------------------------------------------------------------------


@pytest.mark.parametrize("content", [b"RIFF", b"hello, this is a text saved as audio\n"])
def test_inspect_refuses_a_wav_that_does_not_decode(content, tmp_path):
    wav = tmp_path / "speech.wav"
    wav.write_bytes(content)
    line = assert_one_error_line(invoke("inspect", wav), f"{wav}: cannot be decoded as audio")
    with pytest.raises(AudioError) as refused:  # what qpg match reads it with
        load_audio(wav)
    assert line == f"error: {refused.value}"


# --- corpus lengths -----------------------------------------------------------------------------


def test_inspect_and_build_warn_of_a_five_minute_wav_beside_a_five_second_bvh(tmp_path, rng):
    corpus = tmp_path / "corpus"
    (corpus / "2").mkdir(parents=True)
    skeleton = beat_skeleton()
    values = np.zeros((600, skeleton.num_channels), dtype=np.float32)  # 5 s at 120 fps
    values[:, 3:] = np.cumsum(rng.normal(0, 0.5, (600, skeleton.num_channels - 3)), axis=0)
    write_bvh(corpus / "2" / "2_scott_0_9_9.bvh", BvhMotion(skeleton, 1 / 120, values))
    _speech(corpus / "2" / "2_scott_0_9_9.wav", 300.0, rng)
    expected = "take 2_scott_0_9_9: audio 300.000 s vs BVH 5.000 s"

    result = invoke("inspect", corpus)
    assert result.exit_code == 0, result.output
    assert f"warning: {expected}" in result.stderr

    db = tmp_path / "db.h5"
    result = invoke("build-db", corpus, "-o", db, "--preset", "tiny", "--epochs", "1")
    assert result.exit_code == 0, result.output
    warning = next(ln for ln in result.stderr.splitlines() if "2_scott_0_9_9: audio" in ln)
    assert warning.startswith(f"warning: {expected}") and "uses 5.000 s" in warning
