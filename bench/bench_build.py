"""Time ``qpg build-db``'s feature extraction and a training epoch of each preset; with
``--hours``, the peak memory and wall time of whole builds against the corpus size.

Usage: .venv/bin/python bench/bench_build.py [--quick] [--takes 3] [--seconds 60]
       [--presets tiny,cpu,paper] [--epoch-hours 1]
       .venv/bin/python bench/bench_build.py --hours 0.25,0.5,1,2 [--presets cpu]
       [--work DIR] [--src DIR] [--repeat 1] [--epochs N] [--layout beat2 [--smplx-model M]]
       [--target-hours H]
       .venv/bin/python bench/bench_build.py --per-speaker DB CORPUS

Writes a demo corpus (2 speakers × ``--takes`` takes of ``--seconds``) to a temporary folder, then:

1. **Feature extraction** (target: at least 100× faster than real time on 2 cores), as seconds of
   corpus per second of processing, best of two runs: the motion features (``read_bvh`` and
   ``motion_features``, in one process and in the build's 2 worker processes), the audio tokens
   (decoding the wav, the frame features, tokenizing with a tokenizer fitted beforehand, the
   per-code windows) and the text (reading the TextGrid, per-code contexts, and embedding the
   distinct contexts with the numpy sentence model on one BLAS thread, as the build does).
   Both audio tokenizers are timed: the default stroke tokenizer and the k-means one.
   librosa's first-use imports, fitting the audio tokenizers and loading the sentence model are
   printed apart: they do not grow with the corpus (the stroke tokenizer's fit does, up to its
   frame cap).
2. **Training** of the gesture VQ-VAE and the phase autoencoder of every preset, on the same
   windows cut from that corpus, the way ``build_database`` trains: one torch thread,
   flush-to-zero on. A few steps are timed after one warm-up epoch and extrapolated to an epoch
   of ``--hours`` of motion in 60-s takes (windows as the build cuts them: stride and mirroring of
   the preset), and to the preset's whole training (the epochs the build trains on that many
   windows: the preset's, fewer beyond its training budget; validation passes, encoding and
   phase inference not included).

``--quick`` uses 2 takes per speaker of 30 s, one run, fewer steps, presets tiny and cpu (about a
minute).

3. **Whole builds** (``--hours H1,H2,...``, instead of 1, 2 and 4): for each preset (default cpu)
   and corpus size, ``build_database`` in a fresh process on H hours of 60-s demo takes (three
   speakers, the demo corpus's own split; the largest corpus is written once, under ``--work``
   or a temporary folder, and the smaller ones are links to its first takes per speaker, the
   takes ``qpg demo-corpus`` would write for that size). Per stage and for the final write: wall
   seconds and peak resident memory (``VmHWM`` of the build process, reset before each step
   through ``/proc/self/clear_refs``; the feature worker processes' own peak apart). Then per
   preset the growth of the peak per hour of corpus (least squares over the sizes) and the
   extrapolation to 76 h (all of BEAT) and to a 4-h speaker, and stage by stage to
   ``--target-hours`` (default 76; 60 with ``--layout beat2``), in minutes, with the load
   average of the rows it is fitted on. ``--layout beat2`` builds the demo corpus in BEAT2's
   layout instead (SMPL-X npz at 30 fps, the csv's split; BEAT2 English is about 60 h), with
   ``--smplx-model`` (default: the tests' synthetic model file, written into the work folder;
   the real model's numbers change no timing). ``--src DIR`` puts another source
   tree first on the child's path (e.g. a checkout of an earlier commit), so that two versions
   can be measured side by side in one run; ``--repeat N`` builds each row N times (best wall
   time, highest peak); ``--epochs N`` overrides the preset's epochs (the memory does not depend
   on them, so large sizes can be measured quickly; the wall times are then not a build's).
4. **One speaker, two ways** (``--per-speaker DB CORPUS``, instead of 1 to 3): for each speaker
   of DB (built from CORPUS), a database of that speaker alone on DB's models
   (``build_database(models_from=DB, speakers=[s])``): its size and build time, and the search
   of a held-out take of that speaker in DB with ``speaker=s`` and in the small database
   (loading the tables, the first search, the best of 3 warm ones), and whether both chose the
   same codes.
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
from qpg_cli.build.presets import budget_epochs
from qpg_cli.bvh import read_bvh
from qpg_cli.constants import FEATURE_FPS, FRAMES_PER_CODE
from qpg_cli.demo_corpus import write_demo_corpus
from qpg_cli.demo_corpus.plan import demo_takes
from qpg_cli.features import (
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

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_match import json_child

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
    embedder = SentenceEmbedder()
    dt_model, _ = timed(lambda: embedder.embed([""]))  # imports and loads the model
    embed_unique(strings[:64], embedder)  # the first batches warm the model up
    # the numpy sentence model runs on one BLAS thread whatever the machine (qpg_cli.blas)
    dt_embed, (vectors, _) = timed(lambda: embed_unique(strings, embedder), repeat)
    print(rate_line("read TextGrid + code_contexts", corpus_s, dt_ctx))
    print(rate_line(f"embed {len(vectors)} distinct contexts", corpus_s, dt_embed))
    print(rate_line("text (contexts + embedding)", corpus_s, dt_ctx + dt_embed))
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
            # the epochs the build trains on that many windows (the preset's training budget)
            vq_epochs = budget_epochs(cfg.vq_epochs, n_vq, cfg.vq_max_windows)
            pae_epochs = budget_epochs(cfg.pae_epochs, n_pae, cfg.pae_max_windows)
            rows = (
                (
                    "vq-vae",
                    cfg.vq_width,
                    cfg.vq_batch,
                    vq_steps,
                    t_vq,
                    n_vq,
                    epoch_vq,
                    vq_epochs,
                ),
                (
                    "pae",
                    cfg.pae_window,
                    cfg.pae_batch,
                    pae_steps,
                    t_pae,
                    n_pae,
                    epoch_pae,
                    pae_epochs,
                ),
            )
            for model, width, batch, steps, t, n, epoch, epochs in rows:
                print(
                    f"{name:>6} {model:>6} {width:5d} {batch:5d} {steps:5d} {t:7.3f} {n:9d} "
                    f"{fmt_duration(epoch):>8} {epochs:6d} {fmt_duration(epoch * epochs):>9}"
                )
            total = epoch_vq * vq_epochs + epoch_pae * pae_epochs
            print(f"{name:>6} {'total':>6} {'':>47} {fmt_duration(total):>9}")
    finally:
        torch.set_num_threads(threads)
        torch.set_flush_denormal(False)
    print(
        "  width: VQ-VAE channels, PAE window (frames); training = epoch x the epochs the build "
        "trains (the preset's, fewer beyond its training budget)"
    )


# ----------------------------------------------------------------------------------------------
# 3. Whole builds against the corpus size

#: Speakers of the whole-build corpora (takes of 60 s spread over them).
BUILD_SPEAKERS = 3
#: The stages timed, in the order they run, then the final write.
STEPS = ("features", "vqvae", "phase", "audio", "text", "final")

#: Runs in a fresh interpreter: one build, each stage and the final write timed, with its peak
#: resident memory (VmHWM reset before each through /proc/self/clear_refs). Prints one JSON line.
#: The feature workers' peak is that of the largest child (RUSAGE_CHILDREN, after they exit).
CHILD = r"""
import json, os, resource, sys, time
from qpg_cli.build import api, stages

