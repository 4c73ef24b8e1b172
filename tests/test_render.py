"""qpg render: stick-figure videos with the speech, GIFs and contact sheets."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from qpg_cli.bvh import BvhMotion, Joint, Skeleton, write_bvh
from qpg_cli.errors import AudioError, BvhError, InputError, OutputError
from qpg_cli.features import HAND_JOINTS, UPPER_BODY_JOINTS, hand_speed, motion_fps
from qpg_cli.render import canvas as canvas_mod
from qpg_cli.render import parse_size, render_sheet, render_video
from qpg_cli.render.geometry import frame_count, frame_speed, key_pose_frames, positions_at
from qpg_cli.render.stick import stick_build

# Rendering is an optional extra (qpg[render]).
imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
pytest.importorskip("matplotlib")

SIZE = (320, 180)
FFMPEG = imageio_ffmpeg.get_ffmpeg_exe()
ROOT = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
ROT = ("Xrotation", "Yrotation", "Zrotation")
# Rows of a 320x180 frame that hold only the stick figures (below the title, above the time line).
VIEW_ROWS = slice(20, 125)


def skeleton() -> Skeleton:
    """A small BEAT-like skeleton: the 15 upper-body joints, a finger, a head top and legs."""
    rows = [
        ("Hips", None, (0, 0, 0), None),
        ("Spine", "Hips", (0, 6, -2), None),
        ("Spine1", "Spine", (0, 12, -2), None),
        ("Spine2", "Spine1", (0, 12, -1), None),
        ("Spine3", "Spine2", (0, 12, 0), None),
        ("Neck", "Spine3", (0, 16, 1.6), None),
        ("Neck1", "Neck", (0, 3.5, 0.3), None),
        ("Head", "Neck1", (0, 3.4, 0.6), (0, 19, 0)),
        ("RightShoulder", "Spine3", (0, 11.6, 5.9), None),
        ("RightArm", "RightShoulder", (-19.5, 0, 0), None),
        ("RightForeArm", "RightArm", (-30.6, 0, 0), None),
        ("RightHand", "RightForeArm", (-25.5, 0, 0), None),
        ("RightHandIndex1", "RightHand", (-9, 0, 0.8), (-5, 0, 0)),
        ("LeftShoulder", "Spine3", (0, 11.6, 5.9), None),
        ("LeftArm", "LeftShoulder", (19.5, 0, 0), None),
        ("LeftForeArm", "LeftArm", (30.6, 0, 0), None),
        ("LeftHand", "LeftForeArm", (25.5, 0, 0), None),
        ("LeftHandIndex1", "LeftHand", (9, 0, 0.8), (5, 0, 0)),
        ("RightUpLeg", "Hips", (-8.2, 0, 0), None),
        ("RightLeg", "RightUpLeg", (0, -43, 0), (0, -43, 0)),
        ("LeftUpLeg", "Hips", (8.2, 0, 0), None),
        ("LeftLeg", "LeftUpLeg", (0, -43, 0), (0, -43, 0)),
    ]
    names = [r[0] for r in rows]
    joints = tuple(
        Joint(
            name,
            -1 if parent is None else names.index(parent),
            tuple(float(v) for v in offset),
            ROOT if parent is None else ROT,
            None if site is None else tuple(float(v) for v in site),
        )
        for name, parent, offset, site in rows
    )
    return Skeleton(joints)


def gesture(
    seconds: float, *, fps: float = 60, rng: np.random.Generator, still: bool = False
) -> BvhMotion:
    """Arms lowered from the T-pose and, unless ``still``, swinging; a little noise on the spine."""
    skel = skeleton()
    n = round(seconds * fps)
    t = np.arange(n) / fps
    values = np.zeros((n, skel.num_channels))
    values[:, skel.rotation_columns("RightArm")[2]] = 60.0
    values[:, skel.rotation_columns("LeftArm")[2]] = -60.0
    if not still:
        for name, amp, hz in (("RightArm", 35, 0.9), ("LeftForeArm", 50, 1.3), ("Head", 15, 0.5)):
            cols = skel.rotation_columns(name)
            values[:, cols[2]] += amp * np.sin(2 * np.pi * hz * t + rng.uniform(0, np.pi))
            values[:, cols[0]] += 0.5 * amp * np.sin(2 * np.pi * hz * 0.7 * t)
        values[:, skel.rotation_columns("Spine1")] += rng.normal(0, 0.5, (n, 3))
    return BvhMotion(skel, 1.0 / fps, values.astype(np.float32))


def bvh(path: Path, seconds: float, *, rng: np.random.Generator, **kw) -> Path:
    write_bvh(path, gesture(seconds, rng=rng, **kw))
    return path


def wav(path: Path, seconds: float, *, rng: np.random.Generator, sr: int = 16000) -> Path:
    """Noise in syllable-like bursts (PCM16)."""
    n = round(seconds * sr)
    t = np.arange(n) / sr
    y = rng.normal(0, 0.2, n) * (np.sin(2 * np.pi * 3 * t) > 0)
    sf.write(path, np.clip(y, -1, 1).astype(np.float32), sr, subtype="PCM_16")
    return path


def video_frames(path: Path, size: tuple[int, int] = SIZE) -> np.ndarray:
    """All frames of a video or GIF as (N, H, W, 3) uint8, decoded by ffmpeg."""
    cmd = [FFMPEG, "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    raw = subprocess.run(cmd, capture_output=True, check=True).stdout
    w, h = size
    return np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3)


def audio_seconds(path: Path) -> float:
    """Length of the first audio stream, decoded by ffmpeg."""
    cmd = [FFMPEG, "-v", "error", "-i", str(path), "-map", "0:a:0"]
    cmd += ["-f", "s16le", "-ac", "1", "-ar", "16000", "-"]
    pcm = subprocess.run(cmd, capture_output=True, check=True).stdout
    return len(pcm) / 2 / 16000


def stream_lines(path: Path) -> list[str]:
    res = subprocess.run([FFMPEG, "-hide_banner", "-i", str(path)], capture_output=True, text=True)
    return [ln for ln in res.stderr.splitlines() if "Stream #" in ln]


def leftovers(folder: Path) -> list[str]:
    """Temporary files an interrupted write would leave behind."""
    return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") or ".tmp" in p.name)


# ----------------------------------------------------------------------------------------------
# video


def test_video_has_frames_duration_and_speech(tmp_path, rng):
    motion = bvh(tmp_path / "take.bvh", 2.0, rng=rng)
    speech = wav(tmp_path / "take.wav", 2.5, rng=rng)
    logged: list[str] = []
    out = tmp_path / "out" / "take.mp4"
    words = [(0.1, 0.5, "so"), (0.6, 1.2, "this"), (1.3, 2.2, "works")]
    report = render_video(
        [motion], out, audio=speech, words=words, fps=30, size=SIZE, log=logged.append
    )
    # The speech is longer than the motion: the render lasts as long as the speech.
    assert report.frames == 75 and report.duration == pytest.approx(2.5)
    assert report.audio_duration == pytest.approx(2.5)
    assert imageio_ffmpeg.count_frames_and_secs(str(out)) == (75, pytest.approx(2.5))
    assert audio_seconds(out) == pytest.approx(2.5, abs=0.03)
    streams = stream_lines(out)
    assert any("Video: h264" in s and "yuv420p" in s and "320x180" in s for s in streams)
    assert any("Audio: aac" in s for s in streams)
    # The motion holds its last pose for the last half second, and the user is told.
    assert report.padding == (("take.bvh", pytest.approx(0.5)),)
    assert any("take.bvh" in m and "held" in m for m in logged)
    assert leftovers(out.parent) == []


def test_figure_is_drawn_and_moves_with_the_motion(tmp_path, rng):
    moving = render_video([bvh(tmp_path / "m.bvh", 2.0, rng=rng)], tmp_path / "m.mp4", size=SIZE)
    still = bvh(tmp_path / "s.bvh", 2.0, rng=rng, still=True)
    render_video([still], tmp_path / "s.mp4", size=SIZE)
    frames = video_frames(moving.path)[:, VIEW_ROWS].astype(np.int16)
    # Not blank: the white background carries dark strokes of the figure.
    assert (frames[0] < 128).any(axis=-1).sum() > 200
    motion_diff = np.abs(frames[0] - frames[30]).mean()
    static = video_frames(tmp_path / "s.mp4")[:, VIEW_ROWS].astype(np.int16)
    static_diff = np.abs(static[0] - static[30]).mean()
    assert (static[0] < 128).any(axis=-1).sum() > 200
    # Only the cursor and the clock change in a still take, and they lie outside the views.
    assert static_diff < 0.2
    assert motion_diff > 1.0


def test_same_inputs_give_the_same_bytes(tmp_path, rng):
    motion = bvh(tmp_path / "a.bvh", 1.0, rng=rng)
    speech = wav(tmp_path / "a.wav", 1.0, rng=rng)
    one = render_video([motion], tmp_path / "one.mp4", audio=speech, size=SIZE)
    two = render_video([motion], tmp_path / "two.mp4", audio=speech, size=SIZE)
    assert one.path.read_bytes() == two.path.read_bytes()


def test_compare_pads_the_shorter_file_with_its_last_pose(tmp_path, rng):
    a = bvh(tmp_path / "a.bvh", 2.0, rng=rng)
    b = bvh(tmp_path / "b.bvh", 1.0, fps=30, rng=rng)
    logged: list[str] = []
    report = render_video(
        [a, b], tmp_path / "cmp.mp4", labels=["main", "other"], size=SIZE, log=logged.append
    )
    assert report.frames == 60
    assert report.padding == (("other", pytest.approx(1.0)),)
    assert len(logged) == 1 and "other" in logged[0] and "1.00 s" in logged[0]
    frames = video_frames(report.path)[:, VIEW_ROWS].astype(np.int16)
    left, right = frames[..., 5:150, :], frames[..., 170:315, :]
    # After 1 s the second panel holds still while the main one keeps moving.
    assert np.abs(right[40] - right[55]).mean() < 0.2
    assert np.abs(right[5] - right[20]).mean() > 0.5
    assert np.abs(left[40] - left[55]).mean() > 0.5


def test_rounding_up_to_a_whole_frame_is_not_padding(tmp_path, rng):
    motion = tmp_path / "odd.bvh"
    write_bvh(motion, gesture(61 / 60, rng=rng))  # 61 frames at 60 fps: 1.017 s
    logged: list[str] = []
    done: list[tuple[int, int]] = []
    report = render_video(
        [motion],
        tmp_path / "odd.mp4",
        size=SIZE,
        log=logged.append,
        progress=lambda i, n: done.append((i, n)),
    )
    assert report.frames == 31 and report.padding == () and logged == []
    assert done == [(i, 31) for i in range(1, 32)]


def test_gif_has_every_frame_and_no_sound(tmp_path, rng):
    motion = bvh(tmp_path / "g.bvh", 1.5, rng=rng)
    speech = wav(tmp_path / "g.wav", 1.0, rng=rng)
    logged: list[str] = []
    report = render_video(
        [motion], tmp_path / "g.gif", audio=speech, size=(321, 181), log=logged.append
    )
    assert report.gif and report.frames == 45
    assert imageio_ffmpeg.count_frames_and_secs(str(report.path))[0] == 45
    assert not any("Audio" in s for s in stream_lines(report.path))
    assert any("no sound" in m for m in logged)
    frames = video_frames(report.path, (321, 181))
    assert (frames[0, VIEW_ROWS] < 128).any(axis=-1).sum() > 200


def test_interrupted_render_leaves_no_partial_file(tmp_path, rng, monkeypatch):
    motion = bvh(tmp_path / "a.bvh", 2.0, rng=rng)
    out = tmp_path / "out.mp4"
    out.write_bytes(b"previous render")
    drawn = []
    real_frame = canvas_mod.VideoCanvas.frame

    def frame(self, t, poses):
        drawn.append(t)
        if len(drawn) == 20:
            raise KeyboardInterrupt
        return real_frame(self, t, poses)

    monkeypatch.setattr(canvas_mod.VideoCanvas, "frame", frame)
    with pytest.raises(KeyboardInterrupt):
        render_video([motion], out, size=SIZE)
    assert out.read_bytes() == b"previous render"
    assert leftovers(tmp_path) == []


# ----------------------------------------------------------------------------------------------
# timing


def test_sixty_seconds_do_not_drift():
    # BEAT writes "Frame Time: 0.008333" for 120 fps; 60 s of it is 7200 frames.
    skel = skeleton()
    motion = BvhMotion(skel, 0.008333, np.zeros((7200, skel.num_channels), np.float32))
    src_fps = motion_fps(motion)
    n = frame_count(motion.num_frames / src_fps, fps=30)
    assert n == 1800
    # A motion whose x coordinate is its own time: each video frame must show time i / fps.
    clock = (np.arange(7200) / src_fps).astype(np.float64)
    pos = np.zeros((7200, 1, 3))
    pos[:, 0, 0] = clock
    shown = positions_at(pos, src_fps=src_fps, times=np.arange(n) / 30)[:, 0, 0]
    assert np.abs(shown - np.arange(n) / 30).max() < 1e-9
    # A rate that does not divide the video's (25 -> 30 fps) is interpolated, not rounded.
    pos25 = np.zeros((1500, 1, 3))
    pos25[:, 0, 0] = np.arange(1500) / 25
    times = np.arange(frame_count(60.0, fps=30)) / 30
    shown = positions_at(pos25, src_fps=25, times=times)[:, 0, 0]
    assert np.abs(shown - np.minimum(times, 1499 / 25)).max() < 1e-9
    assert shown[-1] == pytest.approx(1499 / 25)  # past the end: the last pose is held


def test_frame_count_rounds_to_whole_frames():
    assert frame_count(3.0, fps=30) == 90
    assert frame_count(3.01, fps=30) == 91
    assert frame_count(0.001, fps=30) == 1
    assert frame_count(63.908, fps=30) == 1918


# ----------------------------------------------------------------------------------------------
# contact sheet


def test_sheet_has_the_requested_size(tmp_path, rng):
    import matplotlib.image as mpimg

    motion = bvh(tmp_path / "s.bvh", 3.0, rng=rng)
    words = [(0.2, 0.8, "hello"), (1.0, 1.6, "there")]
    out = render_sheet(motion, tmp_path / "sheet.png", poses=6, size=(800, 450), words=words)
    image = mpimg.imread(out)
    assert image.shape[:2] == (450, 800)
    assert (image[..., :3] < 0.5).any(axis=-1).sum() > 1000  # figures, curves and text


def test_key_poses_are_where_the_hands_stop():
    t = np.linspace(0, 4, 401)
    speed = 1.0 + np.cos(2 * np.pi * t)  # the hands stop at 0.5, 1.5, 2.5 and 3.5 s
    picks = key_pose_frames(speed, poses=4)
    np.testing.assert_allclose(t[picks], [0.5, 1.5, 2.5, 3.5], atol=0.011)
    # A part where the hands never slow down shows its middle frame; never more poses than frames.
    assert key_pose_frames(np.arange(10.0), poses=2).tolist() == [2, 7]
    assert len(key_pose_frames(np.ones(3), poses=8)) == 3


def test_sheet_speed_is_the_stroke_tokens_hand_speed(rng):
    """One definition of the wrist speed: the sheet's per frame is hand_speed's, per wrist."""
    motion = gesture(1.0, rng=rng)
    stick = stick_build(motion, label="g", path=Path("g.bvh"))
    wrists = [stick.point(name) for name in HAND_JOINTS]
    speed = frame_speed(stick.positions[:, wrists], fps=stick.fps)
    assert speed.shape == (motion.num_frames, 2)
    # float32 stick positions against hand_speed's float64 forward kinematics
    np.testing.assert_allclose(speed[:-1].max(axis=1), hand_speed(motion), rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(speed[-1], speed[-2])  # the last frame: the speed into it
    assert frame_speed(stick.positions[:1, wrists], fps=stick.fps).tolist() == [[0.0, 0.0]]


def test_sheet_of_a_real_mocap_take(tmp_path, samples):
    take = samples / "other" / "zeggs_067_Speech_2_x_1_0_30fps.bvh"
    out = render_sheet(take, tmp_path / "zeggs.png", poses=4, size=(640, 360))
    assert out.stat().st_size > 10_000


def test_sheet_needs_wrists(tmp_path, rng):
    skel = Skeleton((Joint("Hips", -1, (0.0, 0.0, 0.0), ROOT), Joint("Spine", 0, (0, 10, 0), ROT)))
    write_bvh(tmp_path / "tiny.bvh", BvhMotion(skel, 1 / 30, np.zeros((5, 9), np.float32)))
    with pytest.raises(BvhError, match="RightHand"):
        render_sheet(tmp_path / "tiny.bvh", tmp_path / "tiny.png")
    assert not (tmp_path / "tiny.png").exists()


# ----------------------------------------------------------------------------------------------
# bad input


def test_parse_size():
    assert parse_size("960x540") == (960, 540)
    assert parse_size(" 1280X720 ") == (1280, 720)
    for bad in ("960", "960x", "x540", "960x540x2", "abc", "-960x540", "96.0x54", "0x540", "9x9"):
        with pytest.raises(InputError):
            parse_size(bad)


def test_not_a_bvh_is_refused_naming_the_file(tmp_path):
    fake = tmp_path / "notes.bvh"
    fake.write_text("just some words\n")
    with pytest.raises(BvhError) as err:
        render_video([fake], tmp_path / "x.mp4", size=SIZE)
    assert str(fake) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(BvhError, match="does not exist"):
        render_video([tmp_path / "missing.bvh"], tmp_path / "x.mp4", size=SIZE)
    assert not (tmp_path / "x.mp4").exists() and leftovers(tmp_path) == []


def test_audio_that_cannot_be_decoded(tmp_path, rng):
    motion = bvh(tmp_path / "a.bvh", 1.0, rng=rng)
    fake = tmp_path / "speech.wav"
    fake.write_text("RIFF? no, a text file")
    with pytest.raises(AudioError) as err:
        render_video([motion], tmp_path / "x.mp4", audio=fake, size=SIZE)
    assert str(fake) in str(err.value)
    assert not (tmp_path / "x.mp4").exists() and leftovers(tmp_path) == []


def test_unwritable_output_is_refused_before_rendering(tmp_path, rng):
    blocker = tmp_path / "file"
    blocker.write_text("a file where a folder should be")
    # The motion is not even a BVH: the output is checked first, before any work.
    with pytest.raises(OutputError) as err:
        render_video([blocker], blocker / "out.mp4", size=SIZE)
    assert "out.mp4" in str(err.value)
    with pytest.raises(OutputError, match="folder"):
        render_video([blocker], tmp_path, size=SIZE)
    with pytest.raises(OutputError, match=r"\.mp4"):
        render_video([blocker], tmp_path / "out.avi", size=SIZE)
    with pytest.raises(OutputError, match="input"):
        render_video([tmp_path / "x.mp4"], tmp_path / "x.mp4", size=SIZE)
    with pytest.raises(OutputError, match="png"):
        render_sheet(blocker, tmp_path / "sheet.jpg")


def test_bad_sizes_labels_and_words(tmp_path, rng):
    motion = bvh(tmp_path / "a.bvh", 1.0, rng=rng)
    with pytest.raises(InputError, match="even"):
        render_video([motion], tmp_path / "x.mp4", size=(321, 180))
    with pytest.raises(InputError):
        render_video([motion], tmp_path / "x.mp4", size=(10, 10))
    with pytest.raises(InputError, match="fps"):
        render_video([motion], tmp_path / "x.mp4", size=SIZE, fps=0)
    with pytest.raises(InputError, match="label"):
        render_video([motion], tmp_path / "x.mp4", size=SIZE, labels=["a", "b"])
    with pytest.raises(InputError, match="word 1"):
        render_video([motion], tmp_path / "x.mp4", size=SIZE, words=[(2.0, 1.0, "back")])
    with pytest.raises(InputError, match="poses"):
        render_sheet(motion, tmp_path / "x.png", poses=0)
    assert not (tmp_path / "x.mp4").exists() and not (tmp_path / "x.png").exists()


def test_untimed_words_are_skipped_and_said(tmp_path, rng):
    from qpg_cli.transcript import Word

    motion = bvh(tmp_path / "a.bvh", 1.0, rng=rng)
    logged: list[str] = []
    words = [Word(float("nan"), float("nan"), "hello"), Word(0.1, 0.4, "there")]
    render_video([motion], tmp_path / "w.mp4", size=SIZE, words=words, log=logged.append)
    assert any("without times" in m for m in logged)


def test_test_skeleton_has_the_upper_body_joints():
    assert set(UPPER_BODY_JOINTS) <= set(skeleton().names)
