"""The render API: :func:`render_video` (MP4 or GIF) and :func:`render_sheet` (a PNG), with the
checks of their inputs and outputs made before any work.

A motion shorter than the render (a shorter ``--compare`` file, or speech longer than the motion)
holds its last pose, and the caller is told through ``log``. Every output goes through
:mod:`qpg_cli.atomic`: an error or interruption never leaves a partial file.
"""

from __future__ import annotations

import math
import numbers
import os
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from ..atomic import atomic_path, check_writable
from ..audio import audio_info, load_audio
from ..errors import BvhError, InputError, OutputError
from ..layout import layout_of_skeleton
from ..outputs import check_outputs
from .canvas import VideoCanvas, mpl_classes, sheet_figure
from .ffmpeg import ffmpeg_exe, ffmpeg_pipe, gif_args, mp4_args, palette_args
from .geometry import audio_envelope, frame_count, frame_speed, key_pose_frames, positions_at
from .stick import LogFn, motion_load, stick_build

#: Default video frame size (width, height) in pixels.
VIDEO_SIZE = (960, 540)
#: Default contact-sheet size (width, height) in pixels.
SHEET_SIZE = (1600, 900)
#: Smallest and largest accepted frame sizes.
MIN_SIZE = (160, 90)
MAX_SIZE = (7680, 4320)
#: Accepted video frame rates.
FPS_RANGE = (1.0, 120.0)

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov")
GIF_SUFFIX = ".gif"

# GIF frame delays are whole centiseconds and players slow down delays under 2 cs.
_GIF_MAX_FPS = 50.0
# Frames sampled to build the GIF palette (the palette is made before the frames are streamed).
_GIF_PALETTE_FRAMES = 12


@dataclass(frozen=True)
class RenderReport:
    """What :func:`render_video` wrote.

    Attributes
    ----------
    path : Path
        The video or GIF.
    frames : int
        Video frames written; frame ``i`` shows time ``i / fps``.
    fps : float
    duration : float
        ``frames / fps`` seconds: the longest input (motion or speech), rounded up to a frame.
    size : tuple of int
        (width, height) in pixels.
    padding : tuple of (str, float)
        (label, seconds) for every motion that holds its last pose at the end because it is
        shorter than the longest input (only those padded by at least half a frame).
    audio_duration : float or None
        Length of the speech in seconds (the audio stream's length), None without audio.
    gif : bool
        Whether an animated GIF (no audio) was written instead of an MP4.
    """

    path: Path
    frames: int
    fps: float
    duration: float
    size: tuple[int, int]
    padding: tuple[tuple[str, float], ...]
    audio_duration: float | None
    gif: bool


def parse_size(text: str) -> tuple[int, int]:
    """Parse a frame size written ``WIDTHxHEIGHT``.

    Parameters
    ----------
    text : str
        e.g. ``"960x540"`` (``X`` and surrounding spaces accepted).

    Returns
    -------
    tuple of int
        (width, height) in pixels.

    Raises
    ------
    InputError
        When the text is not two positive integers joined by ``x``, or the size lies outside
        :data:`MIN_SIZE` .. :data:`MAX_SIZE`.
    """
    parts = str(text).strip().lower().split("x")
    hint = "write the size as WIDTHxHEIGHT, e.g. 960x540"
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise InputError(f"size {text!r} is not WIDTHxHEIGHT", hint=hint)
    size = (int(parts[0]), int(parts[1]))
    _size_check(size)
    return size


def _size_check(size: Sequence[int]) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise InputError(f"size {size!r} is not a (width, height) pair") from None
    if (w, h) != tuple(size):
        raise InputError(f"size {size!r} must be whole pixels")
    if not (MIN_SIZE[0] <= w <= MAX_SIZE[0] and MIN_SIZE[1] <= h <= MAX_SIZE[1]):
        raise InputError(
            f"size {w}x{h} is outside {MIN_SIZE[0]}x{MIN_SIZE[1]} .. {MAX_SIZE[0]}x{MAX_SIZE[1]}",
            hint="choose e.g. 960x540",
        )
    return w, h


