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
there (:mod:`.scratch`), through a :class:`StageContext`; it returns its one-line summary. No
stage holds the corpus in memory: takes are read one at a time, training windows are cut per
batch from the scratch features (:mod:`.windows`), and tables are written take by take into
datasets of their final size, so memory is set by the models, the batches and the stored tables.
With ``--models-from`` (:mod:`.source`) the models come from another database and the stages
only encode, tokenize and embed this build's takes.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sized
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..audio import load_audio
from ..constants import EMBEDDING_DIM, FEATURE_FPS, FRAMES_PER_CODE, SAMPLE_RATE, SPLITS
from ..corpus import Take, length_mismatch
from ..errors import CorpusError
from ..features import hand_speed, motion_features, normalization_stats
from ..layout import BodyLayout, layout_of
from ..models import pae, vqvae
from ..models.weights import load_module, save_module
from ..rotations import rotation_angle, rotation_project
from ..search import to_text_grid
from ..text import MODEL_NAME, SentenceEmbedder, code_contexts, unique_contexts
from ..tokens import AudioTokenizer, tokenizer_from_arrays
from ..tokens.frames import frame_features
from ..tokens.kmeans import KMeansAudioTokenizer
from ..tokens.stroke import StrokeAudioTokenizer, stroke_targets
from ..tokens.windows import audio_windows
from ..transcript import read_transcript, words_within
from .interrupt import StopRequest
from .presets import Preset, budget_epochs
from .scratch import STAGES, Layers, Scratch, forget_lock
from .source import ModelSource
from .takes import read_take_motion
from .windows import FeatureReader, PhaseWindows, VQWindows

log = logging.getLogger("qpg")

#: Frames per VQ-VAE training and validation window (4 s).
_VQ_WINDOW = 240
#: The shortest take the build accepts, in frames after cropping (5 codes, about 0.7 s).
_MIN_FRAMES = 5 * FRAMES_PER_CODE
#: Distinct text contexts embedded per block (the unit the text stage resumes from).
_TEXT_BLOCK = 8192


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
    #: Set by a Ctrl-C; checked between takes, steps and blocks (:mod:`.interrupt`).
    stop: StopRequest = field(default_factory=StopRequest)
    #: The database whose models this build reuses (``--models-from``), or None.
    source: ModelSource | None = None

    @property
    def h5(self) -> Layers:
        """The scratch files, read as one tree."""
        return self.scratch.h5

    @property
    def layout(self) -> BodyLayout:
        """The build's body layout (:mod:`qpg_cli.layout`), as its config records it."""
        return layout_of(self.config)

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

    def feature_reader(self) -> FeatureReader:
        """Reads of every take's features from the finished features stage (close it after)."""
        return FeatureReader(
            [self.h5[f"work/features/{index}"] for index in range(len(self.takes))]
        )

    @property
    def ahead(self) -> bool:
        """Whether training batches are prepared ahead, pinned (on a GPU)."""
        return self.device != "cpu"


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


