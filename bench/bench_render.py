"""Time `qpg render` on a synthetic 24-s BEAT take (target: under 30 s at 960x540, 30 fps).

Usage: .venv/bin/python bench/bench_render.py [--seconds 24] [--size 960x540] [--fps 30]

Writes a BEAT-skeleton BVH (120 fps), 16 kHz speech-like noise and a word list to a temporary
folder, then times one plain render, one with a --compare panel, a GIF and a contact sheet, and
checks the video's frame count and length with ffmpeg.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import soundfile as sf

from qpg_cli.beat_skeleton import beat_skeleton
from qpg_cli.bvh import BvhMotion, write_bvh
from qpg_cli.render import parse_size, render_sheet, render_video


def take(seconds: float, *, fps: int, rng: np.random.Generator) -> BvhMotion:
    """Arms and head moving with a few incommensurate rhythms, like beat gestures."""
    skel = beat_skeleton()
    n = round(seconds * fps)
    t = np.arange(n) / fps
    values = np.zeros((n, skel.num_channels), dtype=np.float64)
    values[:, skel.rotation_columns("RightArm")[2]] = 65.0
    values[:, skel.rotation_columns("LeftArm")[2]] = -65.0
    for name in ("RightArm", "RightForeArm", "LeftArm", "LeftForeArm", "Spine2", "Neck", "Head"):
        cols = skel.rotation_columns(name)
        for c in cols:
            amp, hz, phase = rng.uniform(3, 25), rng.uniform(0.3, 1.6), rng.uniform(0, 2 * np.pi)
            values[:, c] += amp * np.sin(2 * np.pi * hz * t + phase)
    return BvhMotion(skel, 1.0 / fps, values.astype(np.float32))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=24.0)
    parser.add_argument("--size", default="960x540")
    parser.add_argument("--fps", type=float, default=30.0)
    args = parser.parse_args()
    size = parse_size(args.size)
    rng = np.random.default_rng(7)
    with tempfile.TemporaryDirectory(prefix="qpg-bench-render-") as work:
        d = Path(work)
        write_bvh(d / "main.bvh", take(args.seconds, fps=120, rng=rng))
        write_bvh(d / "other.bvh", take(args.seconds * 0.9, fps=60, rng=rng))
        sr = 16000
        n = round(args.seconds * sr)
        envelope = np.sin(2 * np.pi * 2.5 * np.arange(n) / sr) > 0
        sf.write(d / "speech.wav", (rng.normal(0, 0.2, n) * envelope).astype(np.float32), sr)
        starts = np.arange(0.2, args.seconds - 0.4, 0.38)
        words = [(s, s + 0.3, f"word{i}") for i, s in enumerate(starts)]

        runs = [
            ("video", dict(audio=d / "speech.wav", words=words), "main.mp4", ["main.bvh"]),
            (
                "video + compare",
                dict(audio=d / "speech.wav", words=words),
                "cmp.mp4",
                ["main.bvh", "other.bvh"],
            ),
            ("gif (480x270)", dict(size=(480, 270), words=words), "main.gif", ["main.bvh"]),
        ]
        print(
            f"{args.seconds:g}-s take, 75 joints at 120 fps, video {size[0]}x{size[1]} "
            f"at {args.fps:g} fps"
        )
        for name, kw, out, inputs in runs:
            kw = {"size": size, **kw}
            t0 = time.perf_counter()
            report = render_video([d / p for p in inputs], d / out, fps=args.fps, **kw)
            dt = time.perf_counter() - t0
            frames, secs = imageio_ffmpeg.count_frames_and_secs(str(report.path))
            print(
                f"{name:>16}: {dt:6.2f} s  ({report.frames} frames, "
                f"{1000 * dt / report.frames:5.1f} ms/frame, file {frames} frames "
                f"{secs:.2f} s, {report.path.stat().st_size / 1e6:.2f} MB)"
            )
        t0 = time.perf_counter()
        render_sheet(d / "main.bvh", d / "sheet.png", words=words)
        print(f"{'contact sheet':>16}: {time.perf_counter() - t0:6.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
