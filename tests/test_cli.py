"""The command line as a user meets it: help, version, one-line errors, --debug."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from qpg_cli import __version__
from qpg_cli.beat_skeleton import beat_skeleton
from qpg_cli.bvh import BvhMotion, write_bvh
from qpg_cli.cli import main


def invoke(*args: str):
    return CliRunner().invoke(main, list(args))


def test_help_and_version():
    result = invoke("--help")
    assert result.exit_code == 0
    for command in ("inspect", "demo-corpus", "build-db", "info", "match", "render"):
        assert command in result.output
    result = invoke("--version")
    assert result.exit_code == 0 and __version__ in result.output


@pytest.mark.parametrize(
    "args",
    [
        ("inspect", "/nonexistent/take.bvh"),
        ("info", "/nonexistent/db.h5"),
        ("render", "/nonexistent/a.bvh", "-o", "x.mp4"),
        ("demo-corpus", "x", "--takes", "0"),
    ],
)
def test_user_errors_are_one_line_with_exit_code_2(args):
    result = invoke(*args)
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: ")
    assert result.output.count("\n") == 1
    assert "Traceback" not in result.output


def test_debug_shows_the_traceback():
    result = invoke("--debug", "info", "/nonexistent/db.h5")
    assert result.exit_code != 0
    assert result.exception is not None  # raised, not turned into one line


def test_inspect_reports_the_beat_header_mismatch(samples):
    result = invoke("inspect", str(samples / "beat" / "2_scott_0_1_1.bvh_rot_vis.bvh"))
    assert result.exit_code == 0, result.output
    assert "75" in result.output and "957" in result.output and "7669" in result.output


@pytest.fixture
def small_bvh(tmp_path):
    skeleton = beat_skeleton()
    values = np.zeros((30, skeleton.num_channels), dtype=np.float32)
    values[:, 40] = np.linspace(0, 30, 30)  # something moves
    path = tmp_path / "m.bvh"
    write_bvh(path, BvhMotion(skeleton, 1 / 30, values))
    return path


def test_render_refuses_a_bad_size_and_writes_nothing(small_bvh, tmp_path):
    out = tmp_path / "v.mp4"
    result = invoke("render", str(small_bvh), "-o", str(out), "--size", "big")
    assert result.exit_code == 2 and result.output.count("\n") == 1
    assert not out.exists()


def test_render_writes_a_gif_and_a_sheet(small_bvh, tmp_path):
    gif, sheet = tmp_path / "v.gif", tmp_path / "s.png"
    result = invoke(
        "render", str(small_bvh), "-o", str(gif), "--gif", "--size", "320x180", "--sheet",
        str(sheet),
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert gif.read_bytes()[:6] in (b"GIF89a", b"GIF87a")
    assert sheet.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
