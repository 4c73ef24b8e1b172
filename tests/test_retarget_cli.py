"""``qpg retarget``: a BVH onto a character, in place, or as VRM Animation, from the command line.

Bad input is one line and exit code 2, with nothing written; reruns are byte-identical.
"""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from qpg_cli.bvh import format_hierarchy, read_bvh, write_bvh
from qpg_cli.cli import main
from qpg_cli.retarget import KEY_BONES, TABLES
from retarget_helpers import renamed_beat

ZEGGS = "other/zeggs_067_Speech_2_x_1_0_30fps.bvh"


def invoke(*args):
    return CliRunner().invoke(main, [str(a) for a in args])


@pytest.fixture
def motion(beat_motion, tmp_path):
    """The source motion as a file."""
    path = tmp_path / "in.bvh"
    write_bvh(path, beat_motion)
    return path


def test_retarget_is_a_command():
    result = invoke("--help")
    assert result.exit_code == 0 and "retarget" in result.output


def test_onto_the_real_zeggs_skeleton(samples, motion, tmp_path):
    result = invoke("retarget", motion, "--target", samples / ZEGGS, "-o", tmp_path / "out.bvh")
    assert result.exit_code == 0, result.output
    assert result.output == (
        f"wrote {tmp_path / 'out.bvh'}: 240 frames at 30 fps, 67 bones paired "
        "(beat names, 75 joints)\n"
    )
    out, zeggs = read_bvh(tmp_path / "out.bvh"), read_bvh(samples / ZEGGS)
    assert format_hierarchy(out.skeleton) == format_hierarchy(zeggs.skeleton)


def test_a_joint_map_from_the_command_line(motion, tmp_path):
    write_bvh(tmp_path / "odd.bvh", renamed_beat("Bip01_"))
    lines = [f"Bip01_{joint} {bone}" for bone, joint in TABLES["beat"].items()]
    (tmp_path / "map.txt").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out.bvh"
    result = invoke(
        "retarget", motion, "--target", tmp_path / "odd.bvh", "--joint-map", tmp_path / "map.txt",
        "-o", out,
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert f"73 bones paired ({tmp_path / 'map.txt'} names" in result.output


def test_a_target_that_cannot_be_paired_is_one_line_listing_the_key_joints(motion, tmp_path):
    write_bvh(tmp_path / "odd.bvh", renamed_beat("Bip01_"))
    result = invoke("retarget", motion, "--target", tmp_path / "odd.bvh", "-o", tmp_path / "o.bvh")
    assert result.exit_code == 2
    assert result.output.startswith("error: ") and result.output.count("\n") == 1
    assert "odd.bvh" in result.output and "--joint-map" in result.output
    assert ", ".join(KEY_BONES) in result.output
    assert not (tmp_path / "o.bvh").exists()


def test_a_joint_map_that_misses_key_joints_says_which(motion, tmp_path):
    write_bvh(tmp_path / "odd.bvh", renamed_beat("Bip01_"))
    (tmp_path / "map.txt").write_text("Bip01_Hips hips\nBip01_Spine spine\n")
    result = invoke(
        "retarget", motion, "--target", tmp_path / "odd.bvh", "--joint-map", tmp_path / "map.txt",
        "-o", tmp_path / "o.bvh",
    )  # fmt: skip
    assert result.exit_code == 2 and result.output.count("\n") == 1
    assert "joints for neck, head, leftUpperArm" in result.output
    assert f"by the joint map {tmp_path / 'map.txt'}" in result.output
    assert "add a '<joint> <humanoid bone>' line for each to the joint map" in result.output


def test_reruns_are_byte_identical(samples, motion, tmp_path):
    pytest.importorskip("pygltflib")
    for suffix, extra in ((".bvh", ["--target", samples / ZEGGS]), (".vrma", [])):
        for run in ("a", "b"):
            out = tmp_path / f"{run}{suffix}"
            result = invoke("retarget", motion, *extra, "--in-place", "-o", out)
            assert result.exit_code == 0, result.output
        assert (tmp_path / f"a{suffix}").read_bytes() == (tmp_path / f"b{suffix}").read_bytes()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ([], "nothing to do"),
        (["--target", "{in}", "-o", "{dir}/x.vrma"], "plays on any VRM avatar"),
        (["--in-place", "-o", "{in}"], "would destroy that input"),
        (["--target", "{dir}/none.bvh"], "none.bvh: cannot be read"),
        (["--in-place", "--joint-map", "{dir}/none.txt"], "none.txt: cannot be read"),
        (["--in-place", "-o", "{dir}"], "is a folder"),
    ],
)
def test_bad_options_are_one_line_and_write_nothing(motion, tmp_path, args, message):
    before = motion.read_bytes()
    args = [a.format(**{"in": motion, "dir": tmp_path}) for a in args]
    if "-o" not in args:
        args += ["-o", str(tmp_path / "out.bvh")]
    result = invoke("retarget", motion, *args)
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: ") and result.output.count("\n") == 1
    assert message in result.output
    assert motion.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.bvh"]