def _words_clean(words: Any, *, log: LogFn) -> list[tuple[float, float, str]]:
    """(start, end, text) from Words, triples or a Transcript; untimed words are dropped."""
    words = getattr(words, "words", words)  # a whole Transcript
    if not words:
        return []
    out: list[tuple[float, float, str]] = []
    untimed = 0
    for n, w in enumerate(words, start=1):
        try:
            if hasattr(w, "start"):
                start, end, text = float(w.start), float(w.end), str(w.text)
            else:
                start, end, text = float(w[0]), float(w[1]), str(w[2])
        except (TypeError, ValueError, IndexError):
            raise InputError(f"word {n} is not (start, end, text): {w!r}") from None
        if not (math.isfinite(start) and math.isfinite(end)):
            untimed += 1
            continue
        if end < start or start < 0:
            raise InputError(f"word {n} ({text!r}) has an invalid span {start:.3f}-{end:.3f} s")
        if text.strip():
            out.append((start, end, text.strip()))
    if untimed:
        log(f"{untimed} word(s) without times are not drawn (align the transcript first)")
    out.sort(key=lambda w: w[0])
    return out


def _labels_make(paths: Sequence[Path], labels: Sequence[str] | None) -> list[str]:
    if labels is not None:
        labels = [str(x) for x in labels]
        if len(labels) != len(paths):
            raise InputError(f"{len(labels)} label(s) given for {len(paths)} motion file(s)")
        return labels
    names = [p.name for p in paths]
    if len(set(names)) < len(names):  # same file name in different folders
        names = [str(Path(p.parent.name) / p.name) for p in paths]
    return names


def _noop(_: str) -> None:
    pass


def _output_check(out: Path, *, gif: bool, inputs: Sequence[Path]) -> bool:
    """Validate the output name (before any work) and return whether it is a GIF."""
    if out.is_dir():
        check_writable(out)  # raises: is a folder
    suffix = out.suffix.lower()
    if suffix == GIF_SUFFIX:
        gif = True
    if gif and suffix != GIF_SUFFIX:
        raise OutputError("an animated GIF must be named .gif", path=out)
    if not gif and suffix not in VIDEO_SUFFIXES:
        raise OutputError(
            f"the video is written as MP4, so its name must end in {', '.join(VIDEO_SUFFIXES)}",
            path=out,
            hint="name it .mp4, or .gif for an animated GIF",
        )
    check_outputs([out], inputs)  # not an input (links and .. included), not a device
    check_writable(out)
    return gif