def status(key):
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    return 0

def reset():
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")

steps = {}

def timed(name, fn):
    def run(*args, **kwargs):
        reset()
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            steps[name] = {"seconds": time.perf_counter() - t0, "peak": status("VmHWM"),
                           "after": status("VmRSS")}
    return run

for name, fn in list(stages._STAGE_FUNCTIONS.items()):
    stages._STAGE_FUNCTIONS[name] = timed(name, fn)
api.write_final = timed("final", api.write_final)
corpus, out, preset, epochs, model = sys.argv[1:6]
started = status("VmRSS")
t0 = time.perf_counter()
api.build_database(corpus, out=out, preset=preset, epochs=int(epochs) if epochs else None,
                   smplx_model=model or None, progress=False, warn=lambda m: None)
total = time.perf_counter() - t0
# (ru_maxrss follows the resets: the build's peak is its steps' highest)
print(json.dumps({
    "steps": steps, "seconds": total, "base": started,
    "peak": max([status("VmHWM")] + [step["peak"] for step in steps.values()]),
    "workers": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024,
    "db_bytes": os.path.getsize(out),
}))
"""


def takes_per_speaker(hours: float) -> int:
    """Takes of 60 s per speaker for ``hours`` of corpus over :data:`BUILD_SPEAKERS`."""
    return max(3, math.ceil(hours * 3600 / TAKE_SECONDS / BUILD_SPEAKERS))


def build_corpus(work: Path, hours: list[float], *, layout: str = "beat") -> Path:
    """The largest corpus, written once into ``work/full`` (``work/full-beat2`` in BEAT2's
    layout; kept between runs)."""
    full = work / ("full" if layout == "beat" else f"full-{layout}")
    takes = takes_per_speaker(max(hours))
    written = [int(p.name.rsplit("-", 1)[1]) for p in full.glob(".complete-*")]
    if not any(n >= takes for n in written):  # a larger corpus written earlier also serves
        done = full / f".complete-{takes}"
        t0 = time.perf_counter()
        write_demo_corpus(
            full, speakers=BUILD_SPEAKERS, takes=takes, seconds=TAKE_SECONDS, layout=layout
        )
        for old in full.glob(".complete-*"):
            old.unlink()
        done.touch()
        print(f"wrote {BUILD_SPEAKERS} x {takes} demo takes in {time.perf_counter() - t0:.0f} s")
    return full


def _take_number(path: Path) -> int:
    return int(path.name.split(".")[0].split("_")[3])


def subset(full: Path, work: Path, hours: float, *, layout: str = "beat") -> tuple[Path, int]:
    """Links to the takes ``write_demo_corpus(takes=k)`` writes for ``hours``: (folder, takes).

    In BEAT2's layout the three folders are linked take by take and the csv keeps their rows.
    """
    k = takes_per_speaker(hours)
    folder = work / (f"h{hours:g}" if layout == "beat" else f"{layout}-h{hours:g}")
    numbers = {number for number, _ in demo_takes(k)}
    count = 0
    for sub in sorted(p for p in full.iterdir() if p.is_dir()):
        (folder / sub.name).mkdir(parents=True, exist_ok=True)
        for path in sorted(sub.iterdir()):
            if _take_number(path) not in numbers:
                continue
            link = folder / sub.name / path.name
            if not link.exists():
                link.symlink_to(path)
            count += path.suffix in (".bvh", ".npz")
    if layout == "beat2":
        from qpg_cli.corpus_beat2 import SPLIT_FILE

        head, *rows = (full / SPLIT_FILE).read_text().splitlines()
        kept = [row for row in rows if int(row.split(",")[0].split("_")[3]) in numbers]
        (folder / SPLIT_FILE).write_text("\n".join([head, *kept]) + "\n")
    return folder, count


def synthetic_model(work: Path) -> Path:
    """The tests' synthetic SMPL-X model file (the real one is licensed), in ``work``."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from smplx_helpers import write_model

    path = work / "SMPLX_NEUTRAL_2020.npz"
    if not path.is_file():
        write_model(path)
    return path


