"""Transcript formats recognised by content, TextGrid writing, clipping to the audio."""

from __future__ import annotations

import json
import math

import pytest

from qpg_cli.errors import TranscriptError
from qpg_cli.transcript import (
    Transcript,
    Word,
    plain_words,
    read_transcript,
    sniff_transcript,
    write_textgrid,
)

LONG_TEXTGRID = '''File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0.0
xmax = 5
tiers? <exists>
size = 2
item []:
    item [1]:
        class = "IntervalTier"
        name = "phones"
        xmin = 0.0
        xmax = 5
        intervals: size = 1
        intervals [1]:
            xmin = 0.0
            xmax = 5
            text = "ah"
    item [2]:
        class = "IntervalTier"
        name = "words"
        xmin = 0.0
        xmax = 5
        intervals: size = 5
        intervals [1]:
            xmin = 0.0
            xmax = 1.47
            text = ""
        intervals [2]:
            xmin = 1.47
            xmax = 2.36
            text = "well"
        intervals [3]:
            xmin = 2.36
            xmax = 2.5
            text = "   "
        intervals [4]:
            xmin = 2.5
            xmax = 3.25
            text = "he said ""hi"""
        intervals [5]:
            xmin = 3.25
            xmax = 5
            text = ""
'''

SHORT_TEXTGRID = '''File type = "ooTextFile"
Object class = "TextGrid"

0
5
<exists>
2
"TextTier"
"events"
0
5
1
2.0
"beep"
"IntervalTier"
"words"
0
5
5
0
1.47
""
1.47
2.36
"well"
2.36
2.5
"   "
2.5
3.25
"he said ""hi"""
3.25
5
""
'''

EXPECTED = [Word(1.47, 2.36, "well"), Word(2.5, 3.25, 'he said "hi"')]


def test_textgrid_long(tmp_path):
    path = tmp_path / "a.TextGrid"
    path.write_text(LONG_TEXTGRID)
    tr = read_transcript(path)
    assert tr.format == "textgrid-long" and tr.timed
    assert list(tr.words) == EXPECTED  # the words tier, not the first tier; silences skipped
    assert tr.duration == 3.25
    assert tr.path == str(path)


def test_textgrid_short_and_utf16(tmp_path):
    path = tmp_path / "b.TextGrid"
    path.write_text(SHORT_TEXTGRID)
    tr = read_transcript(path)
    assert tr.format == "textgrid-short"
    assert list(tr.words) == EXPECTED
    # Praat saves UTF-16 as soon as a label is not ASCII.
    path16 = tmp_path / "c.TextGrid"
    path16.write_bytes(LONG_TEXTGRID.replace("well", "très").encode("utf-16"))
    assert read_transcript(path16).words[0].text == "très"


def test_textgrid_without_words_tier(tmp_path):
    path = tmp_path / "x.TextGrid"
    path.write_text(LONG_TEXTGRID.replace('name = "words"', 'name = "Speaker A"'))
    with pytest.raises(TranscriptError) as exc:
        read_transcript(path)
    text = str(exc.value)
    assert "no tier named 'words'" in text and "'phones'" in text and "'Speaker A'" in text
    assert str(path) in text and "\n" not in text


def test_textgrid_bad_times(tmp_path):
    path = tmp_path / "x.TextGrid"
    path.write_text(LONG_TEXTGRID.replace("xmax = 2.36", "xmax = 1.0"))
    with pytest.raises(TranscriptError, match="ends before it starts"):
        read_transcript(path)
    path.write_text(LONG_TEXTGRID.replace("xmax = 2.36", "xmax = abc"))
    with pytest.raises(TranscriptError, match="cannot parse"):
        read_transcript(path)
    path.write_text(LONG_TEXTGRID[:-200])
    with pytest.raises(TranscriptError, match="ends early"):
        read_transcript(path)


def test_write_textgrid_fills_gaps_and_round_trips(tmp_path):
    words = (Word(0.5, 1.25, "hello"), Word(1.25, 1.75, "big"), Word(2.0, 2.875, "world"))
    tr = Transcript(words, timed=True, format="tsv")
    path = tmp_path / "out.TextGrid"
    write_textgrid(path, tr, xmax=4.0)
    text = path.read_text()
    assert "intervals: size = 6" in text  # silence, hello, big, gap, world, silence
    back = read_transcript(path)
    assert back.format == "textgrid-long"
    assert back.words == words
    assert not list(tmp_path.glob(".*tmp"))  # atomic: no temporary file left
    with pytest.raises(ValueError, match="after xmax"):
        write_textgrid(tmp_path / "bad.TextGrid", tr, xmax=2.5)
    with pytest.raises(ValueError, match="untimed"):
        write_textgrid(tmp_path / "bad.TextGrid", Transcript((), False, "plain"), xmax=1.0)
    assert not (tmp_path / "bad.TextGrid").exists()