def render_video(
    motion_paths: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    *,
    audio: str | os.PathLike[str] | None = None,
    labels: Sequence[str] | None = None,
    words: Sequence[Any] | None = None,
    fps: float = 30,
    size: tuple[int, int] = VIDEO_SIZE,
    gif: bool = False,
    title: str | None = None,
    log: LogFn | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> RenderReport:
    """Render motions as a stick-figure video with the speech, or as an animated GIF.

    Parameters
    ----------
    motion_paths : sequence of path
        BVH files; the first is the main one, the others are compared with it. Each becomes a
        panel (front and side view), all in sync.
    out : path
        ``.mp4`` (also ``.m4v``/``.mov``: MP4 data) or ``.gif``.
    audio : path, optional
        Speech to mux (AAC) and to draw as a waveform on the time line; any format
        :func:`qpg_cli.audio.load_audio` decodes. Not muxed into a GIF.
    labels : sequence of str, optional
        One panel label per motion (default: the file names).
    words : sequence, optional
        :class:`qpg_cli.transcript.Word` objects or ``(start, end, text)`` triples (seconds),
        drawn on the time line and as a caption; words without times are skipped (logged).
    fps : float
        Video frame rate; frame ``i`` shows time ``i / fps``.
    size : tuple of int
        (width, height) in pixels; both even for MP4 (H.264 with yuv420p).
    gif : bool
        Write an animated GIF (also implied by a ``.gif`` name).
    title : str, optional
        Title line (default: the main file's name).
    log : callable, optional
        Called with one line per notable event (padding, no audio in a GIF, ...).
    progress : callable, optional
        Called as ``progress(done, total)`` after each video frame (e.g. to drive a progress bar).

    Returns
    -------
    RenderReport

    Raises
    ------
    InputError
        Bad size or fps, labels that do not match the files, words with invalid spans.
    BvhError
        A motion file that is missing, not a BVH or has no frames.
    AudioError
        Audio that is missing or cannot be decoded.
    OutputError
        An output that cannot be written (checked before rendering) or an ffmpeg failure; no
        partial file is left either way.
    """
    say = log or _noop
    paths = [Path(p) for p in motion_paths]
    if not paths:
        raise InputError("no motion file to render", hint="give at least one BVH file")
    out = Path(out)
    w, h = _size_check(size)
    if not (isinstance(fps, numbers.Real) and FPS_RANGE[0] <= fps <= FPS_RANGE[1]):
        raise InputError(f"fps {fps!r} is outside {FPS_RANGE[0]:g}..{FPS_RANGE[1]:g}")
    fps = float(fps)
    audio_path = None if audio is None else Path(audio)
    inputs = paths + ([audio_path] if audio_path is not None else [])
    gif = _output_check(out, gif=gif, inputs=inputs)
    if not gif and (w % 2 or h % 2):
        raise InputError(
            f"size {w}x{h}: H.264 video needs an even width and height",
            hint=f"use {w + w % 2}x{h + h % 2}",
        )
    label_list = _labels_make(paths, labels)
    word_list = _words_clean(words, log=say)
    ffmpeg_exe()  # a missing render extra fails before any work
    mpl_classes()

    sticks = [
        stick_build(motion_load(p, log=say), label=lab, path=p)
        for p, lab in zip(paths, label_list, strict=True)
    ]
    samples, sr = None, None
    if audio_path is not None:
        sr = audio_info(audio_path).sample_rate
        samples = load_audio(audio_path, sr=sr)
    audio_duration = None if samples is None or sr is None else samples.size / sr

    longest_motion = max(s.duration for s in sticks)
    content = max(longest_motion, audio_duration or 0.0)
    n_frames = frame_count(content, fps=fps)
    duration = n_frames / fps
    # Padding is measured against the longest input, not the render rounded up to whole frames.
    padding = []
    for stick in sticks:
        pad = content - stick.duration
        if pad >= 0.5 / fps:
            padding.append((stick.label, pad))
            say(
                f"{stick.label} lasts {stick.duration:.2f} s, the render {content:.2f} s: "
                f"its last pose is held for {pad:.2f} s"
            )
    if audio_duration is not None and audio_duration < longest_motion - 0.5 / fps:
        say(f"the speech ({audio_duration:.2f} s) ends before the motion ({longest_motion:.2f} s)")
    if gif and audio_path is not None:
        say("a GIF has no sound: the speech is only drawn on the time line")
    if gif and fps > _GIF_MAX_FPS:
        say(f"GIF players slow down frame rates above {_GIF_MAX_FPS:g} fps; consider fps=30")

    envelope = None
    if samples is not None and sr is not None:
        envelope = audio_envelope(samples, sr=sr, duration=duration, bins=max(16, w // 2))
    drawer = VideoCanvas(
        sticks,
        size=(w, h),
        duration=duration,
        title=title if title is not None else paths[0].name,
        words=word_list,
        envelope=envelope,
    )

    def frame(i: int) -> np.ndarray:
        t = i / fps
        times = np.array([t])
        poses = [positions_at(s.positions, src_fps=s.fps, times=times)[0] for s in sticks]
        return drawer.frame(t, poses)

    with tempfile.TemporaryDirectory(prefix="qpg-render-") as work, atomic_path(out) as tmp:
        work_dir = Path(work)
        if gif:
            # The palette must exist before the frames stream by: build it from a few of them.
            palette = work_dir / "palette.png"
            picks = np.linspace(0, n_frames - 1, _GIF_PALETTE_FRAMES).round().astype(int)
            with ffmpeg_pipe(
                palette_args((w, h), fps, palette), out=out, what="GIF palette"
            ) as write:
                for i in np.unique(picks):
                    write(frame(int(i)))
            args = gif_args((w, h), fps, palette, tmp)
            what = "GIF"
        else:
            audio_tmp = None
            if samples is not None and sr is not None:
                audio_tmp = work_dir / "speech.wav"
                sf.write(str(audio_tmp), samples, sr, subtype="FLOAT")
            args = mp4_args((w, h), fps, audio_tmp, tmp)
            what = "video"
        with ffmpeg_pipe(args, out=out, what=what) as write:
            for i in range(n_frames):
                write(frame(i))
                if progress is not None:
                    progress(i + 1, n_frames)
    return RenderReport(
        path=out,
        frames=n_frames,
        fps=fps,
        duration=duration,
        size=(w, h),
        padding=tuple(padding),
        audio_duration=audio_duration,
        gif=gif,
    )


def render_sheet(
    motion_path: str | os.PathLike[str],
    out_png: str | os.PathLike[str],
    *,
    poses: int = 8,
    size: tuple[int, int] = SHEET_SIZE,
    words: Sequence[Any] | None = None,
    title: str | None = None,
    log: LogFn | None = None,
) -> Path:
    """Render a contact sheet: key poses across the clip over a plot of the hands' speed.

    The clip is cut into ``poses`` equal parts and each part shows its stillest frame (lowest
    summed wrist speed: where a gesture holds), in a front view at one common scale. Below, the
    speed of both wrists (BEAT's ``RightHand``, ``LeftHand``, or SMPL-X's ``right_wrist``,
    ``left_wrist``; cm/s) over time, with each key pose marked and the words, when given, along
    the top.

    Parameters
    ----------
    motion_path : path
        A BVH file with those wrist joints.
    out_png : path
        ``.png`` file.
    poses : int
        Number of key poses, 1 to 32 (fewer when the clip has fewer frames).
    size : tuple of int
        (width, height) in pixels.
    words : sequence, optional
        :class:`qpg_cli.transcript.Word` objects or ``(start, end, text)`` triples.
    title : str, optional
        Title line (default: the file's name).
    log : callable, optional
        Called with one line per notable event.

    Returns
    -------
    Path
        ``out_png``.

    Raises
    ------
    InputError, BvhError, OutputError
        Bad size or pose count, an unusable BVH (also one without wrists), an unwritable output.
    """
    say = log or _noop
    path = Path(motion_path)
    out = Path(out_png)
    w, h = _size_check(size)
    if not (isinstance(poses, numbers.Integral) and 1 <= poses <= 32):
        raise InputError(f"poses {poses!r} must be a whole number from 1 to 32")
    if out.is_dir():
        check_writable(out)  # raises: is a folder
    if out.suffix.lower() != ".png":
        raise OutputError("a contact sheet is a PNG image: name it .png", path=out)
    check_outputs([out], [path])  # not the input (links and .. included), not a device
    check_writable(out)
    word_list = _words_clean(words, log=say)
    mpl_classes()  # a missing matplotlib fails before any work

    stick = stick_build(motion_load(path, log=say), label=path.name, path=path)
    try:
        hands = layout_of_skeleton(stick.names).hands
        wrists = [stick.point(name) for name in hands]  # right, left
    except ValueError:
        raise BvhError(
            "has no RightHand/LeftHand (or SMPL-X right_wrist/left_wrist) joints, so the hand "
            "speed cannot be plotted",
            path=path,
            hint="use a BEAT-style or SMPL-X skeleton",
        ) from None
    speed = frame_speed(stick.positions[:, wrists], fps=stick.fps)
    picks = key_pose_frames(speed, poses=poses)
    if len(picks) < poses:
        say(f"{path.name} has only {len(picks)} frame(s): showing {len(picks)} pose(s)")
    fig = sheet_figure(
        stick,
        picks=picks,
        speed=speed,
        words=word_list,
        size=(w, h),
        title=title if title is not None else path.name,
    )
    with atomic_path(out) as tmp:
        fig.canvas.draw()
        # No "Software" tag: the same inputs then give the same bytes under any matplotlib.
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})
    return out
