"""`inspect` reports on BVH, audio, transcript files and corpus folders."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from qpg_cli.bvh import BvhMotion, Joint, Skeleton, read_bvh, write_bvh
from qpg_cli.bvh_header import bvh_summary
from qpg_cli.errors import InputError
from qpg_cli.inspection import channel_summary, inspect_paths

_ROT = ("Xrotation", "Yrotation", "Zrotation")
SKELETON = Skeleton(
    (
        Joint("Hips", -1, (0.0, 0.0, 0.0), ("Xposition", "Yposition", "Zposition", *_ROT)),
        Joint("Spine", 0, (0.0, 10.0, 0.0), _ROT),
        Joint("Head", 1, (0.0, 10.0, 0.0), ("Zrotation", "Yrotation", "Xrotation"), (0, 5, 0)),
    )
)


def _bvh(path: Path, frames: int, rng: np.random.Generator, *, fps: int = 30) -> Path:
    values = rng.normal(size=(frames, SKELETON.num_channels)).astype(np.float32)
    write_bvh(path, BvhMotion(SKELETON, 1.0 / fps, values))
    return path


def _wav(path: Path, seconds: float, rng: np.random.Generator) -> Path:
    sf.write(path, 0.1 * rng.standard_normal(int(seconds * 16000)), 16000, subtype="PCM_16")
    return path


def test_bvh_sample_report_and_frames_warning(samples):
    path = samples / "beat" / "2_scott_0_1_1.bvh_rot_vis.bvh"
    lines = inspect_paths([path])
    assert lines[0] == f"{path}: BVH motion"
    assert "  joints: 75 (13 End Sites), channels: 228" in lines
    assert "  channel orders: 74 joints XYZ, root XYZ+position" in lines
    assert any("frames: 957" in ln and "Frame Time 0.008333" in ln for ln in lines)
    warning = [ln for ln in lines if "WARNING" in ln]
    assert len(warning) == 1 and "7669" in warning[0] and "957 motion lines" in warning[0]
    # With a warn callable the warning goes there instead of into the report.
    sent: list[str] = []
    quiet = inspect_paths([path], warn=sent.append)
    assert len(sent) == 1 and "7669" in sent[0]
    assert not any("WARNING" in ln for ln in quiet)


def test_zeggs_channel_order(samples):
    lines = inspect_paths([samples / "other" / "zeggs_067_Speech_2_x_1_0_30fps.bvh"])
    assert "  channel orders: 74 joints ZYX, root ZYX+position" in lines
    assert any("30.000 fps" in ln and "frames: 2065" in ln for ln in lines)
    assert not any("WARNING" in ln for ln in lines)


def test_audio_and_transcript_reports(samples):
    mp3 = samples / "beat" / "2_scott_0_103_103_28s.mp3-named-wav.wav"
    pcm = samples / "beat" / "2_scott_0_103_103.wav"
    gentle = samples / "other" / "dsgplus_tts_align.gentle.json"
    plain = samples / "other" / "dsgplus_tts.txt"
    lines = inspect_paths([mp3, pcm, gentle, plain])
    text = "\n".join(lines)
    assert f"{mp3}: audio\n  format: MP3, subtype: MPEG_LAYER_III" in text
    assert "note: the content is MP3 although the name ends in .wav" in text
    assert "sample rate: 44100 Hz, channels: 2, duration: 28.680 s" in text
    assert f"{pcm}: audio\n  format: WAV, subtype: PCM_16" in text
    assert "sample rate: 16000 Hz, channels: 1, duration: 57.000 s (912000" in text
    assert f"{gentle}: transcript\n  format: gentle-json, words: 22, span: 0.130-8.450 s" in text
    assert f"{plain}: transcript\n  format: plain, words: 22, no times" in text


def test_bvh_summary_matches_full_read(tmp_path, rng):
    path = _bvh(tmp_path / "m.bvh", 37, rng)
    text = path.read_text().replace("Frames: 37", "Frames: 40") + "\n\n"
    path.write_text(text)
    summary = bvh_summary(path)
    motion = read_bvh(path)
    assert summary.frames == motion.num_frames == 37
    assert summary.header_frames == 40
    assert summary.frame_time == pytest.approx(1 / 30, rel=1e-5)
    assert summary.skeleton.same_topology(SKELETON)
    assert channel_summary(SKELETON) == "1 joint XYZ, 1 joint ZYX, root XYZ+position"


def test_folder_report(tmp_path, rng):
    root = tmp_path / "corpus"
    spk = root / "2"
    spk.mkdir(parents=True)
    _bvh(spk / "2_scott_0_1_1.bvh", 60, rng)  # 2.0 s
    _wav(spk / "2_scott_0_1_1.wav", 2.5, rng)  # within 1 s: fine
    (spk / "2_scott_0_1_1.tsv").write_text("0.1\t0.4\thello\n")
    _bvh(spk / "2_scott_0_2_2.bvh", 60, rng)
    _wav(spk / "2_scott_0_2_2.wav", 4.0, rng)  # 2 s longer than its motion
    _bvh(spk / "2_scott_0_9_9.bvh", 30, rng)  # audio missing
    bad = _bvh(spk / "2_scott_0_10_10.bvh", 30, rng)
    bad.write_text(bad.read_text().replace("Frames: 30", "Frames: 31"))
    _wav(spk / "2_scott_0_10_10.wav", 1.0, rng)
    lines = inspect_paths([root])
    text = "\n".join(lines)
    assert lines[0].startswith(f"{root}: corpus folder, 4 takes (3 with BVH and audio, 1 with")
    assert "  speaker 2 scott: type 0: 4 takes" in lines
    assert "  split (beat rule, complete takes): train 1, val 0, test 2, unused 0" in lines
    assert "  missing audio: 1 take (2_scott_0_9_9)" in lines
    assert "missing transcript: 3 takes" in text
    mismatch = [ln for ln in lines if "WARNING" in ln and "apart" in ln]
    assert len(mismatch) == 1
    assert "2_scott_0_2_2" in mismatch[0] and "audio 4.000 s vs BVH 2.000 s" in mismatch[0]
    header = [ln for ln in lines if "WARNING" in ln and "Frames: header" in ln]
    assert len(header) == 1 and "2_scott_0_10_10.bvh" in header[0]
    assert "  lengths: 2 of 3 takes have audio and BVH within 1 s" in lines


def test_folder_report_says_when_a_takes_wav_or_bvh_is_a_folder(tmp_path, rng):
    _bvh(tmp_path / "2_scott_0_1_1.bvh", 30, rng)
    (tmp_path / "2_scott_0_1_1.wav").mkdir()  # it said "missing audio: 1 take (2_scott_0_1_1)"
    (tmp_path / "2_scott_0_2_2.bvh").mkdir()
    _wav(tmp_path / "2_scott_0_2_2.wav", 1.0, rng)
    lines = inspect_paths([tmp_path])
    assert lines[0].startswith(f"{tmp_path}: corpus folder, 2 takes (0 with BVH and audio")
    assert (
        f"  missing audio: 1 take (2_scott_0_1_1: {tmp_path / '2_scott_0_1_1.wav'} is a folder)"
    ) in lines
    assert (
        f"  missing BVH: 1 take (2_scott_0_2_2: {tmp_path / '2_scott_0_2_2.bvh'} is a folder)"
    ) in lines


def test_folder_with_unreadable_take_still_reports(tmp_path, rng):
    _wav(tmp_path / "2_scott_0_1_1.wav", 1.0, rng)
    (tmp_path / "2_scott_0_1_1.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    lines = inspect_paths([tmp_path])
    assert any("WARNING" in ln and "2_scott_0_1_1" in ln for ln in lines)
    assert "  lengths: 0 of 1 take have audio and BVH within 1 s" in lines


def test_bad_paths(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        inspect_paths([tmp_path / "nothing.bvh"])
    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(InputError) as exc:
        inspect_paths([junk])
    assert "neither a BVH file, nor audio, nor a transcript" in str(exc.value)
    assert "\n" not in str(exc.value)
