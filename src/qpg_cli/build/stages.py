"""The five stages of a build, one function each, and the loop that runs them (docs/method.md §8).

1. :func:`features_stage` — every take's BVH to 60 fps rotation features (parallel over takes),
   cropped to the shorter of motion and audio; normalisation statistics from the training takes.
2. :func:`vqvae_stage` — the gesture VQ-VAE (validation-selected), every take encoded to codes;
   code signatures, the code-distance matrix and code usage.
3. :func:`phase_stage` — the periodic autoencoder; per-frame phase and amplitude of every
   training frame.
4. :func:`audio_stage` — the audio tokenizer learnt from the training audio (by default taught
   by the training takes' hand strokes, :mod:`~qpg_cli.tokens.stroke`); per-code token
   windows.
5. :func:`text_stage` — per-code word contexts from the transcripts, embedded once per distinct
   string.

Each stage reads what the earlier ones left in the scratch files and writes its own results
there (:mod:`.scratch`), through a :class:`StageContext`; it returns its one-line summary.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..audio import load_audio
from ..bvh import read_bvh
from ..constants import FEATURE_FPS, FRAMES_PER_CODE, SAMPLE_RATE, SPLITS
from ..corpus import Take, length_mismatch
from ..errors import CorpusError
from ..features import hand_speed, mirror_features, motion_features, normalization_stats
from ..models import pae, vqvae
from ..models.weights import save_module
from ..rotations import rotation_angle, rotation_project
from ..search import to_text_grid
from ..text import MODEL_NAME, SentenceEmbedder, code_contexts, embed_unique
from ..tokens.frames import frame_features
from ..tokens.kmeans import KMeansAudioTokenizer
from ..tokens.stroke import StrokeAudioTokenizer, stroke_targets
from ..tokens.windows import audio_windows
from ..transcript import read_transcript, words_within
from .presets import Preset
from .scratch import STAGES, Layers, Scratch, forget_lock

log = logging.getLogger("qpg")

#: Frames per VQ-VAE training and validation window (4 s).
_VQ_WINDOW = 240
#: The shortest take the build accepts, in frames after cropping (5 codes, about 0.7 s).
_MIN_FRAMES = 5 * FRAMES_PER_CODE


@dataclass
class BuildReport:
    """What a build did, for the final summary."""

    path: Path
    takes: dict[str, int] = field(default_factory=dict)
    hours: dict[str, float] = field(default_factory=dict)
    stage_seconds: dict[str, float] = field(default_factory=dict)
    summaries: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class StageContext:
    """What every stage works with: the build's settings, its takes and its scratch files.

    Takes are referred to by their index in :attr:`takes` (the scratch files' ``work/*/<index>``
    datasets are named by it).
    """

    scratch: Scratch
    #: (split, take) of every take of the build, training takes first (:data:`SPLITS` order).
    takes: list[tuple[str, Take]]
    preset: Preset
    #: The build's settings as recorded in the database (``compat_euler`` among them).
    config: dict
    report: BuildReport
    device: str
    seed: int
    #: Feature worker processes (None: up to 2).
    workers: int | None
    progress: bool
    warn: Callable[[str], None]

    @property
    def h5(self) -> Layers:
        """The scratch files, read as one tree."""
        return self.scratch.h5

    @property
    def train_ids(self) -> list[int]:
        """Indices of the training takes."""
        return [index for index, (split, _) in enumerate(self.takes) if split == "train"]

    @property
    def val_ids(self) -> list[int]:
        """Indices of the validation takes."""
        return [index for index, (split, _) in enumerate(self.takes) if split == "val"]

    def features(self, index: int) -> np.ndarray:
        """The motion features of take ``index`` (features stage)."""
        return self.h5[f"work/features/{index}"][()]

    def normalized(self, index: int) -> np.ndarray:
        """The motion features of take ``index``, normalised with the training statistics."""
        mean, std = self.h5["gesture/norm_mean"][()], self.h5["gesture/norm_std"][()]
        return ((self.features(index) - mean) / std).astype(np.float32)

    def n_codes(self, index: int) -> int:
        """The number of codes of take ``index`` (VQ-VAE stage)."""
        return len(self.h5[f"work/codes/{index}"])


def run_stages(ctx: StageContext) -> None:
    """Run every stage that has not finished yet, each in its own scratch file, timed."""
    for stage in STAGES:
        if ctx.scratch.done(stage):
            log.info("%-8s reused from the unfinished build", stage)
            continue
        ctx.scratch.begin(stage)
        started = time.perf_counter()
        summary = _STAGE_FUNCTIONS[stage](ctx)
        seconds = time.perf_counter() - started
        ctx.report.stage_seconds[stage] = seconds
        ctx.report.summaries[stage] = summary
        log.info("%-8s %6.1f s  %s", stage, seconds, summary)
        ctx.scratch.finish()


# Reading one take -------------------------------------------------------------------------------


def _take_features(job: tuple[Take, bool]) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Features and hand speed of one take cropped to its audio (and span). Runs in a worker.

    ``job`` is the take and whether to read its rotations the reference's way (``compat_euler``).
    The hand speed, shape (n - 1,), is the faster wrist's speed between consecutive feature
    frames (file units per second): the stroke tokenizer's teacher. The third value is the
    warning for audio and motion of different lengths (:func:`~qpg_cli.corpus.length_mismatch`).
    """
    take, compat_euler = job
    torch.set_num_threads(1)
    motion = read_bvh(take.bvh)
    features = motion_features(motion, fps=FEATURE_FPS, compat_euler=compat_euler, path=take.bvh)
    speed = hand_speed(motion, fps=FEATURE_FPS, path=take.bvh)
    wav = load_audio(take.wav, sr=SAMPLE_RATE)
    audio_seconds = len(wav) / SAMPLE_RATE
    end = min(len(features), int(audio_seconds * FEATURE_FPS))
    start = 0
    if take.span is not None:
        start = int(round(take.span[0] * FEATURE_FPS))
        if math.isfinite(take.span[1]):  # (start, inf) means "to the end of the take"
            end = min(end, int(round(take.span[1] * FEATURE_FPS)))
    # speed sample i lies between frames i and i + 1: the frames start..end-1 have end-1-start
    mismatch = length_mismatch(take, audio_seconds=audio_seconds, motion_seconds=motion.duration)
    return features[start:end], speed[start : end - 1].astype(np.float32), mismatch


