"""``qpg match --decode vqvae|frames|hybrid``: what the stored motion and each decode mode give.

On the session's small database: every joint the corpus moves comes out moving, one contiguous
run of database positions plays back the corpus's own frames, transitions neither pop nor
jerk more than the corpus itself, every clip starts and ends as smoothly as its middle, and the
output's length, frame rate, bytes and trace hold for every mode.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import soundfile as sf
from click.testing import CliRunner

from qpg_cli.bvh import read_bvh
from qpg_cli.cli import main
from qpg_cli.constants import CODE_SECONDS, FEATURE_FPS
from qpg_cli.database import SCHEMA_VERSION, ScatteredRows, open_database
from qpg_cli.decode import EDGE_SECONDS, decode_motion
from qpg_cli.errors import DatabaseError
from qpg_cli.features import UPPER_BODY_JOINTS, joint_positions, local_rotations
from qpg_cli.match import Matcher
from qpg_cli.options import DEFAULT_DECODE, DecodeMode, MatchOptions
from qpg_cli.rotations import rotation_angle

#: A joint moves when one of its rotation channels has a standard deviation over this (°).
MOVING_STD = 0.01
#: Every ``--decode`` mode, by name.
DECODE_MODES = [m.value for m in DecodeMode]


def invoke(*args: object):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture(scope="module")
def held_out(demo_db: Path, demo_corpus: Path) -> Path:
    """The test take's recording (its .TextGrid and .bvh beside it)."""
    with open_database(demo_db) as db:
        stem = next(t.stem for t in db.takes if t.split == "test")
    return next(demo_corpus.rglob(f"{stem}.wav"))


@pytest.fixture(scope="module")
def silence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("silence") / "silence.wav"
    sf.write(path, np.zeros(5 * 16000, dtype=np.float32), 16000)
    return path


def _rotation_std(values: np.ndarray, skeleton) -> dict[str, float]:
    """Largest standard deviation of each non-root joint's rotation channels."""
    return {
        j.name: float(values[:, skeleton.rotation_columns(j.name)].std(axis=0).max())
        for j in skeleton.joints
        if j.parent >= 0 and j.rotation_order
    }


@pytest.fixture(scope="module")
def corpus_moving(demo_db: Path, demo_corpus: Path) -> set[str]:
    """The joints the training takes move (read from the corpus files, at 60 fps)."""
    with open_database(demo_db) as db:
        stems = [t.stem for t in db.takes if t.split == "train"]
    motions = [read_bvh(next(demo_corpus.rglob(f"{stem}.bvh"))) for stem in stems]
    values = np.concatenate([m.values[::2] for m in motions]).astype(np.float64)
    std = _rotation_std(values, motions[0].skeleton)
    return {name for name, s in std.items() if s > MOVING_STD}


@pytest.fixture(scope="module")
def outputs(demo_db: Path, held_out: Path, silence: Path, tmp_path_factory) -> dict:
    """(input, mode) → (BVH, trace) of one Matcher: the held-out take with its transcript,
    and 5 s of silence."""
    folder = tmp_path_factory.mktemp("decode-modes")
    done = {}
    with Matcher(demo_db) as matcher:
        for name, speech, words in (
            ("held-out", held_out, held_out.with_suffix(".TextGrid")),
            ("silence", silence, None),
        ):
            for mode in DECODE_MODES:
                out, trace = folder / f"{name}-{mode}.bvh", folder / f"{name}-{mode}.json"
                matcher.match(
                    speech, words, out=out, trace=trace, options=MatchOptions(decode=mode)
                )
                done[name, mode] = (out, trace)
    return done


def test_the_database_stores_the_corpus_frames_of_every_moving_joint(
    demo_db, demo_corpus, corpus_moving
):
    with open_database(demo_db) as db:
        assert set(db.motion_joints) == corpus_moving
        skeleton = db.template.skeleton
        order = [j.name for j in skeleton.joints]
        assert db.motion_joints == sorted(db.motion_joints, key=order.index)
        take = next(t for t in db.takes if t.split == "train" and t.db_start > 0)
        rows = db.motion_frames(8 * take.db_start, 8 * take.db_start + 8 * take.n_codes)
        corpus = read_bvh(next(demo_corpus.rglob(f"{take.stem}.bvh")))
        # every second frame of the 120 fps take, the channels as read, bit for bit
        expected = corpus.values[::2][: len(rows)][:, db.motion_channels]
        assert rows.dtype == np.float32 and np.array_equal(rows, expected)
    result = invoke("info", demo_db)
    assert result.exit_code == 0, result.output
    line = next(x for x in result.output.splitlines() if x.startswith("motion"))
    assert f"{len(corpus_moving)} moving joints" in line and "MB per hour of motion" in line