def run_build(
    corpus: Path,
    out: Path,
    preset: str,
    src: str | None,
    epochs: int | None,
    smplx_model: Path | None = None,
) -> dict:
    env = dict(os.environ)
    if src:
        env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    for leftover in (out, out.with_name(out.name + ".lock")):
        leftover.unlink(missing_ok=True)
    model = "" if smplx_model is None else str(smplx_model)
    row = json_child(
        [sys.executable, "-c", CHILD, str(corpus), str(out), preset, str(epochs or ""), model],
        what=f"build of {corpus}",
        env=env,
    )
    out.unlink()
    return row


def fit_line(xs: list[float], ys: list[float]) -> tuple[float, float]:
    """Least-squares (intercept, slope); a single point gives slope 0."""
    if len(xs) < 2:
        return ys[0], 0.0
    slope, intercept = np.polyfit(xs, ys, 1)
    return float(intercept), float(slope)


def bench_whole_builds(
    hours: list[float],
    presets: list[str],
    *,
    work: Path,
    src: str | None,
    repeat: int,
    epochs: int | None,
    layout: str = "beat",
    smplx_model: Path | None = None,
    target_hours: float | None = None,
) -> None:
    full = build_corpus(work, hours, layout=layout)
    if layout == "beat2" and smplx_model is None:
        smplx_model = synthetic_model(work)
    if target_hours is None:
        target_hours = 60.0 if layout == "beat2" else 76.0
    gb = 1e9
    label = f" (source {src})" if src else ""
    if layout != "beat":
        label += f", {layout} layout (model {smplx_model})"
    if epochs is not None:  # memory does not depend on the epochs: a quicker look at big sizes
        label += (
            f", --epochs {epochs} (the PAE {max(1, epochs // 2)}): wall times are not a build's"
        )
    print(f"whole builds, {BUILD_SPEAKERS} speakers of 60-s demo takes{label}:")
    stage_rows: dict[str, list[dict]] = {}
    loads: list[float] = []
    head = " ".join(f"{step:>14}" for step in STEPS)
    print(
        f"{'preset':>6} {'hours':>5} {'takes':>5} {head} {'total':>7} {'peak GB':>7} "
        f"{'workers':>7} {'db MB':>6} {'load':>9}"
    )
    print(f"{'':>6} {'':>5} {'':>5} " + " ".join(f"{'s':>6} {'GB':>7}" for _ in STEPS))
    for preset in presets:
        sizes, peaks, walls = [], [], []
        for h in sorted(hours):
            corpus, n_takes = subset(full, work, h, layout=layout)
            load_before = os.getloadavg()[0]
            rows = [
                run_build(corpus, work / f"{preset}-{h:g}.h5", preset, src, epochs, smplx_model)
                for _ in range(repeat)
            ]
            load_after = os.getloadavg()[0]
            loads += [load_before, load_after]
            best = min(rows, key=lambda r: r["seconds"])
            # fitted on the hours the takes hold (a small size rounds up to 3 takes a speaker)
            held = n_takes * TAKE_SECONDS / 3600
            stage_rows.setdefault(preset, []).append({"hours": held, **best})
            peak = max(r["peak"] for r in rows)
            cells = " ".join(
                f"{best['steps'][step]['seconds']:6.0f} {best['steps'][step]['peak'] / gb:7.2f}"
                if step in best["steps"]
                else f"{'-':>6} {'-':>7}"
                for step in STEPS
            )
            print(
                f"{preset:>6} {h:5.2f} {n_takes:5d} {cells} {best['seconds']:7.0f} "
                f"{peak / gb:7.2f} {max(r['workers'] for r in rows) / gb:7.2f} "
                f"{best['db_bytes'] / 1e6:6.1f} {load_before:4.1f}-{load_after:<4.1f}",
                flush=True,
            )
            sizes.append(h)
            peaks.append(peak / gb)
            walls.append(best["seconds"])
        base, per_hour = fit_line(sizes, peaks)
        wall0, wall_per_hour = fit_line(sizes, walls)
        print(
            f"{preset:>6} peak memory: {base:.2f} GB + {per_hour:.3f} GB per hour of corpus "
            f"(least squares) -> 76 h: {base + 76 * per_hour:.1f} GB; wall: "
            f"{wall_per_hour:.0f} s per hour -> a 4-h speaker "
            f"{(wall0 + 4 * wall_per_hour) / 60:.0f} min, 76 h "
            f"{(wall0 + 76 * wall_per_hour) / 3600:.1f} h (linear: an over-estimate past the "
            "training budget, where the epochs fall)"
        )
        if len(sizes) >= 3:  # the stroke tokenizer's sample and other caps fill up early
            last = (peaks[-1] - peaks[-2]) / (sizes[-1] - sizes[-2])
            print(
                f"{preset:>6} between the two largest sizes: {last:.3f} GB per hour -> 76 h: "
                f"{peaks[-1] + (76 - sizes[-1]) * last:.1f} GB"
            )
        print_extrapolation(
            preset, stage_rows[preset], target_hours=target_hours, loads=loads, gb=gb
        )