def _take_audio(take: Take, n_frames: int) -> np.ndarray:
    """The take's audio aligned with its cropped motion (same start, same length)."""
    wav = load_audio(take.wav, sr=SAMPLE_RATE)
    start = 0 if take.span is None else int(round(take.span[0] * SAMPLE_RATE))
    n_samples = int(round(n_frames * SAMPLE_RATE / FEATURE_FPS))
    segment = wav[start : start + n_samples]
    if len(segment) < n_samples:
        segment = np.pad(segment, (0, n_samples - len(segment)))
    return segment


def _take_words(take: Take, n_frames: int, *, warn: Callable[[str], None]) -> list | None:
    """Timed words of the take in the cropped time frame, or None without a transcript."""
    if take.transcript is None:
        return None
    transcript = read_transcript(take.transcript, warn=warn)
    if not transcript.timed:
        return None
    offset = 0.0 if take.span is None else take.span[0]
    return words_within(transcript.words, start=offset, duration=n_frames / FEATURE_FPS)


# Writing and progress ---------------------------------------------------------------------------


def _replace_dataset(group: h5py.Group, name: str, data: np.ndarray, **kwargs) -> None:
    """(Re)write one dataset: a resumed stage overwrites what an interrupted run left."""
    if name in group:
        del group[name]
    group.create_dataset(name, data=data, **kwargs)


def _store_model(h5: Layers, name: str, model: torch.nn.Module, history: list) -> h5py.Group:
    """Save a trained model's weights (plain arrays) and training log under ``/models/<name>``."""
    models = h5.require_group("models")
    if name in models:
        del models[name]
    group = models.create_group(name)
    save_module(group, model, config=model.config)
    # without the epochs' wall-clock seconds (they are logged), so that the same corpus and seed
    # give a byte-identical database file
    timeless = [{k: v for k, v in entry.items() if k != "seconds"} for entry in history]
    group.attrs["history"] = json.dumps(timeless)
    return group