@pytest.mark.parametrize("mode", ["frames", "hybrid"])
def test_frames_and_hybrid_move_every_joint_the_corpus_moves(outputs, corpus_moving, mode):
    motion = read_bvh(outputs["held-out", mode][0])
    std = _rotation_std(motion.values.astype(np.float64), motion.skeleton)
    still = sorted(name for name in corpus_moving if std[name] <= MOVING_STD)
    assert not still, f"{mode} leaves {still} at rest"


def test_vqvae_moves_only_its_fifteen_joints(outputs, corpus_moving):
    motion = read_bvh(outputs["held-out", "vqvae"][0])
    std = _rotation_std(motion.values.astype(np.float64), motion.skeleton)
    assert all(std[name] == 0 for name in std if name not in UPPER_BODY_JOINTS)
    assert all(std[name] > MOVING_STD for name in corpus_moving & set(UPPER_BODY_JOINTS))


def _contiguous_run(db, codes: int) -> tuple[np.ndarray, int]:
    """Positions of consecutive steps through one training take, and its first frame."""
    take = next(t for t in db.takes if t.split == "train" and t.n_codes >= codes + 8)
    first = take.db_start + 3  # not at the take's start
    return first + 4 * np.arange(codes // 4), 8 * first


def test_frames_of_one_contiguous_run_are_the_takes_own_frames(demo_db):
    with open_database(demo_db) as db:
        positions, row = _contiguous_run(db, 60)
        n = 8 * 60 - 5  # a partial last step
        codes = db.codes[positions[0] : positions[0] + 60]
        exact = decode_motion(
            db,
            codes,
            duration=n / FEATURE_FPS,
            mode="frames",
            positions=positions,
            ease_edges=False,
        )
        stored = db.motion_frames(row, row + n)
        assert np.array_equal(exact.values[:, db.motion_channels], stored)
        others = np.setdiff1d(np.arange(exact.values.shape[1]), db.motion_channels)
        rest = db.template.values[0].copy()
        rest[db.template.skeleton.channel_columns("Hips")] = 0.0
        assert np.array_equal(exact.values[:, others], np.tile(rest[others], (n, 1)))
        # as matched: eased in and out at the ends, the stored frames in between
        eased = decode_motion(
            db, codes, duration=n / FEATURE_FPS, mode="frames", positions=positions
        )
        edge = int(EDGE_SECONDS * FEATURE_FPS)
        inside = slice(edge, n - edge)
        assert np.array_equal(eased.values[inside], exact.values[inside])
        assert not np.array_equal(eased.values[:edge], exact.values[:edge])


def _positions(motion, joints: list[str]) -> np.ndarray:
    return joint_positions(motion, joints=joints, fps=FEATURE_FPS)


def _jerk(positions: np.ndarray) -> np.ndarray:
    """Per-frame jerk of every joint (cm/s³), sample i spanning frames i .. i+3."""
    return np.linalg.norm(np.diff(positions, n=3, axis=0), axis=-1) * FEATURE_FPS**3


def test_transitions_are_continuous_in_position_and_velocity(outputs, demo_db, held_out):
    """At every switch the output jerks no more than the corpus itself (its own 99th
    percentile, on the held-out take); the same frames joined without inertialization do."""
    out, trace = outputs["held-out", "frames"]
    motion = read_bvh(out)
    steps = json.loads(trace.read_text())["steps"]
    switches = [round(s["switch"] * FEATURE_FPS) for s in steps if s["switch"] is not None]
    assert len(switches) > 10
    with open_database(demo_db) as db:
        joints = db.motion_joints
        gt = read_bvh(held_out.with_suffix(".bvh"))
        bound = np.percentile(_jerk(_positions(gt, joints)), 99)
        near = np.unique(np.concatenate([np.arange(f - 5, f + 2) for f in switches]))
        near = near[(near >= 0) & (near < motion.num_frames - 3)]
        jerk = _jerk(_positions(motion, joints))
        assert np.percentile(jerk[near], 99) <= bound
        # the control: the stored frames of the same steps one after another
        rows = np.concatenate([8 * s_pos + np.arange(32) for s_pos in _step_positions(db, steps)])
        raw = motion.values.copy()
        raw[:, db.motion_channels] = db.motion_frames(0, 8 * len(db.codes))[rows[: len(raw)]]
        seams = np.arange(32, len(raw), 32)
        raw_jerk = _jerk(_positions(motion.with_values(raw), joints))
        assert np.percentile(raw_jerk[np.concatenate([seams - 2, seams - 1])], 99) > bound


def _step_positions(db, steps: list[dict]) -> list[int]:
    """Each step's database position, from its take and time in the trace."""
    index = {t.stem: t for t in db.takes}
    return [index[s["take"]].db_start + round(s["take_time"] / CODE_SECONDS) for s in steps]


def _steps(values: np.ndarray, motion) -> tuple[np.ndarray, np.ndarray]:
    """Per frame step: the largest channel change (°) and the largest joint rotation (°)."""
    channel = np.abs(np.diff(values.astype(np.float64), axis=0)).max(axis=1)
    rotations = local_rotations(motion)
    rotation = rotation_angle(rotations[1:], rotations[:-1]).max(axis=1)
    return channel, rotation


@pytest.mark.parametrize("mode", DECODE_MODES)
@pytest.mark.parametrize("name", ["held-out", "silence"])
def test_every_mode_starts_and_ends_as_smoothly_as_its_middle(outputs, name, mode):
    """The first and last five frame steps are no larger than 1.2× the 99th percentile of the
    steps in between, as channel changes and as joint rotations (the Euler channels of a
    joint near gimbal lock can swing where the rotation hardly moves)."""
    motion = read_bvh(outputs[name, mode][0])
    for steps in _steps(motion.values, motion):
        limit = 1.2 * np.percentile(steps[5:-5], 99)
        assert steps[:5].max() <= limit and steps[-5:].max() <= limit


@pytest.fixture(scope="module")
def again(demo_db: Path, held_out: Path, silence: Path, tmp_path_factory) -> dict:
    """mode → (the held-out take matched again by a fresh Matcher, the silence at 24 fps)."""
    folder = tmp_path_factory.mktemp("decode-again")
    done = {}
    words = held_out.with_suffix(".TextGrid")
    with Matcher(demo_db) as matcher:
        for mode in DECODE_MODES:
            same, slow = folder / f"{mode}.bvh", folder / f"{mode}-24.bvh"
            matcher.match(held_out, words, out=same, options=MatchOptions(decode=mode))
            matcher.match(silence, out=slow, options=MatchOptions(decode=mode, fps=24))
            done[mode] = (same, slow)
    return done


@pytest.mark.parametrize("mode", DECODE_MODES)
def test_every_mode_keeps_length_rate_bytes_and_trace(outputs, again, held_out, silence, mode):
    out, trace = outputs["held-out", mode]
    duration = sf.info(held_out).frames / 16000
    assert read_bvh(out).num_frames == round(duration * FEATURE_FPS)
    data = json.loads(trace.read_text())
    assert data["decode"] == mode
    assert all(("switch" in s) == (mode != "vqvae") for s in data["steps"])
    same, slow = again[mode]
    assert same.read_bytes() == out.read_bytes()  # the same inputs and seed: the same bytes
    motion = read_bvh(slow)
    assert motion.num_frames == round(sf.info(silence).frames / 16000 * 24)
    assert motion.frame_time == pytest.approx(1 / 24, abs=1e-6)
    # resampled in rotation space: every second frame at 24 fps is every fifth at 60 fps
    at_60 = local_rotations(read_bvh(outputs["silence", mode][0]))[::5]
    at_24 = local_rotations(motion)[::2]
    n = min(len(at_24), len(at_60))
    assert rotation_angle(at_24[:n], at_60[:n]).max() < 1e-3


def test_only_playback_of_the_upper_body_joins_equally_near_positions(outputs):
    """`frames` plays the tied position that joins best onto the motion so far, `vqvae` and
    `hybrid` (whose upper body the VQ-VAE decodes from the codes) the first: the trace says
    which, the two VQ-VAE modes search alike, and on a held-out take the join changes steps."""

    def played(mode):
        data = json.loads(outputs["held-out", mode][1].read_text())
        assert data["ties"] == ("joined" if DecodeMode(mode).joins_ties else "first")
        return [(s["take"], s["take_time"]) for s in data["steps"]]

    assert played("vqvae") == played("hybrid")
    assert played("frames") != played("vqvae")


def test_the_default_decode_is_the_cli_default(outputs, demo_db, held_out, tmp_path):
    out = tmp_path / "cli.bvh"
    words = held_out.with_suffix(".TextGrid")
    result = invoke("match", held_out, words, "--db", demo_db, "-o", out)
    assert result.exit_code == 0, result.output
    assert out.read_bytes() == outputs["held-out", DEFAULT_DECODE][0].read_bytes()
    assert "--decode [vqvae|frames|hybrid]" in invoke("match", "--help").output


@pytest.mark.parametrize("mode", ["frames", "hybrid"])
def test_an_older_database_gets_one_line_that_says_rebuild(demo_db, held_out, tmp_path, mode):
    old = tmp_path / "old.h5"
    shutil.copy(demo_db, old)
    with h5py.File(old, "a") as f:  # what schema 3 wrote: no stored motion
        del f["motion"]
        f.attrs["schema_version"] = SCHEMA_VERSION - 1
    out = tmp_path / "o.bvh"
    result = invoke("match", held_out, "--db", old, "-o", out, "--decode", mode)
    assert result.exit_code == 2, result.output
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: ")
    assert f"schema version {SCHEMA_VERSION - 1}" in result.stderr
    assert "rebuild it with" in result.stderr and not out.exists()
    with h5py.File(old, "a") as f:  # this version's number without the table
        f.attrs["schema_version"] = SCHEMA_VERSION
    result = invoke("match", held_out, "--db", old, "-o", out, "--decode", mode)
    assert result.exit_code == 2 and result.stderr.count("\n") == 1
    assert "/motion" in result.stderr and "rebuild" in result.stderr


def test_join_keys_are_read_row_by_row_as_stored(demo_db, tmp_path):
    with h5py.File(demo_db, "r") as f:
        stored = f["motion/keys"][()]
    rows = np.array([len(stored) - 1, 0, 7, 7])  # any order, repeats allowed
    with open_database(demo_db) as db:
        keys = db.motion_keys
        assert isinstance(keys, ScatteredRows) and len(keys) == len(stored)
        assert np.array_equal(keys[rows], stored[rows]) and keys[rows].dtype == np.float16
        with pytest.raises(IndexError):
            keys[np.array([len(stored)])]
    chunked = tmp_path / "chunked.h5"  # another writer may chunk the table: read whole
    shutil.copy(demo_db, chunked)
    with h5py.File(chunked, "a") as f:
        del f["motion/keys"]
        f.create_dataset("motion/keys", data=stored, chunks=True, compression="gzip")
    with open_database(chunked) as db:
        assert np.array_equal(db.motion_keys[rows], stored[rows])
    short = tmp_path / "short.bin"  # a table that claims more rows than the file holds
    short.write_bytes(stored[:3].tobytes())
    fd = os.open(short, os.O_RDONLY)
    try:
        cut = ScatteredRows(fd, 0, (4, *stored.shape[1:]), stored.dtype, name="k", path=short)
        assert np.array_equal(cut[np.array([2])], stored[[2]])
        with pytest.raises(DatabaseError, match="past the end of the file"):
            cut[np.array([3])]
    finally:
        os.close(fd)


def _set_motion(name: str, change):
    def damage(f: h5py.File) -> None:
        data = f[f"motion/{name}"][()]
        del f[f"motion/{name}"]
        f[f"motion/{name}"] = change(data)

    return damage


@pytest.mark.parametrize(
    ("damage", "words"),
    [
        (_set_motion("channels", lambda c: c[::-1].copy()), "/motion/channels does not list"),
        (_set_motion("joints", lambda j: np.array([b"Nose", *j[1:]])), "'Nose'"),
        (
            _set_motion("frames", lambda x: np.where(np.arange(len(x))[:, None] == 0, np.nan, x)),
            "non-finite",
        ),
        (_set_motion("frames", lambda x: x[:-8]), "/motion/frames has shape"),
        (_set_motion("keys", lambda x: x[:-1]), "/motion/keys has shape"),
        (_set_motion("keys", lambda x: x.astype(np.float32)), "holds float32, expected float16"),
        (
            _set_motion(
                "keys", lambda x: np.where(np.arange(len(x))[:, None, None] == 0, np.inf, x)
            ),
            "non-finite",
        ),
    ],
)
def test_damaged_motion_tables_are_refused(demo_db, tmp_path, damage, words):
    bad = tmp_path / "bad.h5"
    shutil.copy(demo_db, bad)
    with h5py.File(bad, "a") as f:
        damage(f)
    with pytest.raises(DatabaseError, match="rebuild") as info:
        open_database(bad)
    assert words in str(info.value)
