"""What ``qpg match`` writes besides the corpus's own BVH (issues 25 and 26): the output formats
by suffix (BVH, BEAT2 npz, VRM Animation), the motion on a target character, and in place; each
through ``match``, ``match-many`` and the Python API, refused in one line before any work where
it cannot be done, and byte-identical on reruns. (The BEAT2 npz of a BEAT2 database:
``tests/test_build_beat2.py``; the service: ``tests/test_serve.py``.)"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from click.testing import CliRunner

import qpg_cli.cli
import qpg_cli.match
from cli_helpers import assert_one_error_line, invoke
from qpg_cli.bvh import format_hierarchy, read_bvh, write_bvh
from qpg_cli.cli import main
from qpg_cli.errors import InputError
from qpg_cli.features import joint_positions, local_rotations
from qpg_cli.formats import FORMAT_NAMES, format_named, format_of
from qpg_cli.kinematics import forward_kinematics_rotations
from qpg_cli.match import Matcher, match_many
from qpg_cli.options import MatchOptions
from qpg_cli.retarget import humanoid_map
from retarget_helpers import mixamo_apose, renamed_beat, rest_positions, with_turning_hips

ZEGGS = "other/zeggs_067_Speech_2_x_1_0_30fps.bvh"
SECONDS = 2.5


@pytest.fixture(scope="module")
def clip(demo_corpus: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """2.5 s of the demo test take (no transcript: the text model is not needed here)."""
    from qpg_cli.audio import load_audio

    (wav,) = sorted(demo_corpus.glob("*/*_0_1_1.wav"))
    folder = tmp_path_factory.mktemp("formats-clip")
    sf.write(folder / "clip.wav", load_audio(wav)[: int(16000 * SECONDS)], 16000)
    return folder / "clip.wav"


@pytest.fixture(scope="module")
def mixamo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Mixamo-named character in an A-pose at 30 fps, as a file."""
    path = tmp_path_factory.mktemp("character") / "mixamo.bvh"
    write_bvh(path, mixamo_apose())
    return path


@pytest.fixture
def no_work(monkeypatch):
    """Fail the test if a match reads its recording: what is refused is refused before."""

    def refuse(*args, **kwargs):
        raise AssertionError("the recording was read: the refusal came after work began")

    monkeypatch.setattr(qpg_cli.match, "load_audio", refuse)


# --- the registry ---------------------------------------------------------------------------


def test_the_suffix_chooses_the_format_and_any_other_name_is_a_bvh():
    assert FORMAT_NAMES == ("bvh", "npz", "vrma")
    assert [format_of(n).name for n in ("a.bvh", "a.NPZ", "b/c.vrma", "a.txt", "a", "-", None)] == [
        "bvh", "npz", "vrma", "bvh", "bvh", "bvh", "bvh",
    ]  # fmt: skip
    assert format_named("VRMA") is format_of("x.vrma")
    with pytest.raises(InputError, match=r"^unknown output format 'zip' \(use bvh, npz, vrma\)$"):
        format_named("zip")
    assert [(f.binary, f.fps) for f in map(format_named, FORMAT_NAMES)] == [
        (False, None), (True, 30.0), (True, None),
    ]  # fmt: skip


# --- refused in one line, before any work ---------------------------------------------------


def test_an_npz_from_a_beat_database_is_one_line(demo_db, clip, tmp_path, no_work):
    out = tmp_path / "out.npz"
    assert_one_error_line(
        invoke("match", clip, "--db", demo_db, "-o", out),
        f"{out}: a BEAT2 npz holds SMPL-X motion",
        "is a BEAT database, not a BEAT2 one",
    )
    assert_one_error_line(
        invoke("match-many", clip, "--db", demo_db, "-d", tmp_path / "out", "--format", "npz"),
        "a BEAT2 npz holds SMPL-X motion",
    )
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["-o", "{tmp}/o.vrma", "--target", "{mixamo}"], "a VRM Animation plays on any VRM avatar"),
        (["-o", "{tmp}/o.bvh", "--joint-map", "{tmp}/m.txt"], "joint_map is given without target"),
        (["-o", "{tmp}/o.vrma", "--format", "npz"], "is a VRM Animation name, but --format asks"),
        (["-o", "{tmp}/o.txt", "--format", "vrma"], "is a BVH name, but --format asks for vrma"),
        (["-o", "{tmp}/o.vrma", "--render", "{tmp}/v.mp4"], "--render draws a BVH"),
        (["-o", "{mixamo}", "--target", "{mixamo}"], "the -o output is also the --target input"),
        (
            ["-o", "{tmp}/m.txt", "--target", "{mixamo}", "--joint-map", "{tmp}/m.txt"],
            "the -o output is also the --joint-map input",
        ),
        (["-o", "{tmp}/o.bvh", "--target", "{tmp}/none.bvh"], "none.bvh"),
        (["-o", "{tmp}/o.bvh", "--target", "{tmp}/odd.bvh"], "the target's joints for hips, spine"),
    ],
    ids=[
        "vrma-target", "map-alone", "format-disagrees", "format-other-name", "render-vrma",
        "target-is-output", "map-is-output", "target-missing", "target-unpaired",
    ],
)  # fmt: skip
def test_what_cannot_be_written_is_one_line_and_nothing_is_written(
    demo_db, clip, mixamo, tmp_path, args, expected, no_work
):
    write_bvh(tmp_path / "odd.bvh", renamed_beat("Bip01_"))  # no table pairs it
    (tmp_path / "m.txt").write_text("Hips hips\n")
    before = {p: p.read_bytes() for p in [*tmp_path.iterdir(), mixamo]}
    args = [a.format(tmp=tmp_path, mixamo=mixamo) for a in args]
    assert_one_error_line(invoke("match", clip, "--db", demo_db, *args), expected)
    assert {p: p.read_bytes() for p in [*tmp_path.iterdir(), mixamo]} == before


