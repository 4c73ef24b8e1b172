"""``qpg build-db`` against failures, kills and a second build: what it leaves and what resumes.

A build that fails before any stage finished leaves nothing; a second build of the same database
is refused while the first runs; a build killed (SIGKILL) or interrupted (SIGINT) after a stage
finished, or inside a training, resumes to the very bytes of an uninterrupted build; so does one
whose write of a scratch file, a checkpoint or the database met the file size limit.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from click.testing import CliRunner

from qpg_cli.build import api as build_api
from qpg_cli.build import build_database
from qpg_cli.build import stages as build_stages
from qpg_cli.cli import main
from qpg_cli.demo_corpus import write_demo_corpus

#: The settings of every build here: quick, and the same for the reference and the resumed ones.
SETTINGS = ["--preset", "tiny", "--epochs", "1"]
#: Bounded waits (s): a build of the small corpus takes 10-40 s on 2 busy cores.
WAIT = 300


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three 8-s takes (train, val, test), as in test_build.py."""
    root = tmp_path_factory.mktemp("safety") / "small"
    write_demo_corpus(root, speakers=1, takes=3, seconds=8.0, seed=3)
    return root


@pytest.fixture(scope="module")
def reference(small_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The bytes of an uninterrupted build with :data:`SETTINGS`."""
    out = tmp_path_factory.mktemp("reference") / "db.h5"
    build_database(small_corpus, out=out, preset="tiny", epochs=1, progress=False)
    return out.read_bytes()


#: Settings of the builds interrupted inside the VQ-VAE training: enough epochs to land in it.
EPOCHS = 20
LONG = ["--preset", "tiny", "--epochs", str(EPOCHS)]


@pytest.fixture(scope="module")
def reference_long(small_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The bytes of an uninterrupted build with :data:`LONG`."""
    out = tmp_path_factory.mktemp("reference-long") / "db.h5"
    build_database(small_corpus, out=out, preset="tiny", epochs=EPOCHS, progress=False)
    return out.read_bytes()


def _command(corpus: Path, out: Path, *extra: str) -> list[str]:
    script = "from qpg_cli.cli import main; main()"
    return [sys.executable, "-c", script, "build-db", str(corpus), "-o", str(out), *extra]


@pytest.fixture
def spawn() -> Iterator:
    """Start ``qpg`` processes (output to a file), each in a process group of its own: at the
    end of the test the whole group is killed, with any feature workers that a killed build
    left running."""
    started: list[subprocess.Popen] = []

    def start(args: list[str], log: Path) -> subprocess.Popen:
        with open(log, "w") as fh:
            proc = subprocess.Popen(
                args, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True
            )
        started.append(proc)
        return proc

    try:
        yield start
    finally:
        for proc in started:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)