def test_gentle_sample(samples):
    tr = read_transcript(samples / "other" / "dsgplus_tts_align.gentle.json")
    assert tr.format == "gentle-json" and tr.timed
    assert len(tr.words) == 22
    assert tr.words[0] == Word(0.13, 0.43, "Nice")
    assert tr.words[-1] == Word(7.91, 8.45, "video")
    # "TTS" was not found in the audio: it takes [previous end, next start] and keeps its place.
    texts = [w.text for w in tr.words]
    assert texts[7:10] == ["a", "TTS", "synthesized"]
    tts = tr.words[8]
    assert tts.start == pytest.approx(1.9) and tts.end == pytest.approx(1.9)
    assert tts.start <= tr.words[9].start
    # Words aligned to <unk> keep the transcript's spelling.
    assert "DiffuseStyleGesture" in texts and "<unk>" not in texts


def _gentle(tmp_path, words):
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"transcript": "x", "words": words}))
    return read_transcript(path)


def test_gentle_unaligned_runs(tmp_path):
    ok = "success"
    words = [
        {"word": "lost", "case": "not-found-in-audio"},  # before any aligned word: dropped
        {"word": "one", "case": ok, "start": 1.0, "end": 2.0, "alignedWord": "one"},
        {"word": "two", "case": "not-found-in-audio"},
        {"word": "three", "case": "not-found-in-audio"},
        {"word": "four", "case": ok, "start": 3.0, "end": 3.5, "alignedWord": "four"},
        {"case": "not-found-in-transcript", "alignedWord": "um", "start": 3.5, "end": 3.6},
        {"word": "end", "case": "not-found-in-audio"},  # after the last aligned word: dropped
    ]
    tr = _gentle(tmp_path, words)
    assert list(tr.words) == [
        Word(1.0, 2.0, "one"),
        Word(2.0, 2.5, "two"),
        Word(2.5, 3.0, "three"),
        Word(3.0, 3.5, "four"),
    ]


def test_gentle_words_whose_times_are_no_numbers_are_placed_with_a_warning(tmp_path):
    ok = "success"
    words = [
        {"word": "early", "case": ok, "start": "abc", "end": 0.1},  # before every timed word
        {"word": "one", "case": ok, "start": 1.0, "end": 2.0},
        {"word": "two", "case": ok, "start": "abc", "end": 2.4},  # it refused the file
        {"word": "three", "case": ok, "start": 2.5, "end": True},
        {"word": "four", "case": ok, "start": 3.0, "end": 3.5},
    ]
    path = tmp_path / "g.json"
    path.write_text(json.dumps({"transcript": "x", "words": words}))
    warnings: list[str] = []
    tr = read_transcript(path, warn=warnings.append)
    # placed as gentle's unaligned words are: the gap between the timed neighbours, shared
    assert list(tr.words) == [
        Word(1.0, 2.0, "one"),
        Word(2.0, 2.5, "two"),
        Word(2.5, 3.0, "three"),
        Word(3.0, 3.5, "four"),
    ]
    assert warnings == [
        f"{path}: 3 word(s) have no numeric start and end, so they are timed from their "
        "neighbours, except 1 before the first or after the last timed word, which is left out "
        "(first: words[0] ('early'): start 'abc', end 0.1)"
    ]
    # with no timed word to place it by, the word is left out, and the warning says so
    path.write_text(json.dumps({"transcript": "x", "words": words[2:3]}))
    warnings.clear()
    assert read_transcript(path, warn=warnings.append).words == ()
    assert warnings == [
        f"{path}: 1 word(s) have no numeric start and end, so they are left out: no timed word "
        "lies both before and after them (first: words[0] ('two'): start 'abc', end 2.4)"
    ]


