"""Take discovery in BEAT folder layouts, filters, and the three split rules."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from qpg_cli.corpus import (
    Take,
    TakeName,
    discover_takes,
    parse_take_name,
    read_split_file,
    scan_takes,
    split_takes,
)
from qpg_cli.errors import CorpusError


def _touch(folder: Path, *names: str, text: str = "x\n") -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for n in names:
        (folder / n).write_text(text)


@pytest.fixture
def v02(tmp_path) -> Path:
    """BEAT v0.2 layout: one folder per speaker, several modalities per take."""
    root = tmp_path / "beat_english_v0.2.1"
    s2, s10 = root / "2", root / "10"
    _touch(s2, "2_scott_0_1_1.bvh", "2_scott_0_1_1.wav")
    (s2 / "2_scott_0_1_1.TextGrid").write_text('File type = "ooTextFile"\n')
    _touch(s2, "2_scott_0_2_2.bvh", "2_scott_0_2_2.wav", "2_scott_0_2_2.csv")
    # BEAT's facial JSON and semantic table share the stem but are no transcripts.
    (s2 / "2_scott_0_2_2.json").write_text(json.dumps({"names": ["a"], "frames": []}))
    (s2 / "2_scott_0_2_2.txt").write_text("01_beat_align\t0\t3.119\t3.119\t0.1\n")
    _touch(s2, "2_scott_0_3_3.bvh")  # audio missing
    _touch(s2, "2_scott_1_1_1.bvh", "2_scott_1_1_1.wav")
    _touch(s10, "10_kieks_0_65_65.bvh", "10_kieks_0_65_65.WAV")
    (s10 / "10_kieks_0_65_65.tsv").write_text("0.1\t0.5\thello\n")
    _touch(root, "notes.txt", "README.md")  # neither motion nor audio: ignored
    return root


def test_parse_take_name():
    assert parse_take_name("2_scott_0_103_103") == TakeName(2, "scott", 0, 103, 103)
    assert parse_take_name("1_wayne_0_1_8") == TakeName(1, "wayne", 0, 1, 8)
    for bad in ("2_scott_0_3_3.pcm24", "take01", "2_scott_0_1", "x_scott_0_1_1"):
        assert parse_take_name(bad) is None


def test_discover_v02_layout(v02):
    warnings: list[str] = []
    takes = discover_takes(v02, warn=warnings.append)
    # Sorted by speaker number (2 before 10), then type and take.
    assert [t.stem for t in takes] == ["2_scott_0_1_1", "2_scott_0_2_2", "10_kieks_0_65_65"]
    assert len(warnings) == 1
    assert "2_scott_0_3_3" in warnings[0] and "audio" in warnings[0] and "\n" not in warnings[0]
    by_stem = {t.stem: t for t in takes}
    first = by_stem["2_scott_0_1_1"]
    assert first.bvh == v02 / "2" / "2_scott_0_1_1.bvh"
    assert first.wav == v02 / "2" / "2_scott_0_1_1.wav"
    assert first.transcript == v02 / "2" / "2_scott_0_1_1.TextGrid"
    assert first.name == TakeName(2, "scott", 0, 1, 1) and first.span is None
    assert by_stem["2_scott_0_2_2"].transcript is None  # facial .json and semantic .txt skipped
    assert by_stem["10_kieks_0_65_65"].transcript == v02 / "10" / "10_kieks_0_65_65.tsv"
    assert by_stem["10_kieks_0_65_65"].wav.name == "10_kieks_0_65_65.WAV"


def test_filters(v02):
    every = discover_takes(v02, types=None)
    assert [t.stem for t in every][-2:] == ["2_scott_1_1_1", "10_kieks_0_65_65"]
    only10 = discover_takes(v02, speakers=[10])
    assert [t.stem for t in only10] == ["10_kieks_0_65_65"]
    conversation = discover_takes(v02, types=[1])
    assert [t.stem for t in conversation] == ["2_scott_1_1_1"]
    with pytest.raises(CorpusError) as exc:
        discover_takes(v02, speakers=[7])
    text = str(exc.value)
    assert str(v02) in text and "speakers 7" in text and "types 0" in text


def test_flat_v01_layout_and_unparsed_names(tmp_path):
    stems = ["1_wayne_0_1_8", "1_wayne_0_81_86", "1_wayne_0_103_110", "1_wayne_0_111_118"]
    for stem in [*stems, "bvhb"]:
        _touch(tmp_path, f"{stem}.bvh", f"{stem}.wav")
    takes = discover_takes(tmp_path)
    assert [t.stem for t in takes] == stems  # "bvhb" is not a BEAT name: dropped under a filter
    everything = discover_takes(tmp_path, types=None)
    # The stem comes from Path.stem: str.strip(".bvh") would have eaten "bvhb" entirely.
    assert [t.stem for t in everything] == [*stems, "bvhb"]
    assert everything[-1].name is None


def test_nothing_found_errors(tmp_path):
    with pytest.raises(CorpusError, match="does not exist"):
        discover_takes(tmp_path / "missing")
    _touch(tmp_path, "2_scott_0_1_1.bvh")
    warnings: list[str] = []
    with pytest.raises(CorpusError) as exc:
        discover_takes(tmp_path, warn=warnings.append)
    assert "no usable take" in str(exc.value) and "lacks" in str(exc.value)
    assert len(warnings) == 1


def test_a_take_whose_wav_or_bvh_is_a_folder_says_so(tmp_path):
    _touch(tmp_path, "2_scott_0_1_1.bvh", "2_scott_0_1_1.wav")
    _touch(tmp_path, "2_scott_0_2_2.bvh")
    (tmp_path / "2_scott_0_2_2.wav").mkdir()  # it said "no audio (.wav) file"
    _touch(tmp_path / "2_scott_0_3_3.bvh", "inside.txt")  # a folder with files in it
    _touch(tmp_path, "2_scott_0_3_3.wav")
    _touch(tmp_path, "2_scott_0_4_4.wav")
    (tmp_path / "2_scott_0_4_4.TextGrid").mkdir()
    (tmp_path / "2_scott_0_5_5.wav").mkdir()
    warnings: list[str] = []
    takes = discover_takes(tmp_path, warn=warnings.append)
    assert [t.stem for t in takes] == ["2_scott_0_1_1"]  # the complete take is still used
    assert warnings == [
        f"take 2_scott_0_2_2 skipped: {tmp_path / '2_scott_0_2_2.wav'} is a folder, not an "
        "audio (.wav) file",
        f"take 2_scott_0_3_3 skipped: {tmp_path / '2_scott_0_3_3.bvh'} is a folder, not a BVH file",
        "take 2_scott_0_4_4 skipped: no BVH file",
        f"take 2_scott_0_5_5 skipped: no BVH file and {tmp_path / '2_scott_0_5_5.wav'} is a "
        "folder, not an audio (.wav) file",
    ]
    # a complete take whose transcript is a folder is used without one, and says so
    _touch(tmp_path, "2_scott_0_4_4.bvh")
    warnings.clear()
    takes = discover_takes(tmp_path, warn=warnings.append)
    assert [t.stem for t in takes] == ["2_scott_0_1_1", "2_scott_0_4_4"]
    assert takes[1].transcript is None
    assert (
        f"take 2_scott_0_4_4: {tmp_path / '2_scott_0_4_4.TextGrid'} is a folder, not a "
        "transcript; the take is used without one"
    ) in warnings


def test_duplicate_files_warn_once(tmp_path):
    _touch(tmp_path / "a", "2_scott_0_1_1.bvh", "2_scott_0_1_1.wav")
    _touch(tmp_path / "b", "2_scott_0_1_1.bvh")
    warnings: list[str] = []
    takes = scan_takes(tmp_path, warn=warnings.append)
    assert takes[0].bvh == tmp_path / "a" / "2_scott_0_1_1.bvh"
    assert len(warnings) == 1 and "2 .bvh files" in warnings[0]


def _takes(*stems: str) -> list[Take]:
    return [Take(s, parse_take_name(s), Path(f"{s}.bvh"), Path(f"{s}.wav"), None) for s in stems]


def _labels(split: dict[str, list[Take]]) -> dict[str, list[str]]:
    return {k: [t.label for t in v] for k, v in split.items()}


def test_beat_rule_four_hour_speaker():
    every = _takes(*[f"2_scott_0_{k}_{k}" for k in range(1, 119)])
    split = split_takes(every)
    assert set(split) == {"train", "val", "test", "unused"}
    assert not split["unused"]
    assert sum(len(v) for v in split.values()) == 118  # a partition of all 118 speech takes
    test = [t.name.start for t in split["test"]]
    val = [t.name.start for t in split["val"]]
    assert test == [*range(1, 9), 65, 73, 81, 87, 95, 103, 111]
    assert val == [*range(57, 65), 72, 80, 86, 94, 102, 110, 118]
    assert len(split["train"]) == 118 - 15 - 15
    conv = split_takes(_takes("2_scott_1_1_1", "2_scott_1_5_5", "2_scott_1_12_12"))
    assert _labels(conv) == {
        "train": ["2_scott_1_5_5"],
        "val": ["2_scott_1_12_12"],
        "test": ["2_scott_1_1_1"],
        "unused": [],
    }


def test_beat_rule_one_hour_speaker_halves():
    takes = _takes(
        "10_kieks_0_1_1",
        "10_kieks_0_5_5",
        "10_kieks_0_9_9",
        "10_kieks_0_65_65",
        "10_kieks_0_67_67",
        "10_kieks_1_1_1",
        "10_kieks_1_2_2",
        "10_kieks_1_4_4",
        "29_hanieh_1_4_4",
        "10_kieks_2_1_1",
    )
    split = split_takes(takes, rule="beat")
    assert _labels(split) == {
        "train": ["10_kieks_0_9_9", "10_kieks_1_2_2", "29_hanieh_1_4_4"],
        "val": ["10_kieks_0_5_5", "10_kieks_0_65_65[30s-end]", "10_kieks_1_1_1[300s-end]"],
        "test": ["10_kieks_0_1_1", "10_kieks_0_65_65[0s-30s]", "10_kieks_1_1_1[0s-300s]"],
        "unused": ["10_kieks_0_67_67", "10_kieks_1_4_4", "10_kieks_2_1_1"],
    }
    half = split["test"][1]
    assert half.span == (0.0, 30.0) and split["val"][1].span == (30.0, math.inf)
    assert half.wav == Path("10_kieks_0_65_65.wav")  # the same files, only the span differs


def test_beat_rule_on_v01_ranges():
    split = split_takes(
        _takes("1_wayne_0_1_8", "1_wayne_0_9_16", "1_wayne_0_57_64", "1_wayne_0_103_110", "x")
    )
    assert _labels(split) == {
        "train": ["1_wayne_0_9_16"],
        "val": ["1_wayne_0_57_64"],
        "test": ["1_wayne_0_1_8"],
        "unused": ["1_wayne_0_103_110", "x"],  # a mixed range, and a name the rule cannot read
    }


def test_qpgesture_rule():
    v01 = _takes("1_wayne_0_1_8", "1_wayne_0_81_86", "1_wayne_0_103_110", "1_wayne_0_111_118")
    assert _labels(split_takes(v01, rule="qpgesture")) == {
        "train": ["1_wayne_0_1_8"],
        "val": ["1_wayne_0_111_118"],
        "test": ["1_wayne_0_103_110"],
        "unused": ["1_wayne_0_81_86"],
    }
    # Parsed fields, not substrings: take 1103 or a speaker 103 is not the fear file.
    v02 = _takes("103_abc_0_1_1", "2_scott_0_81_81", "2_scott_0_103_103", "2_scott_0_111_111")
    assert _labels(split_takes(v02, rule="qpgesture")) == {
        "train": ["103_abc_0_1_1", "2_scott_0_81_81"],
        "val": ["2_scott_0_111_111"],
        "test": ["2_scott_0_103_103"],
        "unused": [],
    }


def test_split_file_lines(tmp_path):
    path = tmp_path / "split.txt"
    path.write_text(
        "# my split\n2_scott_0_1_1 train\n2_scott_0_2_2\tValidation\n\n2_scott_0_3_3 test\n"
    )
    warnings: list[str] = []
    takes = _takes("2_scott_0_1_1", "2_scott_0_2_2", "2_scott_0_3_3", "2_scott_0_4_4")
    split = split_takes(takes, rule=path, warn=warnings.append)
    assert _labels(split) == {
        "train": ["2_scott_0_1_1"],
        "val": ["2_scott_0_2_2"],
        "test": ["2_scott_0_3_3"],
        "unused": ["2_scott_0_4_4"],
    }
    assert len(warnings) == 1 and "1 takes are not listed" in warnings[0]
    assert "2_scott_0_4_4" in warnings[0]


def test_split_file_beat2_csv(tmp_path):
    path = tmp_path / "train_test_split.csv"
    path.write_text(
        "id,type\n2_scott_0_1_1,test\n2_scott_0_9_9,val\n2_scott_0_20_20,train\n"
        "2_scott_0_30_30,additional\n"
    )
    assert read_split_file(path) == {
        "2_scott_0_1_1": "test",
        "2_scott_0_9_9": "val",
        "2_scott_0_20_20": "train",
        "2_scott_0_30_30": "unused",
    }
    split = split_takes(_takes("2_scott_0_1_1", "2_scott_0_30_30"), rule=str(path))
    assert _labels(split)["test"] == ["2_scott_0_1_1"]
    assert _labels(split)["unused"] == ["2_scott_0_30_30"]


def test_split_file_errors(tmp_path):
    path = tmp_path / "split.txt"
    path.write_text("2_scott_0_1_1 train\n2_scott_0_2_2 holdout\n")
    with pytest.raises(CorpusError) as exc:
        split_takes([], rule=path)
    assert "line 2" in str(exc.value) and "'holdout'" in str(exc.value)
    assert str(path) in str(exc.value)
    path.write_text("2_scott_0_1_1 train\n2_scott_0_1_1 test\n")
    with pytest.raises(CorpusError, match="listed as train and as test"):
        read_split_file(path)
    path.write_text("2_scott_0_1_1 train extra\n")
    with pytest.raises(CorpusError, match="expected 'stem split'"):
        read_split_file(path)
    with pytest.raises(CorpusError, match="unknown split rule"):
        split_takes([], rule="beat2")