def _wait_for(condition, proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + WAIT
    while not condition():
        assert proc.poll() is None, f"the build ended (rc {proc.returncode}) before {what}"
        assert time.monotonic() < deadline, f"no {what} after {WAIT} s"
        time.sleep(0.02)


def _error_line(output: str) -> str:
    """The error of a command's output: its last line, and the only one that is an error (the
    stage lines and warnings, such as a one-frame take's, come before it)."""
    lines = output.splitlines()
    assert lines and lines[-1].startswith("error: "), output
    assert not any(line.startswith("error") for line in lines[:-1]), output
    return lines[-1]


def _leftovers(folder: Path, out: Path) -> list[str]:
    """Everything in ``folder`` besides the corpus: scratch folder, lock, temporaries."""
    return sorted(p.name for p in folder.iterdir() if p.name != out.name)


def _one_take_broken(corpus: Path, dest: Path, how: str) -> Path:
    """A copy of ``corpus`` whose first BVH has one frame, or a NaN in its motion."""
    shutil.copytree(corpus, dest)
    bvh = sorted(dest.glob("*/*.bvh"))[0]
    head, motion = bvh.read_text().split("MOTION\n")
    lines = motion.splitlines()
    frames = lines[2:]
    if how == "one-frame":
        frames = frames[:1]
    else:
        values = frames[100].split()
        values[7] = "nan"
        frames[100] = " ".join(values)
    bvh.write_text(f"{head}MOTION\nFrames: {len(frames)}\n{lines[1]}\n" + "\n".join(frames) + "\n")
    return dest


@pytest.mark.parametrize("how", ["one-frame", "nan"])
def test_a_corpus_error_leaves_no_scratch_behind(tmp_path, small_corpus, how):
    corpus = _one_take_broken(small_corpus, tmp_path / "corpus", how)
    out_dir = tmp_path / "db"
    out_dir.mkdir()
    out = out_dir / "db.h5"
    result = CliRunner().invoke(main, ["build-db", str(corpus), "-o", str(out), *SETTINGS])
    assert result.exit_code == 2, result.output
    assert "--resume" not in _error_line(result.output)
    assert not out.exists()
    assert _leftovers(out_dir, out) == []  # no db.h5.partial, no db.h5.lock, no temporary


def test_a_link_named_like_the_lock_file_is_not_followed(tmp_path, small_corpus):
    # the lock file is truncated when taken and removed when the build ends: through a link
    # that would destroy the file it points to
    victim = tmp_path / "notes.txt"
    victim.write_text("keep me\n")
    out = tmp_path / "db.h5"
    (tmp_path / "db.h5.lock").symlink_to(victim)
    result = CliRunner().invoke(main, ["build-db", str(small_corpus), "-o", str(out), *SETTINGS])
    assert result.exit_code == 2, result.output
    assert "lock file db.h5.lock" in _error_line(result.output)
    assert victim.read_text() == "keep me\n"
    assert not out.exists()


def test_an_error_after_a_finished_stage_keeps_it_and_says_so(tmp_path, small_corpus):
    """Takes of 3 s pass the features stage but are too short for the VQ-VAE: the features are
    kept, and the one error line says where and that --resume reuses them."""
    corpus = tmp_path / "short"
    write_demo_corpus(corpus, speakers=1, takes=3, seconds=3.0, seed=3)
    out = tmp_path / "db.h5"
    result = CliRunner().invoke(main, ["build-db", str(corpus), "-o", str(out), *SETTINGS])
    assert result.exit_code == 2, result.output
    error = _error_line(result.output)
    assert "4 s long" in error
    scratch = out.with_name("db.h5.partial")
    assert f"{scratch} keeps the finished stage features" in error and "--resume" in error
    assert sorted(p.name for p in scratch.iterdir()) == ["config.json", "features.h5"]
    assert not out.with_name("db.h5.lock").exists()


def test_a_second_build_of_the_same_database_is_refused_in_one_line(tmp_path, small_corpus, spawn):
    out = tmp_path / "db.h5"
    lock = tmp_path / "db.h5.lock"
    # many epochs: the first build is still training when the second one starts
    first = spawn(
        _command(small_corpus, out, "--preset", "tiny", "--epochs", "500"), tmp_path / "log"
    )

    def holds_lock() -> bool:
        return lock.exists() and lock.read_text().strip() == str(first.pid)

    started = tmp_path / "db.h5.partial" / "config.json"  # written just after the lock
    _wait_for(lambda: holds_lock() and started.exists(), first, "lock taken by the first build")
    config = started.read_bytes()
    result = CliRunner().invoke(main, ["build-db", str(small_corpus), "-o", str(out), *SETTINGS])
    assert result.exit_code == 2, result.output
    assert result.output.count("\n") == 1  # nothing else: it stops before any stage
    error = _error_line(result.output)
    assert error.startswith(f"error: {out}: another build is writing this database")
    assert f"process {first.pid}" in error
    # the refused build touched nothing of the first one's
    assert first.poll() is None and holds_lock()
    assert started.read_bytes() == config


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "SIGINT"])
def test_a_killed_build_resumes_to_the_bytes_of_an_uninterrupted_one(
    tmp_path, small_corpus, reference, spawn, sig
):
    out = tmp_path / "db.h5"
    scratch = tmp_path / "db.h5.partial"
    build = spawn(_command(small_corpus, out, *SETTINGS), tmp_path / "log")
    # two stages finished: the kill lands in a later stage (phase, audio or text)
    _wait_for(lambda: (scratch / "vqvae.h5").exists(), build, "finished vqvae stage")
    os.kill(build.pid, sig)
    rc = build.wait(timeout=WAIT)
    log = (tmp_path / "log").read_text()
    assert not out.exists(), log
    if sig == signal.SIGKILL:
        assert rc == -signal.SIGKILL
    else:
        assert rc == 130 and "interrupted" in log
        assert f"{scratch} keeps the finished stages features, vqvae" in log
        assert "--resume" in log
    assert {"config.json", "features.h5", "vqvae.h5"} <= {p.name for p in scratch.iterdir()}
    resumed = subprocess.run(
        _command(small_corpus, out, *SETTINGS, "--resume"),
        capture_output=True,
        text=True,
        timeout=WAIT,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "features reused" in resumed.stderr and "vqvae    reused" in resumed.stderr
    assert out.read_bytes() == reference
    assert _leftovers(tmp_path, out) == ["log"]  # the scratch folder and the lock are gone


def test_ctrl_c_in_the_features_stage_keeps_its_finished_takes(
    tmp_path, small_corpus, reference, monkeypatch
):
    """An interruption while the takes' features are computed keeps those already done (a
    full corpus takes many minutes there); --resume computes only the others."""
    out = tmp_path / "db.h5"
    done: list[str] = []
    features = build_stages._take_features

    def interrupted_at_the_third(job):
        if len(done) == 2:
            raise KeyboardInterrupt  # what Ctrl-C raises in the build
        done.append(job[0].stem)
        return features(job)

    monkeypatch.setattr(build_stages, "_take_features", interrupted_at_the_third)
    notes: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        build_database(
            small_corpus,
            out=out,
            preset="tiny",
            epochs=1,
            progress=False,
            workers=1,
            warn=notes.append,
        )
    scratch = tmp_path / "db.h5.partial"
    assert notes == [
        f"{scratch} keeps the features of 2 takes: the same command with --resume continues"
    ]
    assert sorted(p.name for p in scratch.iterdir()) == ["config.json", "features.unfinished.h5"]
    again: list[str] = []
    monkeypatch.setattr(
        build_stages, "_take_features", lambda job: again.append(job[0].stem) or features(job)
    )
    build_database(
        small_corpus, out=out, preset="tiny", epochs=1, progress=False, workers=1, resume=True
    )
    assert len(again) == 1 and again[0] not in done
    assert out.read_bytes() == reference
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.h5"]


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux's /proc")
def test_a_build_killed_in_the_features_stage_does_not_lock_out_the_next(tmp_path, spawn):
    """Its feature workers outlive a SIGKILL (they wait for work that never comes) and were
    forked with the lock's file descriptor: they must not hold the lock."""
    corpus = tmp_path / "corpus"
    write_demo_corpus(corpus, speakers=1, takes=6, seconds=30.0, seed=5)
    out = tmp_path / "db.h5"
    build = spawn(_command(corpus, out, *SETTINGS), tmp_path / "log")
    writing = tmp_path / "db.h5.partial" / "features.writing.h5"
    # (the stage's file first: before it, the children may be short-lived helpers of imports)
    _wait_for(lambda: writing.exists() and bool(_children(build.pid)), build, "feature workers")
    workers = _children(build.pid)
    os.kill(build.pid, signal.SIGKILL)  # the build only: its workers stay (spawn ends them)
    build.wait(timeout=60)
    assert any(Path(f"/proc/{pid}").exists() for pid in workers)
    fd = os.open(tmp_path / "db.h5.lock", os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if anyone still holds it
    finally:
        os.close(fd)


def test_ctrl_c_in_the_vqvae_training_resumes_from_its_last_epoch(
    tmp_path, small_corpus, reference_long, monkeypatch
):
    """A real SIGINT in the second epoch: the build stops after that step, keeps epoch 1's
    checkpoint (model, optimiser, generators), and --resume trains from epoch 2 on, to the
    bytes of an uninterrupted build."""
    out = tmp_path / "db.h5"
    epochs_run: list[int] = []
    interrupted: list[int] = []
    step = build_stages._TrainingBar.__call__

    def sigint_in_epoch_2(bar, epoch, step_, n_steps):
        if bar.label == "vq-vae":
            if step_ == 1:
                epochs_run.append(epoch)
            if epoch == 2 and step_ == 1 and not interrupted:
                interrupted.append(epoch)
                signal.raise_signal(signal.SIGINT)  # Ctrl-C: handled at the next safe point
        step(bar, epoch, step_, n_steps)

    monkeypatch.setattr(build_stages._TrainingBar, "__call__", sigint_in_epoch_2)
    notes: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        build_database(
            small_corpus, out=out, preset="tiny", epochs=EPOCHS, progress=False, warn=notes.append
        )
    scratch = tmp_path / "db.h5.partial"
    assert notes == [
        f"{scratch} keeps the finished stage features and the VQ-VAE training up to epoch 1 of "
        f"{EPOCHS}: the same command with --resume continues"
    ]
    assert sorted(p.name for p in scratch.iterdir()) == [
        "config.json",
        "features.h5",
        "vqvae.checkpoint.h5",
    ]
    assert epochs_run == [1, 2]
    epochs_run.clear()
    build_database(small_corpus, out=out, preset="tiny", epochs=EPOCHS, progress=False, resume=True)
    assert epochs_run == list(range(2, EPOCHS + 1))
    assert out.read_bytes() == reference_long
    assert sorted(p.name for p in tmp_path.iterdir()) == ["db.h5"]


def test_a_build_killed_inside_the_vqvae_training_resumes_to_the_same_bytes(
    tmp_path, small_corpus, reference_long, spawn
):
    out = tmp_path / "db.h5"
    scratch = tmp_path / "db.h5.partial"
    build = spawn(_command(small_corpus, out, *LONG), tmp_path / "log")
    checkpoint = scratch / "vqvae.checkpoint.h5"  # written after each epoch, replaced atomically
    _wait_for(checkpoint.exists, build, "VQ-VAE checkpoint")
    os.kill(build.pid, signal.SIGKILL)
    assert build.wait(timeout=WAIT) == -signal.SIGKILL
    assert not (scratch / "vqvae.h5").exists()  # killed inside the stage
    resumed = subprocess.run(
        _command(small_corpus, out, *LONG, "--resume"),
        capture_output=True,
        text=True,
        timeout=WAIT,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert "vq-vae   continues its training after epoch" in resumed.stderr
    assert out.read_bytes() == reference_long
    assert _leftovers(tmp_path, out) == ["log"]


# A write that meets the file size limit (ulimit -f) ---------------------------------------------
# The small corpus's files: features.h5 0.8 MB, the VQ-VAE's checkpoint 2.0 MB, the phase
# autoencoder's 4.4 MB, the database 2.1 MB (HDF5 2.0).


def _size_limit(limit: int):
    def preexec() -> None:
        # a write past the limit then fails with EFBIG instead of killing the process (Python
        # ignores SIGXFSZ anyway; the feature workers inherit both)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return preexec


def _build(corpus: Path, out: Path, *extra: str, limit: int | None = None):
    return subprocess.run(
        _command(corpus, out, *SETTINGS, *extra),
        capture_output=True,
        text=True,
        timeout=WAIT,
        preexec_fn=None if limit is None else _size_limit(limit),
    )


def _refused_for_the_limit(res: subprocess.CompletedProcess, out: Path, kept: str) -> str:
    """The one error line of a build stopped by the size limit (no traceback, no crash of HDF5's
    freed objects), saying what ``--resume`` keeps."""
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr and "Exception ignored" not in res.stderr, res.stderr
    error = _error_line(res.stderr)
    assert error.startswith(f"error: {out}: could not be written: File too large (EFBIG); ")
    assert "(the file size limit (ulimit -f) is below the output's size: raise it; " in error
    assert error.endswith(f"{kept})")
    return error


@pytest.mark.parametrize(
    ("limit", "kept", "files"),
    [
        (400_000, "no stage had finished: --resume has nothing to continue", None),
        (
            1_500_000,
            "keeps the finished stage features: the same command with --resume continues",
            ["config.json", "features.h5"],
        ),
    ],
    ids=["features", "vqvae-checkpoint"],
)
def test_a_scratch_write_past_the_file_size_limit_is_one_line_and_resumes(
    tmp_path, small_corpus, reference, limit, kept, files
):
    """The features stage's file, then the VQ-VAE's first checkpoint, outgrow the limit: one line
    (naming the database, as any output's failed write does), no temporary left, and the
    finished stages kept; --resume without the limit ends with the uninterrupted build's bytes."""
    out = tmp_path / "db.h5"
    error = _refused_for_the_limit(_build(small_corpus, out, limit=limit), out, kept)
    assert "nothing was left behind" in error and not out.exists()
    scratch = out.with_name("db.h5.partial")
    if files is None:
        assert _leftovers(tmp_path, out) == []
        return
    assert f"{scratch} {kept}" in error
    assert _leftovers(tmp_path, out) == ["db.h5.partial"]  # the lock is gone
    assert sorted(p.name for p in scratch.iterdir()) == files  # no .tmp, no half stage
    res = _build(small_corpus, out, "--resume")
    assert res.returncode == 0, res.stderr
    assert "features reused from the unfinished build" in res.stderr
    assert out.read_bytes() == reference
    assert _leftovers(tmp_path, out) == []


def test_a_database_past_the_file_size_limit_is_one_line_and_the_old_one_survives(
    tmp_path, small_corpus, reference, monkeypatch
):
    """Every stage finished (as a Ctrl-C just before the final write leaves them), an older
    database in place: the final write outgrows the limit, the old file is unchanged, every
    stage kept, and --resume without the limit writes only the database."""
    out = tmp_path / "db.h5"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(build_api, "write_final", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build_database(small_corpus, out=out, preset="tiny", epochs=1, progress=False)
    monkeypatch.undo()
    out.write_bytes(b"the previous database")
    scratch = out.with_name("db.h5.partial")
    stages = "features, vqvae, phase, audio, text"
    kept = f"{scratch} keeps the finished stages {stages}: the same command with --resume continues"
    res = _build(small_corpus, out, "--resume", limit=1_500_000)
    error = _refused_for_the_limit(res, out, kept)
    assert "the previous file is unchanged" in error
    assert out.read_bytes() == b"the previous database"
    assert _leftovers(tmp_path, out) == ["db.h5.partial"]  # no temporary of the database
    res = _build(small_corpus, out, "--resume")
    assert res.returncode == 0, res.stderr
    assert res.stderr.count("reused from the unfinished build") == 5
    assert out.read_bytes() == reference
    assert _leftovers(tmp_path, out) == []
