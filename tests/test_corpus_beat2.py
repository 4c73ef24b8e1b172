"""BEAT2 roots: takes, speakers and the csv's split (additional left out unless asked), and what
``qpg inspect`` says about them and about a single motion npz."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from click.testing import CliRunner

from qpg_cli.cli import main
from qpg_cli.corpus_beat2 import is_beat2_root, scan_beat2, split_counts
from qpg_cli.errors import Beat2Error, CorpusError
from qpg_cli.inspection import inspect_paths
from qpg_cli.smplx.beat2_npz import beat2_frames
from smplx_helpers import random_take, write_take

STEM = "2_scott_0_1_1"


def _root(tmp_path: Path) -> Path:
    root = tmp_path / "beat_english_v2.0.0"
    for folder in ("smplxflame_30", "wave16k", "textgrid"):
        (root / folder).mkdir(parents=True)
    return root


def test_the_real_sample_as_a_one_take_beat2_folder(samples, tmp_path):
    npz = samples / "beat2" / f"{STEM}.npz"
    if not npz.is_file():
        pytest.skip(f"{npz} not found")
    root = _root(tmp_path)
    shutil.copy(npz, root / "smplxflame_30")
    shutil.copy(samples / "beat" / f"{STEM}.wav", root / "wave16k")
    shutil.copy(samples / "beat" / f"{STEM}.TextGrid", root / "textgrid")
    (root / "train_test_split.csv").write_text(f"id,type\n{STEM},test\n")
    result = CliRunner().invoke(main, ["inspect", str(root)])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == (
        f"{root}: BEAT2 corpus folder (SMPL-X motion), 1 take (1 with motion and audio, "
        "1 with a transcript)"
    )
    assert "  speaker 2 scott: type 0: 1 take" in lines
    assert any("train 0, val 0, test 1, unused 0" in ln for ln in lines)
    assert "  motion: 1906 frames at 30 fps (63.533 s) in 1 take" in lines
    assert "  lengths: 1 of 1 take have audio and motion within 1 s" in lines
    assert "warning" not in result.output
    single = inspect_paths([root / "smplxflame_30" / f"{STEM}.npz"])
    assert single[1] == "  frames: 1906 at 30 fps (63.533 s), 55 joints"
    assert "betas: 300, expressions: 100 per frame" in single[2]


def _wav(path: Path, seconds: float) -> None:
    sf.write(path, np.zeros(int(seconds * 16000)), 16000, subtype="PCM_16")


def _corpus(tmp_path: Path, rng) -> Path:
    root = _root(tmp_path)
    rows = {
        "2_scott_0_1_1": "train",
        "2_scott_0_2_2": "val",
        "2_scott_0_3_3": "additional",
        "4_lawrence_0_1_1": "test",
        "2_scott_0_5_5": "train",
    }
    for stem in (*rows, "2_scott_0_4_4"):  # 4_4 is not in the csv
        write_take(root / "smplxflame_30" / f"{stem}.npz", random_take(rng, 30))
        if stem != "2_scott_0_5_5":  # no audio
            _wav(root / "wave16k" / f"{stem}.wav", 1.0)
    (root / "textgrid" / "2_scott_0_1_1.TextGrid").write_text("x")
    (root / "sem").mkdir()
    lines = ["id,type", *(f"{k},{v}" for k, v in rows.items())]
    (root / "train_test_split.csv").write_text("\n".join(lines) + "\n")
    return root


def test_takes_speakers_and_the_csv_split(tmp_path, rng):
    root = _corpus(tmp_path, rng)
    assert is_beat2_root(root) and not is_beat2_root(tmp_path)
    said: list[str] = []
    takes = scan_beat2(root, warn=said.append)
    assert [t.stem for t in takes] == [
        "2_scott_0_1_1",
        "2_scott_0_2_2",
        "2_scott_0_3_3",
        "2_scott_0_4_4",
        "2_scott_0_5_5",
        "4_lawrence_0_1_1",
    ]
    split = {t.stem: t.split for t in takes}
    assert split == {
        "2_scott_0_1_1": "train",
        "2_scott_0_2_2": "val",
        "2_scott_0_3_3": "unused",
        "2_scott_0_4_4": "unused",
        "2_scott_0_5_5": "train",
        "4_lawrence_0_1_1": "test",
    }
    assert len(said) == 1 and "1 takes are not listed" in said[0] and "2_scott_0_4_4" in said[0]
    assert split_counts(takes) == {"train": 1, "val": 1, "test": 1, "unused": 2}
    assert takes[0].transcript is not None and takes[1].transcript is None
    # additional takes train when asked; the speaker filter keeps speaker 2 only
    asked = {t.stem: t.split for t in scan_beat2(root, speakers=[2], additional=True)}
    assert asked["2_scott_0_3_3"] == "train" and "4_lawrence_0_1_1" not in asked


def test_inspect_reports_a_beat2_root_and_warns_about_a_bad_take(tmp_path, rng):
    root = _corpus(tmp_path, rng)
    (root / "smplxflame_30" / "2_scott_0_2_2.npz").write_text("not a zip")
    lines = inspect_paths([root])
    text = "\n".join(lines)
    assert "6 takes (5 with motion and audio, 1 with a transcript)" in lines[0]
    assert "  speaker 2 scott: type 0: 5 takes" in lines
    assert "  speaker 4 lawrence: type 0: 1 take" in lines
    assert "train 1, val 1, test 1, unused 2 (1 additional, left out)" in text
    assert "  missing audio: 1 take (2_scott_0_5_5)" in lines
    assert "WARNING: take 2_scott_0_2_2:" in text and "not an npz" in text
    assert "  motion: 120 frames at 30 fps (4.000 s) in 4 takes" in lines


def test_a_folder_without_smplxflame_30_is_not_beat2(tmp_path):
    with pytest.raises(CorpusError, match="not a BEAT2 root"):
        scan_beat2(tmp_path)


def test_frames_from_the_headers_check_the_layout_not_the_values(tmp_path, rng):
    arrays = random_take(rng, 12)
    arrays["poses"][3, 3] = np.nan
    path = write_take(tmp_path / "a.npz", arrays)
    assert beat2_frames(path) == 12  # the motion is not read: a scan stays fast
    with pytest.raises(Beat2Error, match="non-finite"):
        inspect_paths([path])
    arrays["mocap_frame_rate"] = np.array(60, np.int32)
    with pytest.raises(Beat2Error, match="60 fps"):
        beat2_frames(write_take(tmp_path / "b.npz", arrays))
