"""Decode time of each ``qpg match --decode`` mode, and what the stored playback motion costs.

For 24 s of speech (45 steps of 0.53 s), the database positions of every step are drawn at
random from the continuation starts (seeded), so that every step is a transition: the most
work playback can have. Each mode decodes them ``--repeat`` times in this process (the VQ-VAE
loaded once, as ``qpg serve`` and ``match-many`` hold it); the table gives the best, median and
range, and each mode's ratio to ``frames``. Then the database's ``/motion`` table: joints and
channels stored, bytes on disk, bytes per hour of motion.

Usage: ``.venv/bin/python bench/bench_decode.py [--db db/demo.h5] [--seconds 24] [--repeat 9]``.
Without the database, it builds the small one the tests use (tiny preset, 1 speaker, 10 takes
of 40 s) in a temporary folder first (minutes).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from qpg_cli.constants import CODES_PER_STEP, FEATURE_FPS, FRAMES_PER_CODE
from qpg_cli.database import motion_storage, open_database
from qpg_cli.decode import decode_motion, load_vqvae
from qpg_cli.options import DecodeMode


def _load() -> str:
    return " ".join(f"{x:.2f}" for x in os.getloadavg())


def _database(path: Path | None, folder: Path) -> Path:
    if path is not None and path.is_file():
        return path
    from qpg_cli.build import build_database
    from qpg_cli.demo_corpus import write_demo_corpus

    print(f"no database at {path}: building the tests' small one in {folder} (minutes)")
    corpus = folder / "demo"
    write_demo_corpus(corpus, speakers=1, takes=10, seconds=40.0, seed=0)
    out = folder / "demo.h5"
    build_database(corpus, out=out, preset="tiny", seed=0, progress=False)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--db", type=Path, default=Path("db/demo.h5"))
    parser.add_argument("--seconds", type=float, default=24.0)
    parser.add_argument("--repeat", type=int, default=9)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"bench_decode: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="qpg-bench-decode-") as tmp:
        path = _database(args.db, Path(tmp))
        with open_database(path) as db:
            rng = np.random.default_rng(args.seed)
            n_codes = -(-round(args.seconds * FEATURE_FPS) // FRAMES_PER_CODE)
            n_steps = -(-n_codes // CODES_PER_STEP)
            positions = rng.choice(db.candidates, size=n_steps)
            codes = np.concatenate([db.codes[p : p + CODES_PER_STEP] for p in positions])
            codes = codes[:n_codes]
            model = load_vqvae(db)
            print(
                f"database {path}: {len(db.codes)} codes, {len(db.motion_joints)} stored joints;"
                f" {args.seconds:g} s = {n_steps} steps, each a transition"
            )
            print(f"load average before: {_load()}")
            times: dict[str, list[float]] = {}
            cpu: dict[str, list[float]] = {}
            for mode in [m.value for m in DecodeMode]:
                decode_motion(  # warm: first reads, caches
                    db, codes, duration=args.seconds, mode=mode, positions=positions, model=model
                )
                runs, spent = [], []
                for _ in range(args.repeat):
                    t0, c0 = time.perf_counter(), time.process_time()
                    decode_motion(
                        db,
                        codes,
                        duration=args.seconds,
                        mode=mode,
                        positions=positions,
                        model=model,
                    )
                    runs.append(time.perf_counter() - t0)
                    spent.append(time.process_time() - c0)
                times[mode] = runs
                cpu[mode] = spent
            print(f"load average after:  {_load()}")
            base = min(times["frames"])
            print(f"\ndecode of {args.seconds:g} s, {args.repeat} repeats (s; cpu: process time)")
            print(
                f"{'mode':<8} {'best':>7} {'median':>7} {'range':>15} {'/frames':>8} "
                f"{'cpu best':>9}"
            )
            for mode, runs in times.items():
                print(
                    f"{mode:<8} {min(runs):7.3f} {statistics.median(runs):7.3f} "
                    f"{min(runs):7.3f}-{max(runs):.3f} {min(runs) / base:8.2f} "
                    f"{min(cpu[mode]):9.3f}"
                )
            print("target: frames under 0.2 s (on a busy machine, read the cpu column)")
            m = motion_storage(db)
            mb_per_hour = 1 / (m["hours"] * 1e6) if m["hours"] > 0 else 0.0  # bytes -> MB/h
            print(
                "\nstored motion: /motion/frames (float32 as read, gzip + shuffle) and "
                "/motion/keys (the search's join keys, float16)"
            )
            print(
                f"{len(m['joints'])} joints, {m['channels']} channels, {m['hours']:.3f} h: "
                f"{m['bytes'] / 1e6:.2f} MB on disk, {m['bytes_per_hour'] / 1e6:.1f} MB per "
                f"hour of motion: frames {m['frame_bytes'] * mb_per_hour:.1f} MB per hour "
                f"({m['frame_bytes'] * mb_per_hour / max(m['channels'], 1):.2f} per channel), "
                f"keys {m['key_bytes'] * mb_per_hour:.1f} MB per hour"
            )


if __name__ == "__main__":
    main()