def _train_and_store(
    ctx: StageContext,
    train: Callable[..., tuple[torch.nn.Module, list]],
    train_data: object,
    val_data: object,
    *,
    name: str,
    label: str,
    epochs: int,
    options: dict,
) -> tuple[torch.nn.Module, list, h5py.Group]:
    """Train one model (``vqvae.train_vqvae``, ``pae.train_pae``) with the build's seed, device,
    progress bar and log, and store it under ``/models/<name>``: (model on the CPU in eval mode,
    training history, its group)."""
    bar = _TrainingBar(label, epochs, ctx.progress)
    model, history = train(
        train_data,
        val_data,
        **options,
        seed=ctx.seed,
        device=ctx.device,
        progress=bar,
        log=log.debug,
    )
    bar.close()
    model = model.to("cpu").eval()
    return model, history, _store_model(ctx.h5, name, model, history)


def _progress(total: int, desc: str, enabled: bool) -> tqdm:
    return tqdm(
        total=total, desc=desc, unit="it", disable=not enabled, leave=False, dynamic_ncols=True
    )


class _TrainingBar:
    """One tqdm bar over all steps of all epochs, fed by ``progress(epoch, step, n)``."""

    def __init__(self, desc: str, epochs: int, enabled: bool) -> None:
        self.epochs = epochs
        self.bar = tqdm(desc=desc, unit="step", disable=not enabled, leave=False)

    def __call__(self, epoch: int, step: int, n_steps: int) -> None:
        if self.bar.total is None:
            self.bar.total = self.epochs * n_steps
        self.bar.update()
        self.bar.set_postfix_str(f"epoch {epoch}", refresh=False)

    def close(self) -> None:
        self.bar.close()


# 1. features ------------------------------------------------------------------------------------


def features_stage(ctx: StageContext) -> str:
    """Every take's motion features and hand speed, then the training normalisation statistics.

    Takes whose features an interrupted run kept (``features.unfinished.h5``) are not read again.
    """
    h5 = ctx.h5
    features_group = h5.require_group("work/features")
    speeds_group = h5.require_group("work/hand_speed")
    todo = [
        index
        for index in range(len(ctx.takes))
        if str(index) not in features_group or str(index) not in speeds_group
    ]
    n_workers = ctx.workers or min(2, os.cpu_count() or 1)
    bar = _progress(len(todo), "features", ctx.progress)
    jobs = [(ctx.takes[index][1], bool(ctx.config["compat_euler"])) for index in todo]
    if n_workers > 1 and len(todo) > 1:
        lock = ctx.scratch.lock
        with ProcessPoolExecutor(
            max_workers=n_workers, initializer=forget_lock, initargs=(lock.fd, lock.ident)
        ) as pool:
            results: Iterator = pool.map(_take_features, jobs)
            for index, result in zip(todo, results, strict=True):
                _keep_take_features(ctx, index, *result)
                bar.update()
    else:
        for index, job in zip(todo, jobs, strict=True):
            _keep_take_features(ctx, index, *_take_features(job))
            bar.update()
    bar.close()
    short = [
        ctx.takes[index][1].stem
        for index in range(len(ctx.takes))
        if len(features_group[str(index)]) < _MIN_FRAMES
    ]
    if short:
        raise CorpusError(
            f"takes shorter than 0.7 s after cropping to their audio: {', '.join(short)}",
            hint="remove them or check that BVH and wav belong together",
        )
    mean, std = normalization_stats(
        (features_group[str(index)][()] for index in ctx.train_ids), min_std=0.01
    )
    gesture_group = h5.require_group("gesture")
    for name, values in (("norm_mean", mean), ("norm_std", std)):
        _replace_dataset(gesture_group, name, values.astype(np.float32))
    frames = {split: 0 for split in SPLITS}
    for index, (split, _) in enumerate(ctx.takes):
        frames[split] += len(features_group[str(index)])
    ctx.report.hours = {split: frames[split] / FEATURE_FPS / 3600 for split in SPLITS}
    return ", ".join(f"{split} {ctx.report.hours[split] * 60:.1f} min" for split in SPLITS)


def _keep_take_features(
    ctx: StageContext, index: int, features: np.ndarray, speed: np.ndarray, mismatch: str | None
) -> None:
    """Write one take's features and hand speed to the scratch file; warn of a length mismatch."""
    if mismatch:
        ctx.warn(f"{mismatch}; the database uses {len(features) / FEATURE_FPS:.3f} s of it")
    _replace_dataset(ctx.h5.require_group("work/features"), str(index), features)
    _replace_dataset(ctx.h5.require_group("work/hand_speed"), str(index), speed)


# 2. VQ-VAE --------------------------------------------------------------------------------------


