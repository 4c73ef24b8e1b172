"""The BVH reader and writer: exact parsing, faithful rewriting, one-line errors for bad files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from qpg_cli.bvh import BvhMotion, read_bvh, write_bvh
from qpg_cli.errors import BvhError

# Written by hand (not by write_bvh) so that reading is tested on its own: mixed tabs and spaces,
# a ZXY joint, an End Site, a wrong Frames: header and a trailing blank line.
HAND_WRITTEN = """HIERARCHY
ROOT Hips
{
\tOFFSET 0.000000 90.000000 0.000000
\tCHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
\tJOINT Spine
\t{
    \tOFFSET 0.0 6.25 -2.5
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0.000000 9.500000 0.000000
\t\t}
\t}
\tJOINT LeftUpLeg
\t{
\t\tOFFSET 8.000000 0.000000 0.000000
\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\tJOINT LeftLeg
\t\t{
\t\t\tOFFSET 0.000000 -42.000000 0.000000
\t\t\tCHANNELS 3 Xrotation Yrotation Zrotation
\t\t\tEnd Site
\t\t\t{
\t\t\t\tOFFSET 0.000000 -43.000000 0.000000
\t\t\t}
\t\t}
\t}
}
MOTION
Frames: 5
Frame Time: 0.008333
0.1 90.2 -0.3 1.5 -2.5 3.25 10 20 30 -1 -2 -3 4 5 6
0.2 90.1 -0.2 1.0 -2.0 3.00 11 21 31 -1.5 -2.5 -3.5 4.5 5.5 6.5
0.3\t90.0  -0.1 0.5 -1.5 2.75 12 22 32 -2 -3 -4 5 6 7