def _take_features(
    job: tuple[Take, bool, BodyLayout],
) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Features and hand speed of one take cropped to its audio (and span). Runs in a worker.

    ``job`` is the take, whether to read its rotations the reference's way (``compat_euler``)
    and the build's layout (its joints). The hand speed, shape (n - 1,), is the faster wrist's
    speed between consecutive feature frames (file units per second): the stroke tokenizer's
    teacher. The third value is the warning for audio and motion of different lengths
    (:func:`~qpg_cli.corpus.length_mismatch`).
    """
    take, compat_euler, layout = job
    torch.set_num_threads(1)
    motion = read_take_motion(take)
    path = take.motion_file
    features = motion_features(
        motion, fps=FEATURE_FPS, compat_euler=compat_euler, path=path, joints=layout.upper_body
    )
    speed = hand_speed(motion, fps=FEATURE_FPS, path=path, joints=layout.hands)
    wav = load_audio(take.wav, sr=SAMPLE_RATE)
    audio_seconds = len(wav) / SAMPLE_RATE
    end = min(len(features), int(audio_seconds * FEATURE_FPS))
    start = take.first_frame
    if take.span is not None and math.isfinite(take.span[1]):  # (start, inf): to the end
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
    train_data: Sized,
    val_data: object,
    *,
    name: str,
    label: str,
    options: dict,
    budget: int | None,
) -> tuple[torch.nn.Module, list, h5py.Group]:
    """Train one model (``vqvae.train_vqvae``, ``pae.train_pae``) with the build's seed, device,
    progress bar and log, and store it under ``/models/<name>``: (model on the CPU in eval mode,
    training history, its group). ``options["epochs"]`` are cut to the preset's training
    ``budget`` of windows (:func:`~.presets.budget_epochs`). The training saves its checkpoint in
    the scratch folder after every epoch and continues from it when an interrupted build is
    resumed."""
    epochs = _epochs(label, options["epochs"], len(train_data), budget)
    options = {**options, "epochs": epochs}
    checkpoint = ctx.scratch.checkpoint(ctx.scratch.stage or "")
    if (saved := checkpoint.progress()) is not None:
        log.info("%-8s continues its training after epoch %d of %d", label, *saved)
    bar = _TrainingBar(label, epochs, ctx.progress, stop=ctx.stop)
    try:
        model, history = train(
            train_data,
            val_data,
            **options,
            seed=ctx.seed,
            device=ctx.device,
            progress=bar,
            log=log.debug,
            checkpoint=checkpoint,
        )
    finally:
        bar.close()
    model = model.to("cpu").eval()
    return model, history, _store_model(ctx.h5, name, model, history)


def _epochs(label: str, epochs: int, windows: int, budget: int | None) -> int:
    """The preset's epochs within its training budget (:func:`~.presets.budget_epochs`),
    logged when the budget cuts them."""
    trained = budget_epochs(epochs, windows, budget)
    if trained < epochs:
        log.info(
            "%-8s trains %d of the preset's %d epochs: %d windows an epoch, budget %d",
            label,
            trained,
            epochs,
            windows,
            budget,
        )
    return trained


def _progress(total: int, desc: str, enabled: bool) -> tqdm:
    return tqdm(
        total=total, desc=desc, unit="it", disable=not enabled, leave=False, dynamic_ncols=True
    )


class _TrainingBar:
    """One tqdm bar over all steps of all epochs, fed by ``progress(epoch, step, n)``; after each
    step it stops the build if a Ctrl-C asked for it (the epoch's checkpoint stays)."""

    def __init__(self, desc: str, epochs: int, enabled: bool, *, stop: StopRequest) -> None:
        self.label = desc
        self.epochs = epochs
        self.stop = stop
        self.bar = tqdm(desc=desc, unit="step", disable=not enabled, leave=False)

    def __call__(self, epoch: int, step: int, n_steps: int) -> None:
        if self.bar.total is None:
            self.bar.total = self.epochs * n_steps
            self.bar.update((epoch - 1) * n_steps)  # a resumed training starts later
        self.bar.update()
        self.bar.set_postfix_str(f"epoch {epoch}", refresh=False)
        self.stop.check()

    def close(self) -> None:
        self.bar.close()


# 1. features ------------------------------------------------------------------------------------


def features_stage(ctx: StageContext) -> str:
    """Every take's motion features and hand speed, then the training normalisation statistics
    (with ``--models-from``, the source's).

    Takes whose features an interrupted run kept (``features.unfinished.h5``) are not read again.
    Worker processes read at most two takes each ahead of the writes, and ignore Ctrl-C (the
    build stops after the take it is writing).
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
    compat_euler = bool(ctx.config["compat_euler"])
    jobs = [(ctx.takes[index][1], compat_euler, ctx.layout) for index in todo]
    if n_workers > 1 and len(todo) > 1:
        lock = ctx.scratch.lock
        with ProcessPoolExecutor(
            max_workers=n_workers, initializer=_worker_start, initargs=(lock.fd, lock.ident)
        ) as pool:
            pending: deque = deque()
            try:
                for index, job in zip(todo, jobs, strict=True):
                    if len(pending) >= 2 * n_workers:
                        _keep_take_features(ctx, *_next_result(pending))
                        bar.update()
                    pending.append((index, pool.submit(_take_features, job)))
                while pending:
                    _keep_take_features(ctx, *_next_result(pending))
                    bar.update()
            finally:
                for _, future in pending:
                    future.cancel()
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
    gesture_group = h5.require_group("gesture")
    if ctx.source is not None:
        for name in ("gesture/norm_mean", "gesture/norm_std"):
            ctx.source.copy(name, gesture_group)
    else:
        mean, std = normalization_stats(
            (features_group[str(index)][()] for index in ctx.train_ids), min_std=0.01
        )
        for name, values in (("norm_mean", mean), ("norm_std", std)):
            _replace_dataset(gesture_group, name, values.astype(np.float32))
    frames = {split: 0 for split in SPLITS}
    for index, (split, _) in enumerate(ctx.takes):
        frames[split] += len(features_group[str(index)])
    ctx.report.hours = {split: frames[split] / FEATURE_FPS / 3600 for split in SPLITS}
    return ", ".join(f"{split} {ctx.report.hours[split] * 60:.1f} min" for split in SPLITS)


def _worker_start(fd: int, ident: tuple[int, int]) -> None:
    """A feature worker's start: let go of the build's lock; leave Ctrl-C to the build."""
    forget_lock(fd, ident)
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _next_result(pending: deque) -> tuple:
    """(index, features, speed, mismatch) of the oldest submitted take."""
    index, future = pending.popleft()
    return (index, *future.result())


def _keep_take_features(
    ctx: StageContext, index: int, features: np.ndarray, speed: np.ndarray, mismatch: str | None
) -> None:
    """Write one take's features and hand speed to the scratch file; warn of a length mismatch;
    stop here if a Ctrl-C asked for it."""
    if mismatch:
        ctx.warn(f"{mismatch}; the database uses {len(features) / FEATURE_FPS:.3f} s of it")
    # the speed first: a take counts as done when both are there (see features_stage)
    _replace_dataset(ctx.h5.require_group("work/hand_speed"), str(index), speed)
    _replace_dataset(ctx.h5.require_group("work/features"), str(index), features)
    ctx.stop.check()


# 2. VQ-VAE --------------------------------------------------------------------------------------


def vqvae_stage(ctx: StageContext) -> str:
    """Train the gesture VQ-VAE (or take the source's), encode every take, and the per-code
    tables of the search."""
    h5, preset = ctx.h5, ctx.preset
    mean, std = h5["gesture/norm_mean"][()], h5["gesture/norm_std"][()]
    if ctx.source is None:
        reader = ctx.feature_reader()
        try:
            model, vqvae_group, n_windows = _train_vqvae(ctx, reader, mean, std)
        finally:
            reader.close()
        signatures = vqvae.code_signatures(model, codebook_size=preset.codebook_size)
        code_distance = np.linalg.norm(
            signatures[:, None, :] - signatures[None, :, :], axis=-1
        ).astype(np.float32)
        gesture_group = h5.require_group("gesture")
        for name, values in (
            ("signatures", signatures.astype(np.float32)),
            ("code_distance", code_distance),
        ):
            _replace_dataset(gesture_group, name, values)
    else:
        vqvae_group = ctx.source.copy("models/vqvae", h5.require_group("models"))
        model = load_module(vqvae_group, vqvae.GestureVQVAE)
        for name in ("gesture/signatures", "gesture/code_distance"):
            ctx.source.copy(name, h5.require_group("gesture"))
    # Encode every take (all splits), one at a time; searchable tables from training takes.
    codebook_size = preset.codebook_size
    usage = np.zeros(codebook_size, dtype=np.int64)
    codes_group = h5.require_group("work/codes")
    bar = _progress(len(ctx.takes), "encode", ctx.progress)
    for index, (split, _) in enumerate(ctx.takes):
        codes = vqvae.encode_sequence(model, ctx.normalized(index))
        if split == "train":  # whole codes only: code p covers frames 8p..8p+7
            codes = codes[: len(h5[f"work/features/{index}"]) // FRAMES_PER_CODE]
            usage += np.bincount(codes, minlength=codebook_size)[:codebook_size]
        _replace_dataset(codes_group, str(index), codes.astype(np.int16))
        bar.update()
        ctx.stop.check()
    bar.close()
    gesture_group = h5.require_group("gesture")
    _replace_dataset(gesture_group, "usage", usage.astype(np.int64))
    quality = _reconstruction_quality(
        model, (ctx.features(index) for index in (ctx.val_ids or ctx.train_ids)), mean, std
    )
    vqvae_group.attrs.update(quality)
    vqvae_group.attrs["error_split"] = "val" if ctx.val_ids else "train"
    used = int((usage > 0).sum())
    error = (
        f"reconstruction error {quality['val_error_deg']:.2f}° "
        f"(mean pose {quality['baseline_error_deg']:.2f}°)"
    )
    if ctx.source is not None:
        return f"models of {ctx.source.path.name}: {used}/{codebook_size} codes used, {error}"
    return f"{n_windows} windows, {used}/{codebook_size} codes used, {error}"


def _train_vqvae(
    ctx: StageContext, reader: FeatureReader, mean: np.ndarray, std: np.ndarray
) -> tuple[vqvae.GestureVQVAE, h5py.Group, int]:
    """Train and store the VQ-VAE on windows cut per batch: (model, its group, windows)."""
    preset = ctx.preset
    compat_euler = bool(ctx.config["compat_euler"])
    short = [index for index in ctx.train_ids if reader.lengths[index] < _VQ_WINDOW]
    if short and len(short) < len(ctx.train_ids):
        ctx.warn(
            f"{len(short)} of {len(ctx.train_ids)} training takes are shorter than 4 s "
            f"({_VQ_WINDOW} frames) and give no VQ-VAE training window"
        )
    train_windows = VQWindows(
        reader,
        ctx.train_ids,
        mean=mean,
        std=std,
        length=_VQ_WINDOW,
        stride=preset.vq_stride,
        mirror=preset.mirror,
        compat_euler=compat_euler,
        joints=ctx.layout.upper_body,
        ahead=ctx.ahead,
        pin=ctx.ahead,
    )
    val_windows = (
        VQWindows(
            reader,
            ctx.val_ids,
            mean=mean,
            std=std,
            length=_VQ_WINDOW,
            stride=_VQ_WINDOW,
            joints=ctx.layout.upper_body,
        )
        if ctx.val_ids
        else None
    )
    if len(train_windows) == 0:
        raise CorpusError("no training take is 4 s long or more; the VQ-VAE needs 240 frames")
    try:
        model, _, group = _train_and_store(
            ctx,
            vqvae.train_vqvae,
            train_windows,
            val_windows,
            name="vqvae",
            label="vq-vae",
            options=preset.vqvae_kwargs(),
            budget=preset.vq_max_windows,
        )
    finally:
        train_windows.close()
    return model, group, len(train_windows)


def _reconstruction_quality(
    model: vqvae.GestureVQVAE, takes: Iterable[np.ndarray], mean: np.ndarray, std: np.ndarray
) -> dict[str, float]:
    """Reconstruction error of whole takes (read one at a time) through the VQ-VAE, against the
    mean-pose baseline.

    Errors are the mean geodesic angle per joint and frame (degrees, after projecting decoded
    matrices to rotations), and the mean 9-D matrix error in normalised units.
    """
    angle_errors, baseline_errors, norm_errors = [], [], []
    joints = len(mean) // 9  # the layout's upper-body joints: 15 for BEAT, 13 for SMPL-X
    mean_pose = rotation_project(mean.reshape(joints, 3, 3).astype(np.float64))
    for features in takes:
        normalized = (features - mean) / std
        codes = vqvae.encode_sequence(model, normalized.astype(np.float32))
        decoded = vqvae.decode_codes(model, codes)[: len(features)]
        norm_errors.append(
            np.linalg.norm((decoded - normalized).reshape(len(features), joints, 9), axis=-1).mean()
        )
        rotations = decoded * std + mean
        reconstructed = rotation_project(rotations.reshape(-1, joints, 3, 3).astype(np.float64))
        true = features.reshape(-1, joints, 3, 3)
        angle_errors.append(rotation_angle(reconstructed, true).mean())
        baseline_errors.append(rotation_angle(np.broadcast_to(mean_pose, true.shape), true).mean())
    return {
        "val_error_deg": float(np.mean(angle_errors)),
        "baseline_error_deg": float(np.mean(baseline_errors)),
        "val_error_norm": float(np.mean(norm_errors)),
    }


# 3. phase ---------------------------------------------------------------------------------------


def phase_stage(ctx: StageContext) -> str:
    """Train the periodic autoencoder (or take the source's); the phase and amplitude of every
    training frame, written take by take."""
    h5 = ctx.h5
    if ctx.source is None:
        model, pae_group = _train_pae(ctx)
    else:
        pae_group = ctx.source.copy("models/pae", h5.require_group("models"))
        model = load_module(pae_group, pae.PhaseAutoencoder)
    phase_group = h5.require_group("phase")
    if "features" in phase_group:
        del phase_group["features"]
    n_frames = [ctx.n_codes(index) * FRAMES_PER_CODE for index in ctx.train_ids]
    table = phase_group.create_dataset(
        "features", shape=(sum(n_frames), 2 * model.phases), dtype=np.float32
    )
    bar = _progress(len(ctx.train_ids), "phase", ctx.progress)
    row = 0
    for index, frames in zip(ctx.train_ids, n_frames, strict=True):
        phase = pae.compute_phase(model, ctx.normalized(index)[:frames])
        table[row : row + frames] = np.concatenate([phase["phase"], phase["amplitude"]], axis=1)
        row += frames
        bar.update()
        ctx.stop.check()
    bar.close()
    final_loss = float(pae_group.attrs["final_loss"])
    window = int(pae_group.attrs["window"])
    if ctx.source is not None:
        return f"model of {ctx.source.path.name}: window {window}, loss {final_loss:.4f}"
    return f"window {window}, loss {final_loss:.4f}"


def _train_pae(ctx: StageContext) -> tuple[pae.PhaseAutoencoder, h5py.Group]:
    """Train and store the PAE on velocity windows cut per batch: (model, its group)."""
    h5, preset = ctx.h5, ctx.preset
    mean, std = h5["gesture/norm_mean"][()], h5["gesture/norm_std"][()]
    reader = ctx.feature_reader()
    options = preset.pae_kwargs()
    windows = {"window": options["window"], "stride": options["stride"]}
    train_windows = PhaseWindows(
        reader, ctx.train_ids, mean=mean, std=std, **windows, ahead=ctx.ahead, pin=ctx.ahead
    )
    val_windows = PhaseWindows(reader, ctx.val_ids, mean=mean, std=std, **windows)
    try:
        model, history, pae_group = _train_and_store(
            ctx,
            pae.train_pae,
            train_windows,
            val_windows if len(val_windows) else None,
            name="pae",
            label="phase",
            options=options,
            budget=preset.pae_max_windows,
        )
    finally:
        train_windows.close()
        reader.close()
    losses = [
        epoch["val_loss"] if epoch.get("val_loss") is not None else epoch["loss"]
        for epoch in history
    ]
    pae_group.attrs["final_loss"] = float(min(losses)) if losses else float("nan")
    pae_group.attrs["window"] = preset.pae_window
    return model, pae_group


# 4. audio ---------------------------------------------------------------------------------------


def audio_stage(ctx: StageContext) -> str:
    """Learn the audio tokenizer from the training audio (or take the source's); every training
    code's token window, written take by take."""
    h5, preset = ctx.h5, ctx.preset
    # each take's frame features once, kept in the scratch file (and by an interruption, for
    # --resume): the tokenizer is fitted on them and then tokenizes them (computing them is most
    # of this stage's time)
    cache = h5.require_group("work/audio_features")
    bar = _progress(len(ctx.train_ids), "audio features", ctx.progress)
    for index in ctx.train_ids:
        if str(index) not in cache:
            audio = _take_audio(ctx.takes[index][1], ctx.n_codes(index) * FRAMES_PER_CODE)
            cache.create_dataset(str(index), data=frame_features(audio))
        bar.update()
        ctx.stop.check()
    bar.close()
    audio_group = h5.require_group("audio")
    for name in ("tokenizer", "windows"):
        if name in audio_group:
            del audio_group[name]
    if ctx.source is None:
        tokenizer: AudioTokenizer = _fit_tokenizer(ctx, cache)
        tokenizer_group = audio_group.create_group("tokenizer")
        tokenizer_group.attrs["name"] = tokenizer.name
        for name, values in tokenizer.to_arrays().items():
            tokenizer_group.create_dataset(name, data=values)
    else:
        tokenizer_group = ctx.source.copy("audio/tokenizer", audio_group)
        tokenizer = tokenizer_from_arrays(
            str(tokenizer_group.attrs["name"]), {k: tokenizer_group[k][()] for k in tokenizer_group}
        )
    n_codes = [ctx.n_codes(index) for index in ctx.train_ids]
    windows = None
    counts = np.zeros((2, tokenizer.entries), dtype=np.int64)
    bar = _progress(len(ctx.train_ids), "audio", ctx.progress)
    row = 0
    for index, codes in zip(ctx.train_ids, n_codes, strict=True):
        tokens = tokenizer.tokenize_features(cache[str(index)][()])
        for token_group in range(2):
            counts[token_group] += np.bincount(tokens[:, token_group], minlength=tokenizer.entries)
        take_windows = audio_windows(tokens, n_codes=codes, entries=tokenizer.entries)
        if windows is None:  # the first take gives the window width
            windows = audio_group.create_dataset(
                "windows",
                shape=(sum(n_codes), take_windows.shape[1]),
                dtype=np.int32,
                compression="gzip",
                shuffle=True,
            )
        windows[row : row + codes] = take_windows
        row += codes
        bar.update()
        ctx.stop.check()
    bar.close()
    del h5["work/audio_features"]
    name = "tokens" if ctx.source is None else f"tokens of {ctx.source.path.name}"
    if preset.audio_tokens == "stroke":
        speech = counts[0, 1] / max(counts[0].sum(), 1)
        # group 1 counts pauses as level 0: take them out to describe the speech frames
        levels = counts[1].copy()
        levels[0] -= counts[0, 0]
        shares = "/".join(f"{100 * count / max(levels.sum(), 1):.0f}" for count in levels)
        return f"stroke {name}: speech {100 * speech:.0f} % of frames, levels {shares} %"
    used = (counts > 0).sum(axis=1)
    return f"{name} used per group {used[0]}/{preset.audio_entries}, {used[1]}"


def _fit_tokenizer(
    ctx: StageContext, cache: h5py.Group
) -> KMeansAudioTokenizer | StrokeAudioTokenizer:
    """The preset's audio tokenizer, fitted on the training takes' frame features (``cache``,
    read one take at a time)."""
    preset = ctx.preset
    if preset.audio_tokens != "stroke":
        return KMeansAudioTokenizer.fit_features(
            (cache[str(index)][()] for index in ctx.train_ids),
            entries=preset.audio_entries,
            seed=ctx.seed,
            max_frames=preset.audio_max_frames,
        )
    untimed: list[str] = []
    bar = _TrainingBar("stroke tokens", preset.stroke_epochs, ctx.progress, stop=ctx.stop)
    try:
        tokenizer = StrokeAudioTokenizer.fit(
            _stroke_lessons(ctx, cache, untimed),
            epochs=preset.stroke_epochs,
            seed=ctx.seed,
            max_frames=preset.stroke_max_frames,
            progress=bar,
            log=log.debug,
        )
    finally:
        bar.close()
    if untimed:
        ctx.warn(
            f"{len(untimed)} training takes have no word times ({', '.join(untimed[:3])}"
            f"{', ...' if len(untimed) > 3 else ''}): their speech was taken from the "
            "audio level to teach the stroke tokenizer"
        )
    return tokenizer


def _stroke_lessons(
    ctx: StageContext, cache: h5py.Group, untimed: list[str]
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(features, stroke labels) of each training take, for the stroke tokenizer; the stems of
    takes without word times are added to ``untimed``."""
    for index in ctx.train_ids:
        features = cache[str(index)][()]
        take = ctx.takes[index][1]
        # silent here: the text stage reads the same transcripts and passes their warnings on
        words = _take_words(take, ctx.n_codes(index) * FRAMES_PER_CODE, warn=lambda _: None)
        if words is None:
            untimed.append(take.stem)
        speed = ctx.h5[f"work/hand_speed/{index}"][()]
        yield features, stroke_targets(features, hand_speed=speed, fps=FEATURE_FPS, words=words)


# 5. text ----------------------------------------------------------------------------------------


def text_stage(ctx: StageContext) -> str:
    """Every training code's word context, embedded once per distinct string.

    The distinct strings, sorted, are embedded in blocks of :data:`_TEXT_BLOCK` (kept in the
    scratch file as they come, so an interrupted stage resumes from its last block) and written
    block by block into the table.
    """
    contexts: list[str] = []
    text_group = ctx.h5.require_group("text")
    has_text = text_group.require_dataset(
        "has_text", shape=(sum(ctx.n_codes(index) for index in ctx.train_ids),), dtype=bool
    )
    missing = 0
    row = 0
    for index in ctx.train_ids:
        take = ctx.takes[index][1]
        n_codes = ctx.n_codes(index)
        words = _take_words(take, n_codes * FRAMES_PER_CODE, warn=ctx.warn)
        if words is None:
            missing += 1
            contexts += [""] * n_codes
        else:
            contexts += code_contexts(words, n_codes=n_codes)
        has_text[row : row + n_codes] = words is not None
        row += n_codes
    if missing:
        ctx.warn(f"{missing} training take(s) without a timed transcript: built with empty text")
        ctx.report.warnings.append(f"{missing} takes without text")
    share = float(np.mean([context != "" for context in contexts])) if contexts else 0.0
    distinct, context_of_code = unique_contexts(contexts)
    del contexts
    _replace_dataset(text_group, "index", context_of_code)
    del context_of_code
    blocks = ctx.h5.require_group("work/text_vectors")
    embedder = SentenceEmbedder()
    n_blocks = -(-len(distinct) // _TEXT_BLOCK)
    bar = _progress(n_blocks, "text", ctx.progress)
    for block in range(n_blocks):
        if str(block) not in blocks:
            strings = [str(s) for s in distinct[block * _TEXT_BLOCK : (block + 1) * _TEXT_BLOCK]]
            vectors = embedder.embed(strings).astype(np.float16)
            blocks.create_dataset(str(block), data=to_text_grid(vectors))
        bar.update()
        ctx.stop.check()
    bar.close()
    if "vectors" in text_group:
        del text_group["vectors"]
    table = text_group.create_dataset(
        "vectors", shape=(len(distinct), EMBEDDING_DIM), dtype=np.int16
    )
    for block in range(n_blocks):
        table[block * _TEXT_BLOCK : (block + 1) * _TEXT_BLOCK] = blocks[str(block)][()]
    del ctx.h5["work/text_vectors"]
    text_group.attrs["model"] = MODEL_NAME
    return f"{len(distinct)} distinct contexts, {share:.0%} of codes have words"


#: The function of each stage (:data:`~.scratch.STAGES` gives their order).
_STAGE_FUNCTIONS: dict[str, Callable[[StageContext], str]] = {
    "features": features_stage,
    "vqvae": vqvae_stage,
    "phase": phase_stage,
    "audio": audio_stage,
    "text": text_stage,
}
