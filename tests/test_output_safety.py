"""Outputs never destroy inputs, each other or special files; failed writes are one line.

Every writing command refuses, before any work, an output that is one of its inputs (also through
a link or ``..``), another of its outputs, or an existing folder, device, FIFO or socket. A write
that fails (file size limit, full disk) is one ``error:`` line naming the output, and the old file
survives. A killed writer's temporary file is removed by the next write of the same output.
"""

from __future__ import annotations

import errno
import json
import os
import resource
import signal
import socket
import stat
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import soundfile as sf
from click.testing import CliRunner

from qpg_cli.atomic import atomic_path, remove_stale_temporaries
from qpg_cli.audio import load_audio
from qpg_cli.bvh import read_bvh, write_bvh
from qpg_cli.cli import main
from qpg_cli.errors import OutputError
from qpg_cli.outputs import check_outputs

# The CLI in a fresh interpreter, for what needs a process of its own (limits, stdout, kill).
QPG = [sys.executable, "-c", "from qpg_cli.cli import main; main()"]


def run(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


def refused(result, *words: str) -> str:
    """The one error line of a refused command (exit 2), which must contain ``words``."""
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    assert "Traceback" not in result.output
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def snapshot(folder: Path) -> dict[str, bytes | str]:
    """Every entry under ``folder``: file bytes, or the kind of a special file."""
    out: dict[str, bytes | str] = {}
    for p in sorted(folder.rglob("*")):
        mode = p.lstat().st_mode
        key = str(p.relative_to(folder))
        out[key] = p.read_bytes() if stat.S_ISREG(mode) else stat.filemode(mode)[0]
    return out


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    """``sl/in.wav`` with ``in.TextGrid`` beside it and a file ``db.h5`` that is no database:
    a refusal must come before the database is even opened."""
    folder = tmp_path / "sl"
    folder.mkdir()
    sf.write(folder / "in.wav", np.zeros(8000, dtype=np.int16), 16000)
    (folder / "in.TextGrid").write_text("not parsed before the outputs are checked\n")
    (folder / "db.h5").write_bytes(b"not an HDF5 file")
    return folder / "in.wav"


@pytest.fixture(scope="module")
def short_take(demo_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Four seconds of the demo test take, with its words (cut to match) as a TSV."""
    from qpg_cli.transcript import read_transcript

    (wav,) = sorted(demo_corpus.glob("*/*_0_1_1.wav"))
    folder = tmp_path_factory.mktemp("take")
    short = folder / "take.wav"
    sf.write(short, load_audio(wav)[: 16000 * 4], 16000)
    words = read_transcript(wav.with_suffix(".TextGrid")).clip(4.0)[0].words
    tsv = folder / "take.tsv"
    tsv.write_text("".join(f"{w.start}\t{w.end}\t{w.text}\n" for w in words))
    return short, tsv


# ----------------------------------------------------------------------------------------------
# the check itself


def test_links_dot_dot_and_hard_links_do_not_hide_an_input(tmp_path):
    data = tmp_path / "in.wav"
    data.write_bytes(b"speech")
    (tmp_path / "sub").mkdir()
    (tmp_path / "soft.wav").symlink_to(data)
    os.link(data, tmp_path / "hard.wav")
    for alias in ("in.wav", "sub/../in.wav", "soft.wav", "hard.wav", "./sub/../soft.wav"):
        with pytest.raises(OutputError, match="input") as err:
            check_outputs({"-o": tmp_path / alias}, {"SPEECH": data})
        assert "the -o output is also the SPEECH input" in str(err.value)
    # an input that does not exist yet is still compared by name
    with pytest.raises(OutputError, match="input"):
        check_outputs([tmp_path / "sub" / ".." / "new.wav"], [tmp_path / "new.wav"])
    with pytest.raises(OutputError, match="the --trace output is also the -o output"):
        check_outputs({"-o": tmp_path / "a.bvh", "--trace": tmp_path / "sub/../a.bvh"})
    assert check_outputs([tmp_path / "a.bvh", None, tmp_path / "b.bvh"], [data, None]) == [
        tmp_path / "a.bvh",
        tmp_path / "b.bvh",
    ]
    assert data.read_bytes() == b"speech"


def test_folders_devices_fifos_and_sockets_are_refused(tmp_path):
    os.mkfifo(tmp_path / "fifo")
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(str(tmp_path / "sock"))
    (tmp_path / "to-null").symlink_to(os.devnull)
    cases = {
        tmp_path: "a folder",
        tmp_path / "fifo": "a FIFO",
        tmp_path / "sock": "a socket",
        Path(os.devnull): "a character device",
        tmp_path / "to-null": "a character device",  # a link to a device is the device
    }
    try:
        for path, kind in cases.items():
            with pytest.raises(OutputError, match=kind):
                check_outputs({"-o": path})
    finally:
        sock.close()
    with pytest.raises(OutputError, match="standard output"):
        check_outputs({"--trace": "-"})
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)


# ----------------------------------------------------------------------------------------------
# qpg match, the cases


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["-o", "{sl}/in.wav"], ["-o output is also the SPEECH input"]),
        (["-o", "{sl}/../sl/in.wav"], ["SPEECH input"]),
        (["-o", "{sl}/in.TextGrid"], ["TRANSCRIPT input"]),
        (["-o", "{sl}/db.h5"], ["--db input"]),
        (["-o", "{sl}/out.bvh", "--trace", "{sl}/in.wav"], ["--trace output", "SPEECH input"]),
        (["-o", "{sl}/out.bvh", "--trace", "{sl}/out.bvh"], ["--trace output is also the -o"]),
        (["-o", "{sl}/out.bvh", "--render", "{sl}/in.wav"], ["--render output", "SPEECH"]),
        (["-o", "/dev/full"], ["/dev/full", "character device"]),
        (["-o", "/dev/null"], ["/dev/null", "character device"]),
        (["-o", "{sl}"], ["a folder"]),
        (["-o", "{sl}/out.bvh", "--trace", "-"], ["standard output"]),
    ],
)
def test_match_refuses_outputs_that_destroy_inputs(recording, args, words):
    sl = recording.parent
    before = snapshot(sl)
    argv = [a.format(sl=sl) for a in args]
    refused(run("match", recording, sl / "in.TextGrid", "--db", sl / "db.h5", *argv), *words)
    assert snapshot(sl) == before  # the inputs untouched, nothing new
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode) and stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_match_refuses_a_device_node_it_would_replace(recording):
    if os.geteuid() != 0:
        pytest.skip("making a device node needs root")
    node = recording.parent / "full"
    os.mknod(node, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    res = run("match", recording, "--db", recording.parent / "db.h5", "-o", node)
    refused(res, "character device")
    assert stat.S_ISCHR(os.lstat(node).st_mode)


def test_match_api_refuses_too(recording, demo_db, short_take):
    from qpg_cli.match import Matcher, match_speech

    sl = recording.parent
    with pytest.raises(OutputError, match="the BVH output is also the speech input"):
        match_speech(recording, out=sl / ".." / "sl" / "in.wav", db=sl / "db.h5")
    wav, grid = short_take
    with Matcher(demo_db) as matcher:
        with pytest.raises(OutputError, match="database input"):
            matcher.match(wav, grid, out=demo_db)
        with pytest.raises(OutputError, match="transcript input"):
            matcher.match(wav, grid, out=wav.with_suffix(".bvh"), trace=grid)
    assert not wav.with_suffix(".bvh").exists()


def test_match_to_standard_output_writes_the_same_bvh(demo_db, short_take, tmp_path):
    from qpg_cli.match import match_speech

    wav, grid = short_take
    to_file = match_speech(wav, grid, out=tmp_path / "out.bvh", db=demo_db).out
    res = run("match", wav, grid, "--db", demo_db, "-o", "-")
    assert res.exit_code == 0, res.output
    assert res.stdout_bytes == to_file.read_bytes()  # the BVH alone on stdout, byte for byte
    assert res.stderr.startswith("wrote standard output: ")  # the summary goes to stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bvh"]
    # a full disk behind stdout: one line naming standard output and the cause, no traceback
    with open("/dev/full", "wb") as full:
        res = subprocess.run(
            [*QPG, "match", wav, grid, "--db", demo_db, "-o", "-"],
            stdout=full,
            stderr=subprocess.PIPE,
        )
    err = res.stderr.decode().strip().splitlines()
    assert res.returncode == 2 and len(err) == 1, res.stderr
    assert err[0].startswith("error: standard output:") and "No space left" in err[0]


def _one_error_line(res: subprocess.CompletedProcess) -> str:
    err = res.stderr.decode() if isinstance(res.stderr, bytes) else res.stderr
    lines = err.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    return lines[0]


def test_match_refuses_a_standard_output_that_the_shell_opened_on_an_input(
    demo_db, short_take, tmp_path, recording
):
    wav, grid = (tmp_path / "in.wav", tmp_path / "in.tsv")
    wav.write_bytes(short_take[0].read_bytes())
    grid.write_bytes(short_take[1].read_bytes())
    speech = wav.read_bytes()
    # 1<> in.wav (read-write, not truncated) and >> in.wav: the BVH would go into the recording
    for mode in ("r+b", "ab"):
        with open(wav, mode) as stdout:
            res = subprocess.run(
                [*QPG, "match", wav, grid, "--db", demo_db, "-o", "-"],
                stdout=stdout,
                stderr=subprocess.PIPE,
            )
        line = _one_error_line(res)
        assert line.startswith("error: standard output: the -o output is also the SPEECH input")
        assert wav.read_bytes() == speech
    # the transcript and the database likewise, refused before the database is opened
    sl = recording.parent
    for name, what in (("in.TextGrid", "TRANSCRIPT input"), ("db.h5", "--db input")):
        before = snapshot(sl)
        with open(sl / name, "ab") as stdout:
            res = subprocess.run(
                [*QPG, "match", recording, sl / "in.TextGrid", "--db", sl / "db.h5", "-o", "-"],
                stdout=stdout,
                stderr=subprocess.PIPE,
            )
        assert what in _one_error_line(res)
        assert snapshot(sl) == before
    # a --trace that is the file standard output goes to: one would overwrite the other
    with open(tmp_path / "t.json", "wb") as stdout:
        res = subprocess.run(
            [*QPG, "match", wav, "--db", demo_db, "-o", "-", "--trace", tmp_path / "t.json"],
            stdout=stdout,
            stderr=subprocess.PIPE,
        )
    assert "the --trace output is also the -o output, standard output" in _one_error_line(res)
    # standard output on a new file (or a pipe, above) is what -o - is for
    with open(tmp_path / "new.bvh", "wb") as stdout:
        res = subprocess.run(
            [*QPG, "match", wav, grid, "--db", demo_db, "-o", "-"],
            stdout=stdout,
            stderr=subprocess.PIPE,
        )
    assert res.returncode == 0, res.stderr
    run("match", wav, grid, "--db", demo_db, "-o", tmp_path / "file.bvh")
    assert (tmp_path / "new.bvh").read_bytes() == (tmp_path / "file.bvh").read_bytes()
    assert wav.read_bytes() == speech


_LONG = "x" * 300 + ".bvh"


@pytest.mark.parametrize(
    ("args", "output"),
    [
        (["-o", f"{{sl}}/{_LONG}"], f"{{sl}}/{_LONG}"),
        (["-o", f"{{sl}}/{'d' * 300}/out.bvh"], f"{{sl}}/{'d' * 300}/out.bvh"),
        (["-o", "/proc/x.bvh"], "/proc/x.bvh"),
        (["-o", "/sys/x.bvh"], "/sys/x.bvh"),
        (["-o", "{sl}/out.bvh", "--trace", "/proc/x.json"], "/proc/x.json"),
        (["-o", "{sl}/in.TextGrid/out.bvh"], "{sl}/in.TextGrid/out.bvh"),
    ],
)
def test_match_refuses_names_no_file_can_take_in_one_line(recording, args, output):
    if not all(Path(a).parent.is_dir() for a in args if a.startswith(("/proc", "/sys"))):
        pytest.skip("no /proc or /sys here")
    sl = recording.parent
    before = snapshot(sl)
    argv = [a.format(sl=sl) for a in args]
    res = run("match", recording, "--db", sl / "db.h5", *argv)
    line = refused(res, f"error: {output.format(sl=sl)}: ")
    assert "db.h5" not in line  # before any work: the database was not even opened
    assert snapshot(sl) == before


@pytest.mark.parametrize(
    "argv",
    [
        ["render", "{d}/m.bvh", "--sheet", "/proc/x.png"],
        ["build-db", "{d}", "-o", "/proc/x.h5"],
        ["demo-corpus", "/proc/demo"],
        ["eval-summary", "{d}/results.json", "-o", "/sys/x.json"],
        ["build-db", "{d}", "-o", f"{{d}}/{_LONG}"],
    ],
)
def test_the_other_writing_commands_refuse_them_too(tmp_path, argv):
    if not (Path("/proc").is_dir() and Path("/sys").is_dir()):
        pytest.skip("no /proc or /sys here")
    (tmp_path / "m.bvh").write_text("not parsed before the outputs are checked\n")
    (tmp_path / "results.json").write_text("{}")
    before = snapshot(tmp_path)
    res = run(*[a.format(d=tmp_path) for a in argv])
    assert "cannot be written" in refused(res)
    assert snapshot(tmp_path) == before


def _limited(limit: int):
    def preexec() -> None:  # Python ignores SIGXFSZ, so a write past the limit raises EFBIG
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


def test_a_write_past_the_file_size_limit_is_one_line_and_the_old_file_survives(
    demo_db, short_take, tmp_path
):
    wav, grid = short_take
    out = tmp_path / "out.bvh"
    out.write_text("the previous BVH\n")
    res = subprocess.run(
        [*QPG, "match", wav, grid, "--db", demo_db, "-o", out],
        capture_output=True,
        text=True,
        preexec_fn=_limited(64 * 1024),
    )
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith(f"error: {out}: could not be written: File too large")
    assert "previous file is unchanged" in lines[0]
    assert out.read_text() == "the previous BVH\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bvh"]  # no temporary left


_WRITERS = """
import sys
import h5py, numpy as np, soundfile as sf
from qpg_cli.atomic import atomic_path, atomic_text
from qpg_cli.errors import OutputError

def text(tmp):
    tmp.write_text("x" * 100_000)

def hdf5(tmp):
    with h5py.File(tmp, "w") as h5:
        h5.create_dataset("a", data=np.zeros(100_000))

def wav(tmp):
    sf.write(tmp, np.zeros(100_000, dtype=np.int16), 16000, format="WAV", subtype="PCM_16")

for name, write in (("old.txt", text), ("db.h5", hdf5), ("speech.wav", wav)):
    try:
        with atomic_path(name) as tmp:
            write(tmp)
    except OutputError as exc:
        print(exc)
try:
    with atomic_text("trace.json") as fh:
        fh.write("x" * 100_000)
except OutputError as exc:
    print(exc)
"""


def test_each_kind_of_writer_reports_a_write_failure_in_one_line(tmp_path):
    # text, HDF5 (h5py hides the errno in a RuntimeError) and libsndfile ("System error")
    (tmp_path / "old.txt").write_text("old")
    res = subprocess.run(
        [sys.executable, "-c", _WRITERS],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        preexec_fn=_limited(32 * 1024),
    )
    assert res.returncode == 0 and res.stderr == "", res.stderr
    lines = res.stdout.splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["old.txt", "db.h5", "speech.wav", "trace.json"]
    assert all("could not be written: File too large (EFBIG)" in ln for ln in lines), lines
    assert "previous file is unchanged" in lines[0] and "nothing was left behind" in lines[1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.txt"]
    assert (tmp_path / "old.txt").read_text() == "old"


def test_demo_corpus_write_failure_and_a_fifo_among_its_files(tmp_path):
    root = tmp_path / "demo"
    res = subprocess.run(
        [*QPG, "demo-corpus", root, "--speakers", "1", "--takes", "1", "--seconds", "3"],
        capture_output=True,
        text=True,
        preexec_fn=_limited(16 * 1024),  # the BVH of a 3-s take is about 0.7 MB
    )
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert "could not be written: File too large" in lines[0] and "Traceback" not in res.stderr
    assert not any(p.name.endswith(".tmp") for p in root.rglob("*"))
    # a FIFO where one of its files goes: refused before any file is written
    (root / "1").mkdir(parents=True, exist_ok=True)
    for p in (root / "1").iterdir():
        p.unlink()
    os.mkfifo(root / "1" / "1_alba_0_1_1.wav")
    res = run("demo-corpus", root, "--speakers", "1", "--takes", "2", "--seconds", "3")
    refused(res, "1_alba_0_1_1.wav", "FIFO")
    assert [p.name for p in (root / "1").iterdir()] == ["1_alba_0_1_1.wav"]


# ----------------------------------------------------------------------------------------------
# all outputs or none, and no folder left by a failed run


def test_a_group_of_outputs_is_renamed_into_place_all_or_none(tmp_path):
    from qpg_cli.atomic import atomic_outputs

    old = tmp_path / "old.bvh"
    old.write_text("the previous BVH\n")
    new = tmp_path / "new" / "sub" / "t.json"
    for first in (old, tmp_path / "first.bvh"):
        with pytest.raises(OutputError, match="No space left") as err, atomic_outputs() as outputs:
            with outputs.path(first) as tmp:
                write_bvh(tmp, read_bvh(_tiny_bvh(tmp_path / "src.bvh")))
            with outputs.text(new) as fh:
                fh.write("{")
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # a full disk
        assert str(err.value).startswith(f"{new}: could not be written")
        # no output, the old file unchanged, no temporary, and the folders it made are gone
        assert sorted(p.name for p in tmp_path.iterdir()) == ["old.bvh", "src.bvh"]
        assert old.read_text() == "the previous BVH\n"
    with atomic_outputs() as outputs:
        with outputs.path(old) as tmp:
            tmp.write_text("new BVH\n")
        with outputs.text(new) as fh:
            fh.write("{}")
    assert old.read_text() == "new BVH\n" and new.read_text() == "{}"
    # where a write cannot even start (/proc takes no files): one line, nothing left
    if Path("/proc").is_dir():
        with (
            pytest.raises(OutputError, match="cannot be written") as err,
            atomic_outputs() as group,
        ):
            with group.path(tmp_path / "a.bvh") as tmp:
                tmp.write_text("a")
            with group.text("/proc/x.json") as fh:
                fh.write("{}")
        assert str(err.value).startswith("/proc/x.json: ") and "\n" not in str(err.value)
        assert not (tmp_path / "a.bvh").exists()


def test_a_match_whose_trace_fails_leaves_no_bvh(demo_db, short_take, tmp_path, monkeypatch):
    from qpg_cli import match as match_module
    from qpg_cli.match import Matcher

    wav, grid = short_take
    old = tmp_path / "old.bvh"
    old.write_text("the previous BVH\n")

    def full_disk(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with Matcher(demo_db) as matcher:
        written = matcher.match(wav, grid, out=tmp_path / "new" / "out.bvh").out.read_bytes()
        # the trace's write fails (match.py's json.dump, into the trace's temporary)
        monkeypatch.setattr(match_module, "json", SimpleNamespace(dump=full_disk))
        for out in (old, tmp_path / "fresh" / "out.bvh"):
            trace = tmp_path / "traces" / "t.json"
            with pytest.raises(OutputError, match="No space left") as err:
                matcher.match(wav, grid, out=out, trace=trace)
            assert str(err.value).startswith(f"{trace}: could not be written")
        assert old.read_text() == "the previous BVH\n"  # unchanged
        assert sorted(p.name for p in tmp_path.iterdir()) == ["new", "old.bvh"]
    assert (tmp_path / "new" / "out.bvh").read_bytes() == written  # made its folder when written


def test_refused_runs_leave_no_empty_folder(demo_corpus, demo_db, tmp_path):
    gt, pred, bad, empty = (tmp_path / n for n in ("gt", "pred", "bad", "empty"))
    for folder in (gt, pred, bad, empty):
        folder.mkdir()
    (take,) = sorted(demo_corpus.glob("*/*_0_1_1.bvh"))
    (gt / "a.bvh").write_bytes(take.read_bytes())
    (pred / "b.bvh").write_bytes(take.read_bytes())  # no a.bvh: a missing prediction
    (bad / "a.bvh").write_text("not a BVH\n")
    (tmp_path / "in.wav").write_bytes(b"RIFF")  # never read: the speaker is refused first
    before = snapshot(tmp_path)
    for argv, words in (
        (["score", empty, pred, "-o", tmp_path / "res" / "1"], "holds no .bvh"),
        (["score", gt, pred, "-o", tmp_path / "res" / "2"], "lacks 1 of the reference"),
        (["score", gt, bad, "-o", tmp_path / "res" / "3"], "not a BVH"),
        (["match-many", tmp_path / "in.wav", "-d", tmp_path / "out", "--speaker", "99"], "99"),
        (["build-db", empty, "-o", tmp_path / "db" / "x.h5"], "empty"),
        (["render", tmp_path / "in.wav", "--sheet", tmp_path / "r" / "x.png"], "in.wav"),
    ):
        extra = ["--db", demo_db] if argv[0] == "match-many" else []
        refused(run(*argv, *extra), words)
        assert snapshot(tmp_path) == before, argv


# ----------------------------------------------------------------------------------------------
# the other writing commands


def test_match_many_refuses_to_overwrite_a_recording_or_a_transcript(recording):
    sl = recording.parent
    (sl / "in.TextGrid").unlink()  # the first transcript looked for: then in.json is the one
    (sl / "in.json").write_text('{"transcript": "so", "words": []}')
    before = snapshot(sl)
    # --traces into the recordings' folder writes in.trace.json, never in.json (the recording's
    # gentle transcript): the outputs pass their check and the run goes on to the database
    res = run("match-many", recording, "-d", sl, "--traces", "--db", sl / "db.h5")
    assert "is also" not in refused(res, "db.h5")
    assert snapshot(sl) == before
    # a "recording" named x.bvh would be replaced by its own output OUT_DIR/x.bvh
    (sl / "x.bvh").write_bytes(b"RIFF")
    before = snapshot(sl)
    refused(run("match-many", sl / "x.bvh", "-d", sl, "--db", sl / "db.h5"), "x.bvh", "input")
    assert snapshot(sl) == before


def test_render_refuses_its_inputs_and_one_name_for_two_outputs(tmp_path, recording):
    motion = tmp_path / "m.bvh"
    motion.write_text("not even parsed\n")
    (tmp_path / "link.png").symlink_to(motion)
    before = snapshot(tmp_path)
    refused(run("render", motion, "--sheet", tmp_path / "link.png"), "--sheet", "MOTION")
    refused(
        run("render", motion, "-o", tmp_path / "v.mp4", "--audio", tmp_path / "v.mp4"), "--audio"
    )
    res = run("render", motion, "-o", tmp_path / "v.gif", "--sheet", tmp_path / "v.gif")
    refused(res, "the --sheet output is also the -o output")
    assert snapshot(tmp_path) == before


def test_build_db_refuses_a_corpus_file_and_a_device(tmp_path):
    from qpg_cli.demo_corpus import write_demo_corpus

    corpus = tmp_path / "corpus"
    write_demo_corpus(corpus, speakers=1, takes=4, seconds=3.0, seed=0)
    before = snapshot(corpus)
    target = corpus / "1" / "1_alba_0_1_1.wav"
    res = run("build-db", corpus, "--preset", "tiny", "-o", target)
    refused(res, "corpus input")
    refused(run("build-db", corpus, "--preset", "tiny", "-o", "/dev/null"), "character device")
    assert snapshot(corpus) == before


def test_eval_commands_refuse_outputs_that_are_their_inputs(demo_corpus, demo_db, tmp_path):
    from qpg_cli import evaluate as ev

    # OUT/gt is a link to the corpus's speaker folder: gt's wav would replace the corpus wav
    out = tmp_path / "out"
    out.mkdir()
    (out / "gt").symlink_to(demo_corpus / "1", target_is_directory=True)
    plan = ev.plan_evaluation(demo_db, demo_corpus, systems=["full"], out_dir=out)
    ev.write_plan(plan)
    before = snapshot(demo_corpus)
    res = run("eval-take", plan.path, "gt", "1_alba_0_1_1")
    refused(res, "1_alba_0_1_1", "corpus input")
    assert snapshot(demo_corpus) == before
    # a plan file that is the database
    out2 = tmp_path / "out2"
    out2.mkdir()
    (out2 / "plan.json").symlink_to(demo_db)
    size = demo_db.stat().st_size
    res = run("eval-plan", demo_db, demo_corpus, "--systems", "full", "-d", out2)
    refused(res, "plan.json", "database input")
    assert demo_db.stat().st_size == size


def test_score_and_summary_refuse_to_overwrite_what_they_read(tmp_path):
    gt, pred = tmp_path / "gt", tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    (gt / "a.bvh").write_text("reference\n")
    (pred / "a.bvh").write_text("prediction\n")
    before = snapshot(tmp_path)
    res = run("score", gt, pred, "-o", tmp_path, "--extractor", gt / "a.bvh")
    refused(res, "--extractor output is also the GT_DIR input")
    os.link(pred / "a.bvh", tmp_path / "results.md")  # a hard link: same inode
    before = snapshot(tmp_path)
    refused(run("score", gt, pred, "-o", tmp_path), "results.md", "PRED_DIR input")
    assert snapshot(tmp_path) == before
    runs = tmp_path / "run0"
    runs.mkdir()
    (runs / "results.json").write_text(json.dumps({"systems": {}}))
    res = run("eval-summary", runs, "-o", runs / "results.json")
    refused(res, "RESULTS input")
    assert json.loads((runs / "results.json").read_text()) == {"systems": {}}


# ----------------------------------------------------------------------------------------------
# temporary files


_WRITER = """
import os, signal, sys
from qpg_cli.atomic import atomic_path
with atomic_path(sys.argv[1]) as tmp:
    tmp.write_bytes(b"half a file")
    print(os.getpid(), tmp, flush=True)
    os.kill(os.getpid(), signal.SIGKILL)  # killed mid-write, before the rename
"""


def test_a_killed_writers_temporary_is_removed_by_the_next_write(tmp_path):
    out = tmp_path / "out.bvh"
    res = subprocess.run([sys.executable, "-c", _WRITER, out], capture_output=True, text=True)
    assert res.returncode == -signal.SIGKILL
    pid, name = res.stdout.split(maxsplit=1)
    stale = Path(name.strip())
    assert stale.exists() and not out.exists()
    assert stale.name.startswith(f".out.bvh.qpg-{pid}-")  # recognisable: output, qpg, writer
    # a live writer's temporary (a running process's pid) is left alone
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = stale.with_name(stale.name.replace(f"qpg-{pid}-", f"qpg-{sleeper.pid}-"))
        live.write_bytes(b"being written")
        motion = read_bvh(_tiny_bvh(tmp_path / "src.bvh"))
        write_bvh(out, motion)
        assert not stale.exists() and live.exists()
        assert read_bvh(out).values.shape == motion.values.shape
    finally:
        sleeper.kill()
        sleeper.wait()
    assert remove_stale_temporaries(out) == [live]  # its writer is gone now


def test_atomic_path_never_renames_over_a_special_file(tmp_path):
    out = tmp_path / "out.txt"
    with pytest.raises(OutputError, match="FIFO"), atomic_path(out) as tmp:
        tmp.write_text("done")
        os.mkfifo(out)  # appeared while the file was written
    assert stat.S_ISFIFO(os.lstat(out).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def _tiny_bvh(path: Path) -> Path:
    path.write_text(
        "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xposition Yposition Zposition\n"
        "  End Site\n  {\n    OFFSET 0 1 0\n  }\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n"
        "0 0 0\n1 1 1\n"
    )
    return path


def test_a_long_output_name_gets_a_temporary_the_file_system_takes(tmp_path):
    out = tmp_path / ("y" * 240 + ".bvh")  # a valid name: its temporary must fit NAME_MAX too
    with atomic_path(out) as tmp:
        assert len(tmp.name) <= 255 and tmp.parent == tmp_path
        stale = tmp.with_name(tmp.name.replace(f"qpg-{os.getpid()}-", "qpg-999999999-"))
        stale.write_text("left by a killed writer")
        tmp.write_text("done")
    assert out.read_text() == "done"
    assert remove_stale_temporaries(out) == [stale]  # its temporaries are still recognised