"""

N_CHANNELS = 15


def _write(path: Path, text: str | bytes) -> Path:
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def _assert_same_motion(a: BvhMotion, b: BvhMotion) -> None:
    assert a.skeleton == b.skeleton
    assert a.frame_time == b.frame_time
    assert a.frame_time_text == b.frame_time_text
    np.testing.assert_array_equal(a.values, b.values)


def test_read_hand_written_file(tmp_path: Path) -> None:
    motion = read_bvh(_write(tmp_path / "a.bvh", HAND_WRITTEN))
    skel = motion.skeleton
    assert skel.names == ["Hips", "Spine", "LeftUpLeg", "LeftLeg"]
    np.testing.assert_array_equal(skel.parents, [-1, 0, 0, 2])
    np.testing.assert_array_equal(skel.offsets[1], [0.0, 6.25, -2.5])
    assert skel.joints[0].channels[:3] == ("Xposition", "Yposition", "Zposition")
    assert [j.rotation_order for j in skel.joints] == ["XYZ", "ZXY", "XYZ", "XYZ"]
    assert skel.joints[1].end_site == (0.0, 9.5, 0.0)
    assert skel.joints[2].end_site is None
    assert skel.num_channels == N_CHANNELS
    np.testing.assert_array_equal(skel.rotation_columns("Spine"), [6, 7, 8])
    # The motion lines are trusted, the Frames: header is kept for a warning.
    assert motion.num_frames == 3
    assert motion.header_frames == 5
    assert motion.frame_time == 0.008333
    assert motion.frame_time_text == "0.008333"
    assert motion.values.dtype == np.float32
    np.testing.assert_array_equal(motion.values[2, :3], np.float32([0.3, 90.0, -0.1]))
    np.testing.assert_array_equal(motion.values[1, 6:9], [11, 21, 31])


def test_windows_line_endings(tmp_path: Path) -> None:
    crlf = _write(tmp_path / "crlf.bvh", HAND_WRITTEN.replace("\n", "\r\n").encode())
    _assert_same_motion(read_bvh(crlf), read_bvh(_write(tmp_path / "lf.bvh", HAND_WRITTEN)))


def test_round_trip_read_write_read(tmp_path: Path, rng: np.random.Generator) -> None:
    first = read_bvh(_write(tmp_path / "a.bvh", HAND_WRITTEN))
    write_bvh(tmp_path / "b.bvh", first)
    second = read_bvh(tmp_path / "b.bvh")
    _assert_same_motion(first, second)
    assert second.header_frames == second.num_frames == 3  # the writer states the true count
    # Values written at 6 decimals read back to the same float32 numbers, and again.
    values = np.round(rng.uniform(-180, 180, (40, N_CHANNELS)), 6).astype(np.float32)
    third = first.with_values(values)
    write_bvh(tmp_path / "c.bvh", third)
    fourth = read_bvh(tmp_path / "c.bvh")
    _assert_same_motion(third, fourth)
    write_bvh(tmp_path / "d.bvh", fourth)
    assert (tmp_path / "d.bvh").read_bytes() == (tmp_path / "c.bvh").read_bytes()


def test_write_leaves_no_partial_file(tmp_path: Path) -> None:
    motion = read_bvh(_write(tmp_path / "a.bvh", HAND_WRITTEN))
    bad = motion.with_values(np.zeros((2, N_CHANNELS - 1)))
    with pytest.raises(ValueError):
        write_bvh(tmp_path / "out.bvh", bad)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bvh"]


def test_beat_sample_header_and_round_trip(samples: Path, tmp_path: Path) -> None:
    src = samples / "beat" / "2_scott_0_1_1.bvh_rot_vis.bvh"
    motion = read_bvh(src)
    skel = motion.skeleton
    assert len(skel.joints) == 75
    assert skel.num_channels == 228
    assert sum(j.end_site is not None for j in skel.joints) == 13
    assert skel.joints[0].channels == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Xrotation",
        "Yrotation",
        "Zrotation",
    )
    assert {j.rotation_order for j in skel.joints} == {"XYZ"}
    assert motion.header_frames == 7669
    assert motion.num_frames == 957
    assert motion.frame_time_text == "0.008333"
    assert round(motion.fps) == 120
    np.testing.assert_allclose(skel.offsets[skel.index("RightArm")], [-19.553394, 0.000008, 0.0])

    out = tmp_path / "copy.bvh"
    write_bvh(out, motion)
    orig = src.read_text(encoding="utf-8").splitlines()
    new = out.read_text(encoding="utf-8").splitlines()
    assert orig[428:431] == ["MOTION", "Frames: 7669", "Frame Time: 0.008333"]
    assert new[429] == "Frames: 957"
    assert new[:429] == orig[:429]
    assert new[430] == orig[430]
    assert len(new) == 431 + 957
    back = read_bvh(out)
    assert back.skeleton == skel
    np.testing.assert_allclose(back.values, motion.values, rtol=1e-6, atol=1e-6)


def test_zeggs_sample_parses(samples: Path, tmp_path: Path) -> None:
    motion = read_bvh(samples / "other" / "zeggs_067_Speech_2_x_1_0_30fps.bvh")
    skel = motion.skeleton
    assert len(skel.joints) == 75
    assert sum(j.end_site is not None for j in skel.joints) == 21
    assert motion.num_frames == motion.header_frames == 2065
    assert round(motion.fps) == 30
    assert skel.joints[0].offset == (0.0, 87.035881, 0.0)
    assert skel.joints[skel.index("LeftHand")].rotation_order == "ZYX"
    write_bvh(tmp_path / "z.bvh", motion)
    back = read_bvh(tmp_path / "z.bvh")
    assert back.skeleton == skel
    assert back.frame_time_text == "0.03333333333333333"


_GOOD_LINE = "0 90 0 0 0 0 1 2 3 4 5 6 7 8 9"


def _with_motion(lines: list[str], frames: int | None = None) -> str:
    head = HAND_WRITTEN.split("MOTION")[0]
    count = len(lines) if frames is None else frames
    return head + f"MOTION\nFrames: {count}\nFrame Time: 0.008333\n" + "\n".join(lines) + "\n"


BAD_FILES = {
    "truncated in the hierarchy": (HAND_WRITTEN[:300], "no MOTION section"),
    "truncated in the motion header": (HAND_WRITTEN.split("Frame Time")[0], "Frame Time"),
    "truncated motion line": (
        _with_motion([_GOOD_LINE, _GOOD_LINE[:12]]),
        "motion line 34 has 6 values",
    ),
    "non-numeric motion value": (
        _with_motion([_GOOD_LINE, _GOOD_LINE.replace(" 5 ", " five ")]),
        "motion line 34: 'five' is not a number",
    ),
    "too many values": (_with_motion([_GOOD_LINE + " 10"]), "16 values, the hierarchy declares 15"),
    "too few values": (_with_motion([_GOOD_LINE, " ".join(["1"] * 14)]), "14 values"),
    "non-finite value": (_with_motion([_GOOD_LINE.replace(" 7 ", " nan ")]), "non-finite"),
    "missing MOTION": (HAND_WRITTEN.split("MOTION")[0], "no MOTION section"),
    "not a BVH file": ("just some text\n", "does not start with HIERARCHY"),
    "empty file": ("", "does not start with HIERARCHY"),
    "not a text file": (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe\x00", "not a text file"),
    "unknown channel": (
        HAND_WRITTEN.replace("Zrotation Xrotation", "Wrotation Xrotation"),
        "unknown channel 'Wrotation'",
    ),
    "duplicate joint": (HAND_WRITTEN.replace("JOINT LeftLeg", "JOINT Spine"), "appears twice"),
    "bad offset": (HAND_WRITTEN.replace("OFFSET 0.0 6.25", "OFFSET 0.0 six"), "not a number"),
    "zero frame time": (
        HAND_WRITTEN.replace("Frame Time: 0.008333", "Frame Time: 0"),
        "must be positive",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_file_raises_one_line_bvh_error(case: str, tmp_path: Path) -> None:
    text, problem = BAD_FILES[case]
    path = _write(tmp_path / "bad.bvh", text)
    with pytest.raises(BvhError) as info:
        read_bvh(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: ")
    assert problem in message


def test_missing_path_and_folder(tmp_path: Path) -> None:
    for path in (tmp_path / "nope.bvh", tmp_path):
        with pytest.raises(BvhError) as info:
            read_bvh(path)
        message = str(info.value)
        assert message.startswith(f"{path}: cannot be read")
        assert "\n" not in message


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads any file")
def test_unreadable_file(tmp_path: Path) -> None:
    path = _write(tmp_path / "locked.bvh", HAND_WRITTEN)
    path.chmod(0)
    try:
        with pytest.raises(BvhError, match="cannot be read: Permission denied"):
            read_bvh(path)
    finally:
        path.chmod(0o644)