def print_extrapolation(
    preset: str, rows: list[dict], *, target_hours: float, loads: list[float], gb: float
) -> None:
    """Each stage's wall time and peak memory fitted over the sizes (linear, least squares;
    one size: proportional) and extrapolated to ``target_hours``."""
    sizes = [row["hours"] for row in rows]
    if len(set(sizes)) < len(sizes):  # equal sizes fit no line: scale the largest instead
        rows = [max(rows, key=lambda row: row["hours"])]
        sizes = [rows[0]["hours"]]
    print(
        f"{preset:>6} extrapolated stage by stage to {target_hours:g} h from "
        f"{', '.join(f'{h:g}' for h in sizes)} h (load average {min(loads):.1f}-{max(loads):.1f}"
        "; linear in the corpus: an over-estimate past a training budget, where epochs fall"
        + ("; one size: times proportional, memory flat" if len(sizes) == 1 else "")
        + "):"
    )
    total, total_peak = 0.0, 0.0
    for step in STEPS:
        seconds = [row["steps"][step]["seconds"] for row in rows if step in row["steps"]]
        if len(seconds) != len(rows):
            continue
        if len(rows) == 1:
            at = seconds[0] * target_hours / sizes[0]
        else:
            base, per_hour = fit_line(sizes, seconds)
            at = base + per_hour * target_hours
        peaks = [row["steps"][step]["peak"] / gb for row in rows]
        peak = _grown(sizes, peaks, target_hours)
        total += at
        total_peak = max(total_peak, peak)
        print(
            f"{'':>6} {step:>8}: {at / 60:7.1f} min   peak {peak:5.2f} GB (measured "
            f"{', '.join(f'{p:.2f}' for p in peaks)})"
        )
    peaks = [row["peak"] / gb for row in rows]
    print(
        f"{'':>6} {'total':>8}: {total / 60:7.1f} min   peak {total_peak:5.2f} GB (the highest "
        f"stage's; measured {', '.join(f'{p:.2f}' for p in peaks)})"
    )


