"""Time ``qpg build-db``'s feature extraction and a training epoch of each preset.

Usage: .venv/bin/python bench/bench_build.py [--quick] [--takes 3] [--seconds 60]
       [--presets tiny,cpu,paper] [--hours 1]

Writes a demo corpus (2 speakers × ``--takes`` takes of ``--seconds``) to a temporary folder, then:

1. **Feature extraction** (target: at least 100× faster than real time on 2 cores), as seconds of
   corpus per second of processing, best of two runs: the motion features (``read_bvh`` and
   ``motion_features``, in one process and in the build's 2 worker processes), the audio tokens
   (decoding the wav, the frame features, tokenizing with a tokenizer fitted beforehand, the
   per-code windows) and the text (reading the TextGrid, per-code contexts, the sentence
   embedding of the distinct contexts on 1 thread, as the build runs it, and on every core).
   Both audio tokenizers are timed: the default stroke tokenizer and the k-means one.
   librosa's first-use imports, fitting the audio tokenizers and loading the sentence model are
   printed apart: they do not grow with the corpus (the stroke tokenizer's fit does, up to its
   frame cap).
2. **Training** of the gesture VQ-VAE and the phase autoencoder of every preset, on the same
   windows cut from that corpus, the way ``build_database`` trains: one torch thread,
   flush-to-zero on. A few steps are timed after one warm-up epoch and extrapolated to an epoch
   of ``--hours`` of motion in 60-s takes (windows as the build cuts them: stride and mirroring of
   the preset), and to the preset's whole training (its epoch counts; validation passes, encoding
   and phase inference not included).

``--quick`` uses 2 takes per speaker of 30 s, one run, fewer steps, presets tiny and cpu (about a
minute).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import torch

from qpg_cli.audio import SAMPLE_RATE, load_audio
from qpg_cli.build import PRESETS, Preset
from qpg_cli.bvh import read_bvh
from qpg_cli.constants import FRAMES_PER_CODE
from qpg_cli.demo_corpus import write_demo_corpus
from qpg_cli.features import (
    FEATURE_FPS,
    hand_speed,
    mirror_features,
    motion_features,
    normalization_stats,
)
from qpg_cli.models import pae, vqvae
from qpg_cli.text import SentenceEmbedder, code_contexts, embed_unique
from qpg_cli.tokens.frames import frame_features
from qpg_cli.tokens.kmeans import KMeansAudioTokenizer
from qpg_cli.tokens.stroke import StrokeAudioTokenizer, stroke_targets
from qpg_cli.tokens.windows import audio_windows
from qpg_cli.transcript import read_transcript

VQ_LENGTH = 240  # frames per VQ-VAE training window (build/stages.py)
TAKE_SECONDS = 60.0  # BEAT speech takes last about a minute


def take_motion(bvh: Path) -> np.ndarray:
    """Stage 1 of the build for one take: read the BVH, 60-fps rotation features."""
    torch.set_num_threads(1)
    return motion_features(read_bvh(bvh), fps=FEATURE_FPS, path=bvh)


def timed(fn, repeat: int = 1):
    """Best seconds of ``repeat`` calls (other jobs on the machine only add time) and a result."""
    best, result = math.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result


def rate_line(name: str, corpus_s: float, seconds: float) -> str:
    return f"  {name:>42}: {seconds:6.2f} s  {corpus_s / seconds:8.0f}x real time"


# ----------------------------------------------------------------------------------------------
# 1. Feature extraction


def bench_features(stems: list[Path], corpus_s: float, *, repeat: int) -> list[np.ndarray]:
    """Print the feature extraction rates (best of ``repeat``); return every take's features."""
    bvhs = [s.with_suffix(".bvh") for s in stems]
    wavs = [s.with_suffix(".wav") for s in stems]
    grids = [s.with_suffix(".TextGrid") for s in stems]
    print(f"feature extraction on {len(stems)} takes, {corpus_s / 60:.1f} min of corpus:")

    dt_read, motions = timed(lambda: [read_bvh(p) for p in bvhs], repeat)
    dt_feat, feats = timed(lambda: [motion_features(m, fps=FEATURE_FPS) for m in motions], repeat)
    print(rate_line("read_bvh (120 fps, 75 joints)", corpus_s, dt_read))
    print(rate_line("motion_features (-> 60 fps, 135-d)", corpus_s, dt_feat))
    print(rate_line("motion, 1 process (read + features)", corpus_s, dt_read + dt_feat))
    workers = min(2, os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=workers) as pool:
        list(pool.map(take_motion, bvhs[:workers]))  # start-up of the workers, not timed
        dt, _ = timed(lambda: list(pool.map(take_motion, bvhs)), repeat)
    print(rate_line(f"motion, {workers} worker processes (build)", corpus_s, dt))

    dt_librosa, _ = timed(lambda: frame_features(np.zeros(1600, dtype=np.float32)))
    dt_load, audio = timed(lambda: [load_audio(p, sr=SAMPLE_RATE) for p in wavs], repeat)
    dt_fit, tokenizer = timed(
        lambda: KMeansAudioTokenizer.fit(iter(audio), seed=0, max_frames=20_000)
    )
    dt_ff, frames = timed(lambda: [frame_features(w) for w in audio], repeat)
    # tokenize = frame features + nearest-entry assignment of both groups
    dt_tok, tokens = timed(lambda: [tokenizer.tokenize(w) for w in audio], repeat)
    n_codes = [len(f) // FRAMES_PER_CODE for f in feats]
    dt_win, _ = timed(
        lambda: [audio_windows(t, n_codes=n) for t, n in zip(tokens, n_codes, strict=True)],
        repeat,
    )
    print(rate_line("load_audio (wav -> 16 kHz float)", corpus_s, dt_load))
    print(rate_line("frame_features (100 Hz, 30-d)", corpus_s, dt_ff))
    print(rate_line("tokenize (features + 2x320 assignment)", corpus_s, dt_tok))
    print(rate_line("audio_windows (11 symbols per code)", corpus_s, dt_win))
    print(
        rate_line("k-means tokens (load + tokenize + windows)", corpus_s, dt_load + dt_tok + dt_win)
    )
    print(f"  {'(librosa first-use imports)':>42}: {dt_librosa:6.2f} s  (once per process)")
    print(f"  {'(tokenizer k-means fit, 20k frames)':>42}: {dt_fit:6.2f} s  (once per build)")

    # the default tokenizer: taught by the takes' hand strokes, then a small MLP per frame
    teach = [
        (
            x,
            stroke_targets(
                x,
                hand_speed=hand_speed(motion, fps=FEATURE_FPS),
                fps=FEATURE_FPS,
                words=read_transcript(grid).words,
            ),
        )
        for x, motion, grid in zip(frames, motions, grids, strict=True)
    ]
    epochs = PRESETS["cpu"].stroke_epochs
    dt_sfit, stroke = timed(lambda: StrokeAudioTokenizer.fit(teach, epochs=epochs, seed=0))
    dt_stok, stokens = timed(lambda: [stroke.tokenize(w) for w in audio], repeat)
    dt_swin, _ = timed(
        lambda: [
            audio_windows(t, n_codes=n, entries=stroke.entries)
            for t, n in zip(stokens, n_codes, strict=True)
        ],
        repeat,
    )
    print(rate_line("tokenize (stroke: features + MLP)", corpus_s, dt_stok))
    dt_stroke = dt_load + dt_stok + dt_swin
    print(rate_line("stroke tokens (load + tokenize + windows)", corpus_s, dt_stroke))
    fit_label = f"(stroke tokenizer fit, {epochs} epochs)"
    print(f"  {fit_label:>42}: {dt_sfit:6.2f} s  (once per build)")

    def contexts() -> list[str]:
        out = []
        for path, n in zip(grids, n_codes, strict=True):
            out += code_contexts(list(read_transcript(path).words), n_codes=n)
        return out

    dt_ctx, strings = timed(contexts, repeat)
    threads = torch.get_num_threads()
    embedder = SentenceEmbedder()
    dt_model, _ = timed(lambda: embedder.embed([""]))  # imports and loads the model
    embed_unique(strings[:64], embedder)  # the first batches warm the model up
    rows = {}
    for n_threads in sorted({1, threads}):
        torch.set_num_threads(n_threads)
        dt, (vectors, _) = timed(lambda: embed_unique(strings, embedder), repeat)
        rows[n_threads] = dt
    torch.set_num_threads(threads)
    print(rate_line("read TextGrid + code_contexts", corpus_s, dt_ctx))
    for n_threads, dt in rows.items():
        label = f"embed {len(vectors)} distinct contexts, {n_threads} thr"
        print(rate_line(label, corpus_s, dt))
    print(rate_line("text (contexts + embedding, 1 thread)", corpus_s, dt_ctx + rows[1]))
    print(
        f"  {'(sentence model import + load + 1 string)':>42}: {dt_model:6.2f} s  (once per build)"
    )
    return feats


# ----------------------------------------------------------------------------------------------
# 2. Training epochs


def vq_windows_per_hour(cfg: Preset, hours: float) -> int:
    takes = hours * 3600 / TAKE_SECONDS
    per_take = (int(TAKE_SECONDS * FEATURE_FPS) - VQ_LENGTH) // cfg.vq_stride + 1
    return int(takes * per_take * (2 if cfg.mirror else 1))


def pae_windows_per_hour(cfg: Preset, hours: float) -> int:
    takes = hours * 3600 / TAKE_SECONDS
    return int(takes * math.ceil(TAKE_SECONDS * FEATURE_FPS / cfg.pae_stride))


def time_vqvae(cfg: Preset, windows: np.ndarray, steps: int) -> float:
    """Seconds per training step (batch of the preset), after a warm-up epoch."""
    n = cfg.vq_batch * steps
    data = np.resize(windows, (n, *windows.shape[1:]))  # repeats the windows if too few
    _, history = vqvae.train_vqvae(data, None, **{**cfg.vqvae_kwargs(), "epochs": 2}, seed=0)
    return history[-1]["seconds"] / steps


def time_pae(cfg: Preset, motion: np.ndarray, steps: int) -> float:
    """Seconds per PAE training step (batch of the preset), after a warm-up epoch."""
    frames = cfg.pae_batch * steps * cfg.pae_stride
    seq = np.resize(motion, (frames, motion.shape[1]))
    _, history = pae.train_pae([seq], None, **{**cfg.pae_kwargs(), "epochs": 2}, seed=0)
    return history[-1]["seconds"] / steps


def fmt_duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def bench_training(
    feats: list[np.ndarray], presets: list[str], *, hours: float, quick: bool
) -> None:
    mean, std = normalization_stats(iter(feats), min_std=0.01)
    norm = [((f - mean) / std).astype(np.float32) for f in feats]
    mirrored = [((mirror_features(f) - mean) / std).astype(np.float32) for f in feats]
    motion = np.concatenate(norm)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as build_database on the CPU
    torch.set_flush_denormal(True)
    print(
        f"training on windows of the same corpus, 1 torch thread, flush-to-zero (as build-db); "
        f"epochs extrapolated to {hours:g} h of motion in {TAKE_SECONDS:.0f}-s takes:"
    )
    print(
        f"{'':>6} {'model':>6} {'width':>5} {'batch':>5} {'steps':>5} {'s/step':>7} "
        f"{'windows/h':>9} {'epoch':>8} {'epochs':>6} {'training':>9}"
    )
    try:
        for name in presets:
            cfg = PRESETS[name]
            windows = vqvae.make_windows(
                norm + (mirrored if cfg.mirror else []), length=VQ_LENGTH, stride=cfg.vq_stride
            )
            if len(windows) == 0:
                raise SystemExit(f"takes shorter than {VQ_LENGTH} frames give no VQ-VAE window")
            vq_steps = {"tiny": 20, "cpu": 8, "paper": 1}.get(name, 4)
            pae_steps = {"tiny": 20, "cpu": 10, "paper": 4}.get(name, 4)
            if quick:
                vq_steps, pae_steps = max(1, vq_steps // 4), max(1, pae_steps // 4)
            t_vq = time_vqvae(cfg, windows, vq_steps)
            t_pae = time_pae(cfg, motion, pae_steps)
            n_vq = vq_windows_per_hour(cfg, hours)
            n_pae = pae_windows_per_hour(cfg, hours)
            epoch_vq = max(n_vq // cfg.vq_batch, 1) * t_vq
            epoch_pae = max(n_pae // cfg.pae_batch, 1) * t_pae
            rows = (
                (
                    "vq-vae",
                    cfg.vq_width,
                    cfg.vq_batch,
                    vq_steps,
                    t_vq,
                    n_vq,
                    epoch_vq,
                    cfg.vq_epochs,
                ),
                (
                    "pae",
                    cfg.pae_window,
                    cfg.pae_batch,
                    pae_steps,
                    t_pae,
                    n_pae,
                    epoch_pae,
                    cfg.pae_epochs,
                ),
            )
            for model, width, batch, steps, t, n, epoch, epochs in rows:
                print(
                    f"{name:>6} {model:>6} {width:5d} {batch:5d} {steps:5d} {t:7.3f} {n:9d} "
                    f"{fmt_duration(epoch):>8} {epochs:6d} {fmt_duration(epoch * epochs):>9}"
                )
            total = epoch_vq * cfg.vq_epochs + epoch_pae * cfg.pae_epochs
            print(f"{name:>6} {'total':>6} {'':>47} {fmt_duration(total):>9}")
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    print("  width: VQ-VAE channels, PAE window (frames); training = epoch x the preset's epochs")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller corpus, fewer steps")
    parser.add_argument("--takes", type=int, help="takes per speaker [3; 2 if --quick]")
    parser.add_argument("--seconds", type=float, help="seconds per take [60; 30 if --quick]")
    parser.add_argument("--presets", help="presets to train [tiny,cpu,paper; tiny,cpu if --quick]")
    parser.add_argument("--hours", type=float, default=1.0, help="corpus size of an epoch [1]")
    args = parser.parse_args()
    names = args.presets or ("tiny,cpu" if args.quick else "tiny,cpu,paper")
    presets = [p.strip() for p in names.split(",") if p.strip()]
    unknown = [p for p in presets if p not in PRESETS]
    if unknown:
        parser.error(f"unknown preset(s) {', '.join(unknown)}; choose from {', '.join(PRESETS)}")
    takes = args.takes or (2 if args.quick else 3)
    seconds = args.seconds or (30.0 if args.quick else 60.0)
    print(
        f"{os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}; "
        f"torch {torch.__version__} ({torch.get_num_threads()} threads)"
    )
    with tempfile.TemporaryDirectory(prefix="qpg-bench-build-") as work:
        dt, stems = timed(
            lambda: write_demo_corpus(Path(work), speakers=2, takes=takes, seconds=seconds)
        )
        corpus_s = len(stems) * seconds
        print(f"demo corpus: {len(stems)} takes x {seconds:g} s written in {dt:.1f} s")
        print()
        feats = bench_features(stems, corpus_s, repeat=1 if args.quick else 2)
    print()
    bench_training(feats, presets, hours=args.hours, quick=args.quick)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