def test_a_batch_with_a_target_it_cannot_use_fails_before_any_recording(
    demo_db, clip, tmp_path, no_work
):
    write_bvh(tmp_path / "odd.bvh", renamed_beat("Bip01_"))
    out_dir = tmp_path / "out"
    result = invoke(
        "match-many", clip, "--db", demo_db, "-d", out_dir, "--target", tmp_path / "odd.bvh"
    )
    assert_one_error_line(result, "odd.bvh: the target's joints for hips")
    assert not out_dir.exists()


# --- the target, in place -------------------------------------------------------------------


def test_a_match_onto_the_real_zeggs_character(demo_db, clip, samples, tmp_path):
    zeggs = samples / ZEGGS
    out = tmp_path / "out.bvh"
    result = invoke("match", clip, "--db", demo_db, "-o", out, "--target", zeggs)
    assert result.exit_code == 0, result.output
    frames = round(SECONDS * 30)
    assert result.output.startswith(f"wrote {out}: {frames} frames at 30 fps (")
    motion, character = read_bvh(out), read_bvh(zeggs)
    assert format_hierarchy(motion.skeleton) == format_hierarchy(character.skeleton)
    assert motion.num_frames == frames and motion.frame_time == character.frame_time
    frame_time = next(ln for ln in zeggs.read_text().splitlines() if ln.startswith("Frame Time"))
    assert f"\n{frame_time}\n" in out.read_text()  # the target's, as written
    # the arms move as the corpus's did (not left at the rest pose)
    elbow = np.asarray(motion.values)[:, motion.skeleton.rotation_columns("RightForeArm")]
    assert np.ptp(elbow, axis=0).max() > 1.0
    again = tmp_path / "again.bvh"
    assert invoke("match", clip, "--db", demo_db, "-o", again, "--target", zeggs).exit_code == 0
    assert again.read_bytes() == out.read_bytes()


