"""The ffmpeg side of a render: the binary, the pipe that takes raw frames, and its arguments.

Frames are piped as raw RGBA to the ffmpeg binary of ``imageio-ffmpeg``: H.264, yuv420p, AAC
speech in the same command and a fixed thread count, so that the same inputs give the same bytes;
a GIF is written in two passes (a palette from a few frames, then the frames through it).
"""

from __future__ import annotations

import contextlib
import subprocess
import tempfile
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OutputError, QpgError

# x264 output depends on its thread count; a fixed count keeps renders byte-identical everywhere.
_X264_THREADS = 2


def ffmpeg_exe() -> str:
    """Path of the ffmpeg binary (an optional dependency: qpg[render])."""
    # Imported here: imageio-ffmpeg is an optional extra, missing it is a QpgError with a hint.
    try:
        import imageio_ffmpeg
    except ImportError:
        raise QpgError(
            "video rendering needs imageio-ffmpeg, which is not installed",
            hint="pip install 'qpg[render]'",
        ) from None
    return imageio_ffmpeg.get_ffmpeg_exe()


@contextlib.contextmanager
def ffmpeg_pipe(args: list[str], *, out: Path, what: str) -> Iterator[Any]:
    """Run ffmpeg reading raw frames on stdin; yield a ``write(frame)`` function.

    Raises OutputError with ffmpeg's last message when it fails. The process never outlives the
    block (it is killed on errors and interrupts).
    """
    exe = ffmpeg_exe()
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(
            [exe, "-hide_banner", "-loglevel", "error", "-y", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=err,
        )

        def fail() -> OutputError:
            proc.wait()
            err.seek(0)
            lines = err.read().decode("utf-8", "replace").strip().splitlines()
            reason = lines[-1] if lines else f"exit status {proc.returncode}"
            return OutputError(f"ffmpeg could not write the {what}: {reason}", path=out)

        def write(frame: np.ndarray) -> None:
            try:
                proc.stdin.write(memoryview(np.ascontiguousarray(frame)).cast("B"))  # type: ignore[union-attr]
            except OSError:  # BrokenPipeError: ffmpeg has stopped
                raise fail() from None

        try:
            yield write
            with contextlib.suppress(OSError):
                proc.stdin.close()  # type: ignore[union-attr]
            if proc.wait() != 0:
                raise fail()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            with contextlib.suppress(OSError):
                proc.stdin.close()  # type: ignore[union-attr]


def _raw_input(size: tuple[int, int], fps: float) -> list[str]:
    rate = Fraction(fps).limit_denominator(1001)
    return [
        "-f", "rawvideo", "-pix_fmt", "rgba", "-s", f"{size[0]}x{size[1]}",
        "-framerate", f"{rate.numerator}/{rate.denominator}", "-i", "pipe:0",
    ]  # fmt: skip


def mp4_args(size: tuple[int, int], fps: float, audio: Path | None, tmp: Path) -> list[str]:
    """Arguments writing the piped frames (and ``audio``, as AAC) to the MP4 ``tmp``."""
    args = _raw_input(size, fps)
    if audio is not None:
        args += ["-i", str(audio)]
    args += ["-map", "0:v:0"]
    if audio is not None:
        args += ["-map", "1:a:0", "-c:a", "aac", "-b:a", "96k"]
    args += [
        # Convert with, and tag, BT.709 so that players show the drawn colours.
        "-vf", "scale=out_color_matrix=bt709:out_range=tv,setparams=color_primaries=bt709:"
        "color_trc=bt709:colorspace=bt709:range=tv,format=yuv420p",
        "-c:v", "libx264", "-preset", "fast", "-crf", "20", "-tune", "animation",
        "-pix_fmt", "yuv420p", "-threads", str(_X264_THREADS),
        "-map_metadata", "-1", "-fflags", "+bitexact", "-flags:v", "+bitexact",
        "-flags:a", "+bitexact", "-movflags", "+faststart", "-f", "mp4", str(tmp),
    ]  # fmt: skip
    return args


def palette_args(size: tuple[int, int], fps: float, palette: Path) -> list[str]:
    """Arguments building a GIF palette PNG from the piped frames."""
    return [
        *_raw_input(size, fps),
        "-vf", "palettegen=stats_mode=full", "-frames:v", "1", "-update", "1",
        "-f", "image2", str(palette),
    ]  # fmt: skip


def gif_args(size: tuple[int, int], fps: float, palette: Path, tmp: Path) -> list[str]:
    """Arguments writing the piped frames through ``palette`` to the GIF ``tmp``."""
    return [
        *_raw_input(size, fps), "-i", str(palette),
        "-lavfi", "[0:v][1:v]paletteuse=dither=bayer:bayer_scale=4",
        "-loop", "0", "-f", "gif", str(tmp),
    ]  # fmt: skip