def vqvae_stage(ctx: StageContext) -> str:
    """Train the gesture VQ-VAE, encode every take, and the per-code tables of the search."""
    h5, preset = ctx.h5, ctx.preset
    train_sequences = [ctx.normalized(index) for index in ctx.train_ids]
    if preset.mirror:
        mean, std = h5["gesture/norm_mean"][()], h5["gesture/norm_std"][()]
        compat_euler = bool(ctx.config["compat_euler"])
        for index in ctx.train_ids:
            mirrored = mirror_features(ctx.features(index), compat_euler=compat_euler)
            train_sequences.append(((mirrored - mean) / std).astype(np.float32))
    val_sequences = [ctx.normalized(index) for index in ctx.val_ids]
    train_windows = vqvae.make_windows(
        train_sequences, length=_VQ_WINDOW, stride=preset.vq_stride, lazy=True
    )
    val_windows = (
        vqvae.make_windows(val_sequences, length=_VQ_WINDOW, stride=_VQ_WINDOW)
        if val_sequences
        else None
    )
    if len(train_windows) == 0:
        raise CorpusError("no training take is 4 s long or more; the VQ-VAE needs 240 frames")
    del train_sequences
    model, _, vqvae_group = _train_and_store(
        ctx,
        vqvae.train_vqvae,
        train_windows,
        val_windows,
        name="vqvae",
        label="vq-vae",
        epochs=preset.vq_epochs,
        options=preset.vqvae_kwargs(),
    )
    # Encode every take (all splits) in one pass each; searchable tables from training takes.
    all_codes = []
    for index, (split, _) in enumerate(ctx.takes):
        codes = vqvae.encode_sequence(model, ctx.normalized(index))
        if split == "train":  # whole codes only: code p covers frames 8p..8p+7
            codes = codes[: len(h5[f"work/features/{index}"]) // FRAMES_PER_CODE]
        all_codes.append(codes)
    codes_group = h5.require_group("work/codes")
    for index, codes in enumerate(all_codes):
        _replace_dataset(codes_group, str(index), codes.astype(np.int16))
    train_codes = np.concatenate([all_codes[index] for index in ctx.train_ids])
    codebook_size = preset.codebook_size
    usage = np.bincount(train_codes, minlength=codebook_size)
    signatures = vqvae.code_signatures(model, codebook_size=codebook_size)
    code_distance = np.linalg.norm(signatures[:, None, :] - signatures[None, :, :], axis=-1).astype(
        np.float32
    )
    gesture_group = h5.require_group("gesture")
    for name, values in (
        ("signatures", signatures.astype(np.float32)),
        ("code_distance", code_distance),
    ):
        _replace_dataset(gesture_group, name, values)
    _replace_dataset(gesture_group, "usage", usage.astype(np.int64))
    quality = _reconstruction_quality(
        model,
        [ctx.features(index) for index in (ctx.val_ids or ctx.train_ids)],
        h5["gesture/norm_mean"][()],
        h5["gesture/norm_std"][()],
    )
    vqvae_group.attrs.update(quality)
    vqvae_group.attrs["error_split"] = "val" if ctx.val_ids else "train"
    used = int((usage > 0).sum())
    return (
        f"{len(train_windows)} windows, {used}/{codebook_size} codes used, reconstruction error "
        f"{quality['val_error_deg']:.2f}° (mean pose {quality['baseline_error_deg']:.2f}°)"
    )


def _reconstruction_quality(
    model: vqvae.GestureVQVAE, takes: list[np.ndarray], mean: np.ndarray, std: np.ndarray
) -> dict[str, float]:
    """Reconstruction error of whole takes through the VQ-VAE, against the mean-pose baseline.

    Errors are the mean geodesic angle per joint and frame (degrees, after projecting decoded
    matrices to rotations), and the mean 9-D matrix error in normalised units.
    """
    angle_errors, baseline_errors, norm_errors = [], [], []
    mean_pose = rotation_project(mean.reshape(15, 3, 3).astype(np.float64))
    for features in takes:
        normalized = (features - mean) / std
        codes = vqvae.encode_sequence(model, normalized.astype(np.float32))
        decoded = vqvae.decode_codes(model, codes)[: len(features)]
        norm_errors.append(
            np.linalg.norm((decoded - normalized).reshape(len(features), 15, 9), axis=-1).mean()
        )
        rotations = decoded * std + mean
        reconstructed = rotation_project(rotations.reshape(-1, 15, 3, 3).astype(np.float64))
        true = features.reshape(-1, 15, 3, 3)
        angle_errors.append(rotation_angle(reconstructed, true).mean())
        baseline_errors.append(rotation_angle(np.broadcast_to(mean_pose, true.shape), true).mean())
    return {
        "val_error_deg": float(np.mean(angle_errors)),
        "baseline_error_deg": float(np.mean(baseline_errors)),
        "val_error_norm": float(np.mean(norm_errors)),
    }


# 3. phase ---------------------------------------------------------------------------------------


def phase_stage(ctx: StageContext) -> str:
    """Train the periodic autoencoder; the phase and amplitude of every training frame."""
    h5, preset = ctx.h5, ctx.preset
    train_sequences = [ctx.normalized(index) for index in ctx.train_ids]
    val_sequences = [ctx.normalized(index) for index in ctx.val_ids]
    model, history, pae_group = _train_and_store(
        ctx,
        pae.train_pae,
        train_sequences,
        val_sequences or None,
        name="pae",
        label="phase",
        epochs=preset.pae_epochs,
        options=preset.pae_kwargs(),
    )
    rows = []
    bar = _progress(len(ctx.train_ids), "phase", ctx.progress)
    for index in ctx.train_ids:
        n_frames = ctx.n_codes(index) * FRAMES_PER_CODE
        phase = pae.compute_phase(model, ctx.normalized(index)[:n_frames])
        rows.append(np.concatenate([phase["phase"], phase["amplitude"]], axis=1).astype(np.float32))
        bar.update()
    bar.close()
    phase_group = h5.require_group("phase")
    _replace_dataset(phase_group, "features", np.concatenate(rows))
    losses = [
        epoch["val_loss"] if epoch.get("val_loss") is not None else epoch["loss"]
        for epoch in history
    ]
    final_loss = float(min(losses)) if losses else float("nan")
    pae_group.attrs["final_loss"] = final_loss
    pae_group.attrs["window"] = preset.pae_window
    return f"window {preset.pae_window}, loss {final_loss:.4f}"


# 4. audio ---------------------------------------------------------------------------------------


def audio_stage(ctx: StageContext) -> str:
    """Learn the audio tokenizer from the training audio; every training code's token window."""
    h5, preset = ctx.h5, ctx.preset
    # each take's frame features once, kept in the scratch file: the tokenizer is fitted on
    # them and then tokenizes them (computing them is most of this stage's time)
    if "work/audio_features" in h5:
        del h5["work/audio_features"]
    cache = h5.create_group("work/audio_features")
    tokenizer = _fit_tokenizer(ctx, cache)
    audio_group = h5.require_group("audio")
    for name in ("tokenizer", "windows"):
        if name in audio_group:
            del audio_group[name]
    tokenizer_group = audio_group.create_group("tokenizer")
    tokenizer_group.attrs["name"] = tokenizer.name
    for name, values in tokenizer.to_arrays().items():
        tokenizer_group.create_dataset(name, data=values)
    windows, counts = [], np.zeros((2, tokenizer.entries), dtype=np.int64)
    bar = _progress(len(ctx.train_ids), "audio", ctx.progress)
    for index in ctx.train_ids:
        tokens = tokenizer.tokenize_features(cache[str(index)][()])
        for token_group in range(2):
            counts[token_group] += np.bincount(tokens[:, token_group], minlength=tokenizer.entries)
        windows.append(audio_windows(tokens, n_codes=ctx.n_codes(index), entries=tokenizer.entries))
        bar.update()
    bar.close()
    audio_group.create_dataset(
        "windows",
        data=np.concatenate(windows).astype(np.int32),
        compression="gzip",
        shuffle=True,
    )
    del h5["work/audio_features"]
    if preset.audio_tokens == "stroke":
        speech = counts[0, 1] / max(counts[0].sum(), 1)
        # group 1 counts pauses as level 0: take them out to describe the speech frames
        levels = counts[1].copy()
        levels[0] -= counts[0, 0]
        shares = "/".join(f"{100 * count / max(levels.sum(), 1):.0f}" for count in levels)
        return f"stroke tokens: speech {100 * speech:.0f} % of frames, levels {shares} %"
    used = (counts > 0).sum(axis=1)
    return f"tokens used per group {used[0]}/{preset.audio_entries}, {used[1]}"


def _fit_tokenizer(
    ctx: StageContext, cache: h5py.Group
) -> KMeansAudioTokenizer | StrokeAudioTokenizer:
    """The preset's audio tokenizer, fitted on the training takes (their frame features are
    computed on the way and kept in ``cache``)."""
    preset = ctx.preset
    if preset.audio_tokens != "stroke":
        return KMeansAudioTokenizer.fit_features(
            _training_audio_features(ctx, cache),
            entries=preset.audio_entries,
            seed=ctx.seed,
            max_frames=preset.audio_max_frames,
        )
    untimed: list[str] = []
    bar = _TrainingBar("stroke tokens", preset.stroke_epochs, ctx.progress)
    tokenizer = StrokeAudioTokenizer.fit(
        _stroke_lessons(ctx, cache, untimed),
        epochs=preset.stroke_epochs,
        seed=ctx.seed,
        max_frames=preset.stroke_max_frames,
        progress=bar,
        log=log.debug,
    )
    bar.close()
    if untimed:
        ctx.warn(
            f"{len(untimed)} training takes have no word times ({', '.join(untimed[:3])}"
            f"{', ...' if len(untimed) > 3 else ''}): their speech was taken from the "
            "audio level to teach the stroke tokenizer"
        )
    return tokenizer


def _training_audio_features(ctx: StageContext, cache: h5py.Group) -> Iterator[np.ndarray]:
    """The frame features of each training take's audio, kept in ``cache`` as they come."""
    for index in ctx.train_ids:
        audio = _take_audio(ctx.takes[index][1], ctx.n_codes(index) * FRAMES_PER_CODE)
        features = frame_features(audio)
        cache.create_dataset(str(index), data=features)
        yield features


def _stroke_lessons(
    ctx: StageContext, cache: h5py.Group, untimed: list[str]
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(features, stroke labels) of each training take, for the stroke tokenizer; the stems of
    takes without word times are added to ``untimed``."""
    for index, features in zip(ctx.train_ids, _training_audio_features(ctx, cache), strict=True):
        take = ctx.takes[index][1]
        # silent here: the text stage reads the same transcripts and passes their warnings on
        words = _take_words(take, ctx.n_codes(index) * FRAMES_PER_CODE, warn=lambda _: None)
        if words is None:
            untimed.append(take.stem)
        speed = ctx.h5[f"work/hand_speed/{index}"][()]
        yield features, stroke_targets(features, hand_speed=speed, fps=FEATURE_FPS, words=words)


# 5. text ----------------------------------------------------------------------------------------


def text_stage(ctx: StageContext) -> str:
    """Every training code's word context, embedded once per distinct string."""
    contexts: list[str] = []
    has_text: list[np.ndarray] = []
    missing = 0
    for index in ctx.train_ids:
        take = ctx.takes[index][1]
        n_codes = ctx.n_codes(index)
        words = _take_words(take, n_codes * FRAMES_PER_CODE, warn=ctx.warn)
        if words is None:
            missing += 1
            contexts += [""] * n_codes
            has_text.append(np.zeros(n_codes, dtype=bool))
        else:
            contexts += code_contexts(words, n_codes=n_codes)
            has_text.append(np.ones(n_codes, dtype=bool))
    if missing:
        ctx.warn(f"{missing} training take(s) without a timed transcript: built with empty text")
        ctx.report.warnings.append(f"{missing} takes without text")
    vectors, context_of_code = embed_unique(contexts, SentenceEmbedder())
    text_group = ctx.h5.require_group("text")
    _replace_dataset(text_group, "vectors", to_text_grid(vectors))
    _replace_dataset(text_group, "index", context_of_code.astype(np.int32))
    _replace_dataset(text_group, "has_text", np.concatenate(has_text))
    text_group.attrs["model"] = MODEL_NAME
    share = float(np.mean([context != "" for context in contexts])) if contexts else 0.0
    return f"{len(vectors)} distinct contexts, {share:.0%} of codes have words"


#: The function of each stage (:data:`~.scratch.STAGES` gives their order).
_STAGE_FUNCTIONS: dict[str, Callable[[StageContext], str]] = {
    "features": features_stage,
    "vqvae": vqvae_stage,
    "phase": phase_stage,
    "audio": audio_stage,
    "text": text_stage,
}
