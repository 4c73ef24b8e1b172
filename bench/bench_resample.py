"""Time the rotation resampling of a BEAT2 take (30 -> 60 fps) with the SVD projection of the
interpolated rotations and with the closed form that replaced it (docs/history.md §11), and
measure by how much their results differ at other frame rates.

Usage: .venv/bin/python bench/bench_resample.py [--npz TAKE.npz] [--repeat 3]

The take is ``../shared/samples/beat2/2_scott_0_1_1.npz`` (63.5 s, 1906 frames) when it is
there, else a demo take of the same length (``--npz`` gives another); its skeleton is the
tests' synthetic SMPL-X model's (bone lengths change no timing). Per take, best of
``--repeat``: the build's two uses of it, the stored playback motion of the final write
(``build.final.take_motion``, every played-back joint) and the features stage's reading
(``motion_features`` of the 13 upper-body joints and the wrists' speed), each with the SVD and
with the closed form; then the largest angle between the two results at 30, 25, 50 and 24 ->
60 fps and 60 -> 24 fps, and how many float32 values differ. The load average is printed
before and after.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import qpg_cli.features as features
from qpg_cli.build.final import take_motion
from qpg_cli.build.takes import rest_template
from qpg_cli.constants import FEATURE_FPS
from qpg_cli.features import hand_speed, local_rotations, motion_features, resample_rotations
from qpg_cli.layout import BEAT2
from qpg_cli.rotations import rotation_project
from qpg_cli.smplx.beat2_npz import read_beat2_npz
from qpg_cli.smplx.convert import beat2_to_bvh

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from smplx_helpers import rest_joints

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "samples" / "beat2" / "2_scott_0_1_1.npz"
CLOSED = features.rotation_lerp


def svd_lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The resampling's projection before: the SVD of the linear mix."""
    wm = np.broadcast_to(np.asarray(w, dtype=np.float64), a.shape[:-2])[..., None, None]
    return rotation_project((1.0 - wm) * a + wm * b)


def use(kind: str) -> None:
    features.rotation_lerp = svd_lerp if kind == "svd" else CLOSED


def best_of(fn, repeat: int) -> tuple[float, object]:
    best, out = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def the_take(npz: Path | None, work: Path) -> Path:
    if npz is not None:
        return npz
    if SAMPLE.is_file():
        return SAMPLE
    from qpg_cli.demo_corpus import write_demo_corpus

    (stem,) = write_demo_corpus(work, speakers=1, takes=1, seconds=63.5, layout="beat2")
    return stem.with_suffix(".npz")


def angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle between rotations (radians), exact for tiny ones (arcsin of the axis part)."""
    r = np.swapaxes(a, -1, -2) @ b
    v = np.stack(
        (r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1])
    )
    return np.arcsin(np.clip(np.linalg.norm(v / 2.0, axis=0), 0.0, 1.0))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--npz", type=Path, help="a BEAT2 take [the real sample, or a demo take]")
    parser.add_argument("--repeat", type=int, default=3, help="runs per timing, best kept [3]")
    args = parser.parse_args()
    print(f"{os.cpu_count()} CPU(s), load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with tempfile.TemporaryDirectory(prefix="qpg-bench-resample-") as work:
        path = the_take(args.npz, Path(work))
        motion = beat2_to_bvh(read_beat2_npz(path), rest_joints=rest_joints())
    template = rest_template(motion.skeleton)
    joints = [
        j.name for j in template.skeleton.joints if j.parent >= 0 and j.name not in BEAT2.still
    ]
    n = int(motion.num_frames * FEATURE_FPS / 30)
    print(
        f"{path.name}: {motion.num_frames} frames at 30 fps ({motion.num_frames / 30:.1f} s), "
        f"{len(joints)} played-back joints"
    )

    def stored():
        return take_motion(
            motion, template, joints, start=0, n_frames=n, source=str(path), warn=lambda m: None
        )

    def featured():
        feats = motion_features(motion, fps=FEATURE_FPS, joints=BEAT2.upper_body)
        return feats, hand_speed(motion, fps=FEATURE_FPS, joints=BEAT2.hands)

    results = {}
    uses = (("stored playback motion (final write)", stored), ("features stage", featured))
    for name, fn in uses:
        times = {}
        for kind in ("svd", "closed"):
            use(kind)
            times[kind], results[(name, kind)] = best_of(fn, args.repeat)
        print(
            f"  {name:>38}: SVD {times['svd'] * 1e3:6.0f} ms, closed form "
            f"{times['closed'] * 1e3:6.0f} ms per take ({times['svd'] / times['closed']:.1f}x)"
        )
    a = results[("stored playback motion (final write)", "svd")]
    b = results[("stored playback motion (final write)", "closed")]
    print(
        f"  stored motion (float32 degrees): {np.count_nonzero(a != b)} of {a.size} values differ"
    )
    (fa, ha), (fb, hb) = (results[("features stage", k)] for k in ("svd", "closed"))
    print(
        f"  features (float32): {np.count_nonzero(fa != fb)} of {fa.size} values differ, by at "
        f"most {np.abs(fa - fb).max():.1e}; wrist speed: at most {np.abs(ha - hb).max():.1e} cm/s"
    )
    rot = local_rotations(motion)
    for src, dst in ((30, 60), (25, 60), (50, 60), (24, 60), (60, 24), (120, 60)):
        part = rot[: int(src * 20)]  # 20 s of the take read as if at src fps
        use("svd")
        old = resample_rotations(part, src_fps=src, dst_fps=dst)
        use("closed")
        new = resample_rotations(part, src_fps=src, dst_fps=dst)
        differ = np.count_nonzero(old.astype(np.float32) != new.astype(np.float32))
        print(
            f"  {src:3d} -> {dst} fps: largest angle between the results "
            f"{angles(old, new).max():.1e} rad; float32 entries differing {differ} of {old.size}"
        )
    print(f"load average at the end {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