def test_the_target_s_frame_rate_wins_over_fps_and_the_cli_says_so(demo_db, clip, mixamo, tmp_path):
    out = tmp_path / "out.bvh"
    result = CliRunner().invoke(
        main, ["match", str(clip), "--db", str(demo_db), "-o", str(out), "--target", str(mixamo),
               "--fps", "24"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "warning: --fps is not used with --target" in result.stderr
    assert read_bvh(out).num_frames == round(SECONDS * 30)


def _hips_track(motion) -> tuple[np.ndarray, np.ndarray]:
    """The hips' world positions (T, 3) and heading angles (T,): the turn of the body's forward
    axis about the world's up axis. Up is the coordinate axis nearest the hips-to-neck direction
    at rest, left the one nearest the right-to-left upper arm direction."""
    hmap = humanoid_map(motion.skeleton)
    names = motion.skeleton.names
    rest = rest_positions(motion.skeleton)
    hips = hmap.bones["hips"]
    up = rest[names[hmap.bones["neck"]]] - rest[names[hips]]
    left = rest[names[hmap.bones["leftUpperArm"]]] - rest[names[hmap.bones["rightUpperArm"]]]
    up, left = (
        np.eye(3)[np.argmax(np.abs(v))] * np.sign(v[np.argmax(np.abs(v))]) for v in (up, left)
    )
    forward = np.cross(left, up)
    world = forward_kinematics_rotations(
        parents=motion.skeleton.parents, rotations=local_rotations(motion)
    )[:, hips]
    turned = world @ forward
    heading = np.arctan2(turned @ left, turned @ forward)
    positions = joint_positions(motion, joints=(names[hips],), hip_centric=False)[:, 0]
    return positions, heading


@pytest.mark.parametrize("target", [False, True], ids=["corpus-skeleton", "mixamo-target"])
def test_in_place_keeps_the_hips_still_whatever_the_playback_did(
    demo_db, clip, mixamo, target, monkeypatch
):
    """The decode is given hips that walk and turn (the corpus's never do), so that in place has
    something to undo: after it, the hips' position and heading are constant to 1e-6."""
    decode = qpg_cli.match.decode_motion
    monkeypatch.setattr(
        qpg_cli.match, "decode_motion", lambda *a, **k: with_turning_hips(decode(*a, **k))
    )
    base = MatchOptions(target=mixamo if target else None)
    with Matcher(demo_db) as matcher:
        moving = matcher.match(clip, out=None, options=base).motion
        still = matcher.match(clip, out=None, options=base.replace(in_place=True)).motion
    positions, heading = _hips_track(moving)
    assert np.ptp(positions, axis=0).max() > 10.0 and np.ptp(heading) > 0.5  # it did move
    positions, heading = _hips_track(still)
    assert np.ptp(positions, axis=0).max() < 1e-6 and np.ptp(heading) < 1e-6
    assert still.skeleton is moving.skeleton or format_hierarchy(still.skeleton) == (
        format_hierarchy(moving.skeleton)
    )


def test_a_matcher_reads_a_target_once_and_again_when_it_changed(
    demo_db, clip, mixamo, tmp_path, monkeypatch
):
    reads: list[Path] = []
    read = qpg_cli.match.read_bvh
    monkeypatch.setattr(qpg_cli.match, "read_bvh", lambda p: (reads.append(Path(p)), read(p))[1])
    target = tmp_path / "character.bvh"
    target.write_bytes(mixamo.read_bytes())
    options = MatchOptions(target=target)
    with Matcher(demo_db) as matcher:
        first = matcher.match(clip, out=tmp_path / "1.bvh", options=options)
        matcher.match(clip, out=tmp_path / "2.bvh", options=options)
        assert reads == [target]
        write_bvh(target, _at_24_fps())
        changed = matcher.match(clip, out=tmp_path / "3.bvh", options=options)
    assert reads == [target, target]
    assert (tmp_path / "1.bvh").read_bytes() == (tmp_path / "2.bvh").read_bytes()
    assert changed.fps == 24.0 and first.fps == 30.0
    # a batch reads it once for all its recordings
    reads.clear()
    second = tmp_path / "second.wav"
    second.write_bytes(clip.read_bytes())
    report = match_many([clip, second], out_dir=tmp_path / "out", db=demo_db, options=options)
    assert not report.failures and reads == [target]


def _at_24_fps():
    """The Mixamo character at 24 fps (another file: another size)."""
    character = mixamo_apose()
    return type(character)(character.skeleton, 1 / 24, character.values)


# --- VRM Animation, standard output, match-many ---------------------------------------------


def test_a_vrma_from_match_is_a_vrm_animation_pygltflib_reads(demo_db, clip, tmp_path):
    gl = pytest.importorskip("pygltflib")
    out = tmp_path / "out.vrma"
    result = invoke("match", clip, "--db", demo_db, "-o", out, "--in-place")
    assert result.exit_code == 0, result.output
    gltf = gl.GLTF2.load_binary(str(out))
    extension = gltf.extensions["VRMC_vrm_animation"]
    assert extension["specVersion"] == "1.0" and "VRMC_vrm_animation" in gltf.extensionsUsed
    bones = extension["humanoid"]["humanBones"]
    assert {"hips", "spine", "head", "leftUpperArm", "rightHand", "leftIndexProximal"} <= set(bones)
    (animation,) = gltf.animations
    times = gltf.accessors[animation.samplers[0].input]
    frames = round(SECONDS * 60)
    assert times.count == frames and times.max[0] == pytest.approx((frames - 1) / 60)
    again = tmp_path / "again.vrma"
    assert invoke("match", clip, "--db", demo_db, "-o", again, "--in-place").exit_code == 0
    assert again.read_bytes() == out.read_bytes()


@pytest.mark.parametrize("name", ["vrma", "bvh"])
def test_standard_output_takes_the_format_asked_for(demo_db, clip, tmp_path, name):
    out = tmp_path / f"out.{name}"
    assert invoke("match", clip, "--db", demo_db, "-o", out).exit_code == 0
    result = CliRunner().invoke(
        main, ["match", str(clip), "--db", str(demo_db), "-o", "-", "--format", name]
    )
    assert result.exit_code == 0, result.stderr
    assert result.stdout_bytes == out.read_bytes()
    assert result.stderr.startswith("wrote standard output: ")


def test_binary_bytes_are_not_sent_to_a_terminal(demo_db, clip, monkeypatch, no_work):
    monkeypatch.setattr(qpg_cli.cli, "_stdout_is_terminal", lambda: True)
    result = invoke("match", clip, "--db", demo_db, "-o", "-", "--format", "vrma")
    assert_one_error_line(result, "standard output: a VRM Animation is binary", "> out.vrma")


def test_match_many_writes_the_format_asked_for_as_match_does(demo_db, clip, mixamo, tmp_path):
    for name, extra in (("vrma", []), ("bvh", ["--target", mixamo, "--in-place"])):
        single = tmp_path / f"single.{name}"
        assert invoke("match", clip, "--db", demo_db, "-o", single, *extra).exit_code == 0
        out_dir = tmp_path / name
        result = invoke(
            "match-many", clip, "--db", demo_db, "-d", out_dir, "--format", name, *extra
        )
        assert result.exit_code == 0, result.output
        assert [p.name for p in out_dir.iterdir()] == [f"clip.{name}"]
        assert (out_dir / f"clip.{name}").read_bytes() == single.read_bytes()