def test_gentle_errors(tmp_path):
    with pytest.raises(TranscriptError, match="ends before it starts"):
        _gentle(tmp_path, [{"word": "a", "case": "success", "start": 2.0, "end": 1.0}])
    facial = tmp_path / "2_scott_0_1_1.json"
    facial.write_text(json.dumps({"names": ["browDownLeft"], "frames": [{"weights": [0.1]}]}))
    with pytest.raises(TranscriptError, match="facial"):
        read_transcript(facial)
    broken = tmp_path / "broken.json"
    broken.write_text('{"words": [')
    with pytest.raises(TranscriptError, match="not valid JSON"):
        read_transcript(broken)


def test_tsv_sample(samples):
    tr = read_transcript(samples / "other" / "dsgplus_tts_align_process.tsv")
    assert tr.format == "tsv" and tr.timed
    assert len(tr.words) == 21
    assert tr.words[0] == Word(0.13, 0.43, "Nice")
    assert tr.words[-1] == Word(7.91, 8.45, "demo")
    assert tr.duration == 8.45


def test_tsv_tabs_header_and_errors(tmp_path):
    path = tmp_path / "w.txt"
    path.write_text("start\tend\tword\n0.5\t0.9\tgood morning\n\n1.0\t1.2\tall\n")
    tr = read_transcript(path)
    assert tr.format == "tsv"
    assert list(tr.words) == [Word(0.5, 0.9, "good morning"), Word(1.0, 1.2, "all")]
    path.write_text("0.5\t0.9\thi\n1.0\tx\tthere\n")
    with pytest.raises(TranscriptError, match="line 2: cannot parse the times"):
        read_transcript(path)
    path.write_text("0.5\t0.9\thi\n1.0\t0.8\tthere\n")
    with pytest.raises(TranscriptError, match="line 2 ends before it starts"):
        read_transcript(path)


def test_plain_sample(samples):
    tr = read_transcript(samples / "other" / "dsgplus_tts.txt")
    assert tr.format == "plain" and not tr.timed
    texts = [w.text for w in tr.words]
    assert texts[:5] == ["nice", "to", "meet", "you", "all"]
    assert "diffusestylegesture" in texts and texts[-1] == "video"
    assert len(texts) == 22
    assert all(math.isnan(w.start) and math.isnan(w.end) for w in tr.words)
    assert math.isnan(tr.duration)
    assert tr.clip(1.0) == (tr, 0)


def test_plain_words():
    assert plain_words("Don't stop—it's 2023, OK?! (Well-known.)") == [
        "don't",
        "stop",
        "it's",
        "2023",
        "ok",
        "well",
        "known",
    ]


def test_clip_drops_and_cuts():
    words = (Word(0.0, 1.0, "a"), Word(1.5, 2.5, "b"), Word(2.0, 3.0, "c"), Word(3.0, 4.0, "d"))
    tr = Transcript(words, timed=True, format="tsv")
    clipped, dropped = tr.clip(2.0)
    assert dropped == 2
    assert list(clipped.words) == [Word(0.0, 1.0, "a"), Word(1.5, 2.0, "b")]
    assert clipped.duration == 2.0
    assert tr.clip(10.0) == (tr, 0)


def test_other_beat_files_and_unreadable(tmp_path):
    semantic = tmp_path / "2_scott_0_1_1.txt"
    semantic.write_text("01_beat_align\t0\t3.119\t3.119\t0.1\n07_iconic_h\t3.1\t4.7\t1.6\t0.7\tx\n")
    assert sniff_transcript(semantic.read_text()) is None
    with pytest.raises(TranscriptError, match="semantic"):
        read_transcript(semantic)
    empty = tmp_path / "empty.txt"
    empty.write_text("  \n")
    with pytest.raises(TranscriptError, match="is empty"):
        read_transcript(empty)
    with pytest.raises(TranscriptError, match="does not exist"):
        read_transcript(tmp_path / "none.TextGrid")
    binary = tmp_path / "b.txt"
    binary.write_bytes(b"RIFF\x00\x00\xff\xfe\x00")
    with pytest.raises(TranscriptError, match="not"):
        read_transcript(binary)


def test_running_text_starting_with_numbers_is_plain(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("2023 2024 were good years.\nReally.\n")
    tr = read_transcript(path)
    assert tr.format == "plain"
    assert [w.text for w in tr.words] == ["2023", "2024", "were", "good", "years", "really"]
    chrono = tmp_path / "c.TextGrid"
    chrono.write_text('"Praat chronological TextGrid text file"\n0 5 ! Time domain.\n')
    with pytest.raises(TranscriptError, match="chronological"):
        read_transcript(chrono)