def _grown(sizes: list[float], peaks: list[float], hours: float) -> float:
    """A peak memory at ``hours``: the least-squares line, never below the largest size's (a
    peak that falls with the corpus is noise)."""
    base, per_hour = fit_line(sizes, peaks)
    return max(base + per_hour * hours, peaks[int(np.argmax(sizes))])


# ----------------------------------------------------------------------------------------------
# 4. One database of all speakers, or one per speaker on its models


def bench_per_speaker(db_path: Path, corpus: Path, *, work: Path, repeat: int) -> None:
    """Both ways of searching one speaker: the database of all speakers with ``--speaker``, and
    a database of that speaker built with ``--models-from``: sizes, build time, search time of
    a held-out take (first search, and best of ``repeat`` warm ones), and whether the codes are
    the same."""
    from qpg_cli.build import build_database
    from qpg_cli.database import open_database
    from qpg_cli.match import load_search_tables, speech_query
    from qpg_cli.options import MatchOptions
    from qpg_cli.search import search_codes
    from qpg_cli.text import SentenceEmbedder
    from qpg_cli.transcript import read_transcript

    with open_database(db_path) as db:
        speakers = list(db.speakers)
        held_out = {}
        for take in db.takes:
            if take.split == "test":
                held_out.setdefault(take.speaker, take.stem)
    print(f"one database of all speakers ({db_path}, {db_path.stat().st_size / 1e6:.1f} MB) or one")
    print("per speaker on its models (build-db --models-from); search of a held-out test take:")
    print(
        f"{'speaker':>7} {'way':>12} {'db MB':>6} {'build s':>7} {'codes':>6} {'tables s':>8} "
        f"{'first s':>7} {'warm s':>7} {'same codes':>10}"
    )
    embedder = SentenceEmbedder()
    for speaker in speakers:
        stem = held_out.get(speaker)
        small = work / f"speaker-{speaker}.h5"
        t0 = time.perf_counter()
        build_database(
            corpus,
            out=small,
            speakers=[speaker],
            models_from=db_path,
            progress=False,
            warn=lambda m: None,
        )
        built = time.perf_counter() - t0
        wav_path = next(corpus.glob(f"*/{stem}.wav"))
        wav = load_audio(wav_path, sr=SAMPLE_RATE)
        words = read_transcript(wav_path.with_suffix(".TextGrid"))
        codes = {}
        for way, path, build_s in (
            ("all, --speaker", db_path, None),
            ("own database", small, built),
        ):
            with open_database(path) as db:
                query = speech_query(db, wav, words, embedder=embedder)
                t0 = time.perf_counter()
                tables = load_search_tables(db, speaker)
                prepare = time.perf_counter() - t0
                t0 = time.perf_counter()
                result = search_codes(tables, query, options=MatchOptions(seed=0))
                first = time.perf_counter() - t0
                warm = math.inf
                for _ in range(repeat):
                    t0 = time.perf_counter()
                    search_codes(tables, query, options=MatchOptions(seed=0))
                    warm = min(warm, time.perf_counter() - t0)
                codes[way] = np.asarray(result.codes)
                n_codes = len(db.codes)
            same = "" if way.startswith("all") else str(np.array_equal(*codes.values()))
            print(
                f"{speaker:7d} {way:>12} {path.stat().st_size / 1e6:6.1f} "
                f"{'-' if build_s is None else f'{build_s:.0f}':>7} {n_codes:6d} {prepare:8.3f} "
                f"{first:7.3f} {warm:7.3f} {same:>10}",
                flush=True,
            )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller corpus, fewer steps")
    parser.add_argument("--takes", type=int, help="takes per speaker [3; 2 if --quick]")
    parser.add_argument("--seconds", type=float, help="seconds per take [60; 30 if --quick]")
    parser.add_argument("--presets", help="presets to train [tiny,cpu,paper; tiny,cpu if --quick]")
    parser.add_argument(
        "--epoch-hours", type=float, default=1.0, help="corpus size of an epoch in part 2 [1]"
    )
    parser.add_argument(
        "--hours", help="whole builds at these corpus sizes, e.g. 0.25,0.5,1,2 (part 3 only)"
    )
    parser.add_argument("--work", type=Path, help="keep the whole-build corpora here")
    parser.add_argument("--src", help="a source tree to put first on the builds' path")
    parser.add_argument("--repeat", type=int, default=1, help="builds per whole-build row [1]")
    parser.add_argument("--epochs", type=int, help="whole builds: override the preset's epochs")
    parser.add_argument(
        "--layout",
        choices=("beat", "beat2"),
        default="beat",
        help="whole builds: the demo corpus as BEAT (BVH) or BEAT2 (SMPL-X npz) [beat]",
    )
    parser.add_argument(
        "--smplx-model", type=Path, help="--layout beat2: the model file [a synthetic one]"
    )
    parser.add_argument(
        "--target-hours", type=float, help="whole builds: extrapolate to [76; beat2: 60]"
    )
    parser.add_argument(
        "--per-speaker",
        nargs=2,
        type=Path,
        metavar=("DB", "CORPUS"),
        help="part 4 only: DB's speakers searched in DB and in their own --models-from databases",
    )
    args = parser.parse_args()
    if args.per_speaker:
        print(f"{os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}")
        with tempfile.TemporaryDirectory(prefix="qpg-bench-speakers-") as work:
            db_path, corpus = args.per_speaker
            bench_per_speaker(db_path, corpus, work=Path(work), repeat=max(args.repeat, 3))
        print(f"load average at the end {os.getloadavg()[0]:.2f}")
        return 0
    default = "cpu" if args.hours else ("tiny,cpu" if args.quick else "tiny,cpu,paper")
    presets = [p.strip() for p in (args.presets or default).split(",") if p.strip()]
    unknown = [p for p in presets if p not in PRESETS]
    if unknown:
        parser.error(f"unknown preset(s) {', '.join(unknown)}; choose from {', '.join(PRESETS)}")
    if args.hours:
        print(
            f"{os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.2f}; "
            f"torch {torch.__version__}"
        )
        hours = [float(h) for h in args.hours.split(",")]
        options = {
            "src": args.src,
            "repeat": args.repeat,
            "epochs": args.epochs,
            "layout": args.layout,
            "smplx_model": args.smplx_model,
            "target_hours": args.target_hours,
        }
        if args.work is not None:
            args.work.mkdir(parents=True, exist_ok=True)
            bench_whole_builds(hours, presets, work=args.work, **options)
        else:
            with tempfile.TemporaryDirectory(prefix="qpg-bench-build-") as work:
                bench_whole_builds(hours, presets, work=Path(work), **options)
        print(f"load average at the end {os.getloadavg()[0]:.2f}")
        return 0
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
    bench_training(feats, presets, hours=args.epoch_hours, quick=args.quick)
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
