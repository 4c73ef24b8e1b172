"""``qpg build-db``: learn the quantizers on a corpus and write one self-contained database.

Stages (docs/method.md §1–§5, §8), each resumable after an interruption:

1. ``features`` — every take's BVH to 60 fps rotation features (parallel over takes), cropped to
   the shorter of motion and audio; normalisation statistics from the training takes.
2. ``vqvae`` — the gesture VQ-VAE (validation-selected), every take encoded to codes; code
   signatures, the code-distance matrix and code usage.
3. ``phase`` — the periodic autoencoder; per-frame phase and amplitude of every training frame.
4. ``audio`` — the audio tokenizer learnt from the training audio (by default taught by the
   training takes' hand strokes, :mod:`~qpg_cli.models.stroke_tokens`); per-code token windows.
5. ``text`` — per-code word contexts from the transcripts, embedded once per distinct string.

Only training takes become searchable; validation takes select models; test takes are recorded
in ``/takes`` (with their codes, for evaluation) but never searchable.

The build works in the scratch folder ``<db>.partial``: one HDF5 file per finished stage, which
also holds the per-take motion features (and the audio features while the audio stage runs), so
memory stays bounded by one take. A finished stage's file is never written again, so a build
killed at any moment can be resumed (see :class:`_Scratch`). The final file is written fresh
from the scratch contents under a temporary name that is renamed at the very end: an interrupted
build never touches an earlier database, and a resumed build gives the same bytes as an
uninterrupted one. ``<db>.lock`` keeps a second build of the same database out while one runs.
A build that fails before any stage finished removes its scratch folder; otherwise the error
says what it kept for ``--resume``.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np
import torch
from tqdm import tqdm

from . import __version__
from .atomic import atomic_path, check_writable
from .audio import SAMPLE_RATE, load_audio
from .bvh import BvhMotion, format_hierarchy, read_bvh
from .corpus import Take, discover_takes, length_mismatch, split_takes
from .database import FRAMES_PER_CODE, SCHEMA_VERSION, open_database
from .errors import CorpusError, InputError, OutputError, QpgError, check_seed
from .features import (
    FEATURE_FPS,
    hand_speed,
    mirror_features,
    motion_features,
    normalization_stats,
)
from .models import pae, vqvae
from .models.audio_tokens import (
    KMeansAudioTokenizer,
    audio_windows,
    frame_features,
    windows_pack,
)
from .models.stroke_tokens import StrokeAudioTokenizer, stroke_targets
from .models.weights import save_module
from .outputs import check_outputs
from .rotations import rotation_angle, rotation_project
from .search import CODES_PER_STEP, SymbolIndex, candidate_windows, to_text_grid
from .text import MODEL_NAME, SentenceEmbedder, code_contexts, embed_unique
from .transcript import read_transcript, words_within

log = logging.getLogger("qpg")

STAGES = ("features", "vqvae", "phase", "audio", "text")
AUDIO_TOKENS = ("stroke", "kmeans")
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Preset:
    """Hyper-parameters of one build preset (see :data:`PRESETS`)."""

    vq_width: int
    vq_depth: int
    codebook_size: int
    vq_batch: int
    vq_epochs: int
    vq_lr: float
    vq_betas: tuple[float, float]
    vq_beta: float
    vq_stride: int
    pae_window: int
    pae_batch: int
    pae_epochs: int
    pae_stride: int
    pae_lr: float = 1e-4
    pae_weight_decay: float = 1e-4
    audio_tokens: str = "stroke"
    audio_entries: int = 320  # k-means tokens only
    audio_max_frames: int = 200_000  # k-means tokens only
    stroke_epochs: int = 40
    stroke_max_frames: int = 400_000
    mirror: bool = True

    def vqvae_kwargs(self) -> dict:
        """Keyword arguments of :func:`qpg_cli.models.vqvae.train_vqvae` for this preset."""
        return {
            "width": self.vq_width,
            "depth": self.vq_depth,
            "codebook_size": self.codebook_size,
            "beta": self.vq_beta,
            "lr": self.vq_lr,
            "betas": self.vq_betas,
            "batch_size": self.vq_batch,
            "epochs": self.vq_epochs,
        }

    def pae_kwargs(self) -> dict:
        """Keyword arguments of :func:`qpg_cli.models.pae.train_pae` for this preset."""
        return {
            "window": self.pae_window,
            "phases": 8,
            "lr": self.pae_lr,
            "weight_decay": self.pae_weight_decay,
            "batch_size": self.pae_batch,
            "epochs": self.pae_epochs,
            "stride": self.pae_stride,
        }


PRESETS: dict[str, Preset] = {
    # Seconds on a small demo corpus: for tests and quick looks.
    "tiny": Preset(
        vq_width=32,
        vq_depth=2,
        codebook_size=128,
        vq_batch=32,
        vq_epochs=20,
        vq_lr=5e-3,
        vq_betas=(0.9, 0.99),
        vq_beta=0.1,
        vq_stride=32,
        pae_window=61,
        pae_batch=64,
        pae_epochs=3,
        pae_stride=8,
        pae_lr=1e-3,
        audio_max_frames=40_000,
        stroke_epochs=10,
        stroke_max_frames=80_000,
        mirror=False,
    ),
    # The default: the demo corpus at its defaults builds in a few minutes on 2 cores.
    "cpu": Preset(
        vq_width=64,
        vq_depth=2,
        codebook_size=512,
        vq_batch=32,
        vq_epochs=8,
        vq_lr=3e-3,
        vq_betas=(0.9, 0.99),
        vq_beta=0.1,
        vq_stride=48,
        pae_window=121,
        pae_batch=128,
        pae_epochs=4,
        pae_stride=8,
        pae_lr=1e-3,
    ),
    # The paper's hyper-parameters (docs/method.md §9): a GPU job.
    "paper": Preset(
        vq_width=512,
        vq_depth=3,
        codebook_size=512,
        vq_batch=128,
        vq_epochs=200,
        vq_lr=1e-4,
        vq_betas=(0.5, 0.98),
        vq_beta=0.1,
        vq_stride=32,
        pae_window=240,
        pae_batch=128,
        pae_epochs=100,
        pae_stride=1,
    ),
}


@dataclass
class BuildReport:
    """What a build did, for the final summary."""

    path: Path
    takes: dict[str, int] = field(default_factory=dict)
    hours: dict[str, float] = field(default_factory=dict)
    stage_seconds: dict[str, float] = field(default_factory=dict)
    summaries: dict[str, str] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def default_output(corpus: str | os.PathLike[str]) -> Path:
    """``db/<corpus folder name>.h5``."""
    return Path("db") / f"{Path(corpus).resolve().name}.h5"


def corpus_fingerprint(takes: list[Take]) -> str:
    """SHA-256 over every used file's name, size and first megabyte (cheap, content-based)."""
    h = hashlib.sha256()
    for take in takes:
        for path in (take.bvh, take.wav, take.transcript):
            if path is None:
                continue
            h.update(path.name.encode())
            h.update(str(path.stat().st_size).encode())
            with open(path, "rb") as fh:
                h.update(fh.read(1 << 20))
        h.update(repr(take.span).encode())
    return h.hexdigest()[:16]


def _take_features(args: tuple[Take, bool]) -> tuple[np.ndarray, np.ndarray, str | None]:
    """Features and hand speed of one take cropped to its audio (and span). Runs in a worker.

    The hand speed, shape (n - 1,), is the faster wrist's speed between consecutive feature
    frames (file units per second): the stroke tokenizer's teacher. The third value is the
    warning for audio and motion of different lengths (:func:`~qpg_cli.corpus.length_mismatch`).
    """
    take, compat_euler = args
    torch.set_num_threads(1)
    motion = read_bvh(take.bvh)
    feats = motion_features(motion, fps=FEATURE_FPS, compat_euler=compat_euler, path=take.bvh)
    speed = hand_speed(motion, fps=FEATURE_FPS, path=take.bvh)
    wav = load_audio(take.wav, sr=SAMPLE_RATE)
    audio_seconds = len(wav) / SAMPLE_RATE
    n = min(len(feats), int(audio_seconds * FEATURE_FPS))
    start = 0
    if take.span is not None:
        start = int(round(take.span[0] * FEATURE_FPS))
        if math.isfinite(take.span[1]):  # (start, inf) means "to the end of the take"
            n = min(n, int(round(take.span[1] * FEATURE_FPS)))
    # speed sample i lies between frames i and i + 1: the cropped frames start..n-1 have n-1-start
    mismatch = length_mismatch(take, audio_seconds=audio_seconds, motion_seconds=motion.duration)
    return feats[start:n], speed[start : n - 1].astype(np.float32), mismatch


def _take_audio(take: Take, n_frames: int) -> np.ndarray:
    """The take's audio aligned with its cropped motion (same start, same length)."""
    wav = load_audio(take.wav, sr=SAMPLE_RATE)
    start = 0 if take.span is None else int(round(take.span[0] * SAMPLE_RATE))
    n = int(round(n_frames * SAMPLE_RATE / FEATURE_FPS))
    seg = wav[start : start + n]
    if len(seg) < n:
        seg = np.pad(seg, (0, n - len(seg)))
    return seg


def _take_words(take: Take, n_frames: int) -> list | None:
    """Timed words of the take in the cropped time frame, or None without a transcript."""
    if take.transcript is None:
        return None
    transcript = read_transcript(take.transcript)
    if not transcript.timed:
        return None
    offset = 0.0 if take.span is None else take.span[0]
    return words_within(transcript.words, start=offset, duration=n_frames / FEATURE_FPS)


class _BuildLock:
    """An exclusive ``flock`` on ``<db>.lock``, held for the whole build.

    A second build of the same database fails at once instead of writing into the first one's
    scratch files (HDF5's own lock is no help: a fresh build replaces the scratch files, which
    gives it new ones to lock). The system releases the lock when its process dies, however it
    dies, so a killed build never blocks the next one. The lock is taken on a file of its own
    because HDF5 takes its own ``flock`` on the files it opens.
    """

    def __init__(self, path: Path, out_path: Path) -> None:
        self.path = path
        for _ in range(100):
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError as exc:
                raise OutputError(
                    f"cannot create the build's lock file {path.name}: {exc.strerror}",
                    path=out_path,
                    hint="choose another -o",
                ) from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise OutputError(
                    f"another build is writing this database (process {holder} holds "
                    f"{path.name} and works in {out_path.name}.partial)",
                    path=out_path,
                    hint="wait for it to finish, or give another -o",
                ) from None
            except OSError as exc:  # a file system without locks (ENOLCK)
                os.close(fd)
                raise OutputError(
                    f"cannot lock {path.name}: {exc.strerror}", path=out_path
                ) from None
            # A finishing holder removes the file before it lets go: a lock on the removed file
            # would guard nothing, so lock the file that has the name now instead.
            mine = os.fstat(fd)
            with contextlib.suppress(FileNotFoundError):
                named = os.stat(path)
                if (named.st_dev, named.st_ino) == (mine.st_dev, mine.st_ino):
                    break
            os.close(fd)
        else:
            raise OutputError(f"could not take {path.name}: it keeps being replaced", path=out_path)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())  # named in the second build's error
        self.fd: int | None = fd
        self.ident = (mine.st_dev, mine.st_ino)

    def release(self) -> None:
        """Remove the lock file and let go (in that order: see ``__init__``)."""
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        os.close(self.fd)
        self.fd = None


def _forget_lock(fd: int, ident: tuple[int, int]) -> None:
    """Close a forked worker's copy of the build lock, so that a worker that outlives a killed
    build cannot keep the next one out (only the fd that is the lock file: with another start
    method the number may be any other file)."""
    with contextlib.suppress(OSError):
        st = os.fstat(fd)
        if (st.st_dev, st.st_ino) == ident:
            os.close(fd)


class _Layers:
    """The scratch files as one tree: the stage being written over the finished stages' files.

    Datasets are looked up in the newest file first; groups and datasets are created and deleted
    only in the stage being written (the finished files are open read-only).
    """

    def __init__(self) -> None:
        self.finished: list[h5py.File] = []
        self.current: h5py.File | None = None

    def _files(self) -> list[h5py.File]:
        return ([] if self.current is None else [self.current]) + self.finished[::-1]

    def _writable(self) -> h5py.File:
        if self.current is None:
            raise RuntimeError("no build stage is being written")
        return self.current

    def __getitem__(self, path: str) -> h5py.Dataset | h5py.Group:
        for f in self._files():
            if path in f:
                return f[path]
        raise KeyError(path)

    def __contains__(self, path: str) -> bool:
        return any(path in f for f in self._files())

    def __delitem__(self, path: str) -> None:
        del self._writable()[path]

    def require_group(self, path: str) -> h5py.Group:
        return self._writable().require_group(path)

    def create_group(self, path: str) -> h5py.Group:
        return self._writable().create_group(path)

    def names(self, path: str) -> list[str]:
        """The members of group ``path`` over every file (one stage may add to another's)."""
        return sorted(
            {k for f in self._files() if isinstance(f.get(path), h5py.Group) for k in f[path]}
        )

    def close(self) -> None:
        for f in self._files():
            f.close()
        self.finished, self.current = [], None


#: Per-take work of a stage that an interruption (Ctrl-C) keeps for ``--resume`` to continue.
_CONTINUED = {"features": "work/features"}
_CONFIG = "config.json"
_SCRATCH_NAMES = re.compile(
    rf"{re.escape(_CONFIG)}(\.tmp)?|({'|'.join(STAGES)})(\.writing|\.unfinished)?\.h5"
)


class _Scratch:
    """The ``<db>.partial`` scratch folder of a build, and the lock that keeps it to one build.

    The folder holds ``config.json`` (the settings and corpus fingerprint of the build) and one
    HDF5 file per finished stage, ``<stage>.h5``, with all that the stage computed (per-take
    features and codes, models, tables). A stage writes ``<stage>.writing.h5`` and renames it
    when complete; finished files are only read. A build killed at any moment therefore leaves
    its finished stages intact, and the next run drops the half-written file (the metadata of an
    HDF5 file open for writing when its process is killed can point past its end: measured
    after a SIGKILL in the phase stage, the old single scratch file no longer opened). A features
    stage stopped by Ctrl-C is closed cleanly as ``features.unfinished.h5``, and ``--resume``
    continues it from its last take.
    """

    def __init__(self, out_path: Path, config: dict, *, resume: bool) -> None:
        self.path = out_path.with_name(out_path.name + ".partial")
        self.lock = _BuildLock(out_path.with_name(out_path.name + ".lock"), out_path)
        self.h5 = _Layers()
        self.stage: str | None = None
        self.finished: list[str] = []
        try:
            self._open(json.dumps(config, sort_keys=True), resume)
        except BaseException:
            self.h5.close()
            self.lock.release()
            raise

    def _open(self, config: str, resume: bool) -> None:
        folder = self.path
        if resume and folder.is_file():
            raise QpgError(
                "cannot resume: it is the scratch file of an older qpg, which this one cannot use",
                path=folder,
                hint="run again without --resume to start over",
            )
        saved = None
        if resume:
            with contextlib.suppress(OSError):  # no folder, or one killed before its config
                saved = (folder / _CONFIG).read_text(encoding="utf-8")
        if saved is not None and saved != config:
            raise QpgError(
                "cannot resume: the unfinished build used other settings or corpus files",
                path=folder,
                hint="run again without --resume to start over",
            )
        if saved is None:
            self._remove()
            folder.mkdir()
            tmp = folder / f"{_CONFIG}.tmp"
            tmp.write_text(config, encoding="utf-8")
            os.replace(tmp, folder / _CONFIG)
        for name in os.listdir(folder):
            if name.endswith(".writing.h5"):  # its writer was killed: it cannot be trusted
                (folder / name).unlink()
        for stage in STAGES:  # stages run in order: each one's file needs the ones before
            path = folder / f"{stage}.h5"
            if not path.exists():
                break
            try:
                self.h5.finished.append(h5py.File(path, "r"))
            except OSError as exc:
                raise QpgError(
                    f"cannot resume: {path.name} does not open ({exc})",
                    path=folder,
                    hint="run again without --resume to start over",
                ) from None
            self.finished.append(stage)

    def _remove(self) -> None:
        """Remove the scratch folder, or what else has its name (an older qpg's scratch file);
        never a folder with files that no build writes."""
        path = self.path
        if not path.is_dir() or path.is_symlink():
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            return
        names = sorted(os.listdir(path))
        foreign = [n for n in names if not _SCRATCH_NAMES.fullmatch(n)]
        if foreign:
            raise OutputError(
                f"is the name of the build's scratch folder, but holds files no build writes "
                f"({', '.join(foreign[:3])})",
                path=path,
                hint="move them away, or give another -o",
            )
        for name in names:
            (path / name).unlink()
        path.rmdir()

    def done(self, stage: str) -> bool:
        """Whether ``stage`` finished in this or an earlier (resumed) run."""
        return stage in self.finished

    def begin(self, stage: str) -> None:
        """Open ``stage``'s file for writing (continuing an interrupted one's work)."""
        writing = self.path / f"{stage}.writing.h5"
        unfinished = self.path / f"{stage}.unfinished.h5"
        if unfinished.exists():
            os.replace(unfinished, writing)
            self.h5.current = h5py.File(writing, "a")
        else:
            self.h5.current = h5py.File(writing, "w")
        self.stage = stage

    def finish(self) -> None:
        """Make the stage being written a finished one: close, sync, rename, reopen read-only."""
        stage, current = self.stage, self.h5.current
        assert stage is not None and current is not None
        current.close()
        self.h5.current, self.stage = None, None
        writing, done = self.path / f"{stage}.writing.h5", self.path / f"{stage}.h5"
        fd = os.open(writing, os.O_RDONLY)
        try:  # on disk before the name says finished: a lost machine leaves no empty stage
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(writing, done)
        self.h5.finished.append(h5py.File(done, "r"))
        self.finished.append(stage)

    def abort(self, *, interrupted: bool) -> str | None:
        """After a failed or interrupted run: keep what ``--resume`` can use, remove the rest.

        Returns what was kept (for the error message), or None when nothing was and the folder
        is gone. Only an interruption keeps a stage's per-take work: after an error (a broken
        take), the corpus must change, and with it the fingerprint that ``--resume`` checks.
        """
        stage, current = self.stage, self.h5.current
        partial = 0
        if current is not None:
            group = _CONTINUED.get(stage or "")
            if interrupted and group is not None and group in current:
                partial = len(current[group])
            self.h5.current, self.stage = None, None
            current.close()
            writing = self.path / f"{stage}.writing.h5"
            if partial:
                os.replace(writing, self.path / f"{stage}.unfinished.h5")
            else:
                writing.unlink(missing_ok=True)
        self.h5.close()
        kept = []
        if self.finished:
            kept.append(
                f"the finished stage{'s' * (len(self.finished) > 1)} " + ", ".join(self.finished)
            )
        if partial:
            kept.append(f"the {stage} of {partial} take{'s' * (partial > 1)}")
        try:
            if not kept:
                self._remove()
        finally:
            self.lock.release()
        return " and ".join(kept) or None

    def remove(self) -> None:
        """After a successful build: remove the scratch folder and let the next build in."""
        try:
            self.h5.close()
            self._remove()
        finally:
            self.lock.release()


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


def build_database(
    corpus: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    speakers: list[int] | None = None,
    types: tuple[int, ...] = (0,),
    split: str = "beat",
    preset: str = "cpu",
    epochs: int | None = None,
    audio_tokens: str | None = None,
    device: str = "cpu",
    seed: int = 0,
    resume: bool = False,
    compat_euler: bool = False,
    workers: int | None = None,
    progress: bool = True,
    warn: Callable[[str], None] | None = None,
) -> BuildReport:
    """Build a gesture database from a corpus folder.

    Parameters
    ----------
    corpus : path
        A folder of takes in BEAT layout (BVH + wav, TextGrid optional).
    out : path, optional
        Database file; default ``db/<corpus folder name>.h5``. Checked for writability first.
    speakers, types : filters on the BEAT names (default: every speaker, type 0 = speech).
    split : {"beat", "qpgesture"} or a split-file path
    preset : {"tiny", "cpu", "paper"}
    epochs : int, optional
        Overrides the preset's VQ-VAE epochs (the PAE gets half as many, at least 1).
    audio_tokens : {"stroke", "kmeans"}, optional
        Overrides the preset's audio tokenizer (default ``"stroke"``): see
        :mod:`qpg_cli.models.stroke_tokens` and :mod:`qpg_cli.models.audio_tokens`.
    device : {"cpu", "cuda"}
    seed : int
        Seeds every random choice of the build.
    resume : bool
        Reuse the finished stages of an interrupted build with the same settings.
    compat_euler : bool
        Read rotation channels the way the reference did (file columns as ZXY).

    Returns
    -------
    BuildReport
    """
    warn = warn or (lambda msg: log.warning(msg))
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}", hint=f"choose one of {', '.join(PRESETS)}")
    check_seed(seed)
    cfg = PRESETS[preset]
    if epochs is not None:
        if epochs < 1:
            raise InputError(f"--epochs must be at least 1, not {epochs}")
        cfg = replace(cfg, vq_epochs=epochs, pae_epochs=max(1, epochs // 2))
    if audio_tokens is not None:
        if audio_tokens not in AUDIO_TOKENS:
            raise InputError(
                f"unknown audio tokenizer {audio_tokens!r}", hint=f"use {' or '.join(AUDIO_TOKENS)}"
            )
        cfg = replace(cfg, audio_tokens=audio_tokens)
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for but no CUDA device is available")
    if device not in ("cpu", "cuda"):
        raise InputError(f"unknown device {device!r}", hint="use cpu or cuda")
    out_path = check_writable(out if out is not None else default_output(corpus))
    corpus = Path(corpus)
    if not corpus.is_dir():
        raise CorpusError("is not a folder", path=corpus, hint="give the corpus root folder")

    takes = discover_takes(corpus, speakers=speakers, types=types, warn=warn)
    splits = split_takes(takes, rule=split, warn=warn)
    # before any training: the database may not be one of the corpus files or the split file
    check_outputs(
        {"database": out_path},
        [("corpus", f) for t in takes for f in (t.bvh, t.wav, t.transcript)]
        + [("split", split if split not in ("beat", "qpgesture") else None)],
    )
    if not splits.get("train"):
        raise CorpusError(
            f"no training takes after the {split!r} split "
            f"(speakers {speakers or 'all'}, types {list(types)})",
            path=corpus,
            hint="check the names and the --split rule, or give a split file",
        )
    ordered: list[tuple[str, Take]] = [(s, t) for s in SPLITS for t in splits.get(s, [])]
    config = {
        "preset": preset,
        "hyper_parameters": asdict(cfg),
        "seed": seed,
        "split": str(split),
        "speakers": speakers,
        "types": list(types),
        "compat_euler": compat_euler,
        "feature_fps": FEATURE_FPS,
        "frames_per_code": FRAMES_PER_CODE,
        "text_model": MODEL_NAME,
        "fingerprint": corpus_fingerprint([t for _, t in ordered]),
        "takes": {s: len(splits.get(s, [])) for s in SPLITS},
    }
    report = BuildReport(path=out_path)
    report.takes = dict(config["takes"])
    torch.manual_seed(seed)
    # Flush-to-zero is a per-thread CPU flag and PyTorch sets it on the calling thread only: its
    # worker threads would grind through the denormal gradients of near-constant channels (one
    # epoch 30x slower, measured). Small models train faster on one thread anyway.
    threads = torch.get_num_threads()
    torch.set_flush_denormal(True)
    if device == "cpu":
        torch.set_num_threads(1)
    scratch = _Scratch(out_path, config, resume=resume)  # takes <db>.lock, or refuses
    try:
        _run_stages(scratch, ordered, cfg, config, report, device, seed, workers, progress, warn)
        _write_final(scratch, out_path, ordered, config)
    except BaseException as exc:
        kept = scratch.abort(interrupted=isinstance(exc, KeyboardInterrupt))
        if kept is not None:
            note = f"{scratch.path} keeps {kept}: the same command with --resume continues"
            if isinstance(exc, QpgError):  # its one line says so
                exc.hint = f"{exc.hint}; {note}" if exc.hint else note
            else:
                warn(note)
        raise
    finally:
        torch.set_num_threads(threads)
    scratch.remove()
    return report


def _timed(report: BuildReport, stage: str, fn: Callable[[], str]) -> None:
    t0 = time.perf_counter()
    summary = fn()
    seconds = time.perf_counter() - t0
    report.stage_seconds[stage] = seconds
    report.summaries[stage] = summary
    log.info("%-8s %6.1f s  %s", stage, seconds, summary)


def _reconstruction_quality(
    model: vqvae.GestureVQVAE, takes: list[np.ndarray], mean: np.ndarray, std: np.ndarray
) -> dict[str, float]:
    """Reconstruction error of whole takes through the VQ-VAE, against the mean-pose baseline.

    Errors are the mean geodesic angle per joint and frame (degrees, after projecting decoded
    matrices to rotations), and the mean 9-D matrix error in normalised units.
    """
    errs, base, norm_errs = [], [], []
    mean_pose = rotation_project(mean.reshape(15, 3, 3).astype(np.float64))
    for x in takes:
        codes = vqvae.encode_sequence(model, ((x - mean) / std).astype(np.float32))
        y = vqvae.decode_codes(model, codes)[: len(x)]
        norm_errs.append(
            np.linalg.norm((y - (x - mean) / std).reshape(len(x), 15, 9), axis=-1).mean()
        )
        rec = rotation_project((y * std + mean).reshape(-1, 15, 3, 3).astype(np.float64))
        true = x.reshape(-1, 15, 3, 3)
        errs.append(rotation_angle(rec, true).mean())
        base.append(rotation_angle(np.broadcast_to(mean_pose, true.shape), true).mean())
    return {
        "val_error_deg": float(np.mean(errs)),
        "baseline_error_deg": float(np.mean(base)),
        "val_error_norm": float(np.mean(norm_errs)),
    }


def _replace_dataset(group: h5py.Group, name: str, data: np.ndarray, **kwargs) -> None:
    """(Re)write one dataset: a resumed stage overwrites what an interrupted run left."""
    if name in group:
        del group[name]
    group.create_dataset(name, data=data, **kwargs)


def _store_model(h5: _Layers, name: str, model: torch.nn.Module, history: list) -> h5py.Group:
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


def _run_stages(
    scratch: _Scratch,
    ordered: list[tuple[str, Take]],
    cfg: Preset,
    config: dict,
    report: BuildReport,
    device: str,
    seed: int,
    workers: int | None,
    progress: bool,
    warn: Callable[[str], None],
) -> None:
    h5 = scratch.h5
    train_ids = [i for i, (s, _) in enumerate(ordered) if s == "train"]
    val_ids = [i for i, (s, _) in enumerate(ordered) if s == "val"]

    def feats(i: int) -> np.ndarray:
        return h5[f"work/features/{i}"][()]

    def norm(i: int) -> np.ndarray:
        return ((feats(i) - h5["gesture/norm_mean"][()]) / h5["gesture/norm_std"][()]).astype(
            np.float32
        )

    # 1. features --------------------------------------------------------------------------
    def stage_features() -> str:
        g = h5.require_group("work/features")
        speeds = h5.require_group("work/hand_speed")
        todo = [i for i in range(len(ordered)) if str(i) not in g or str(i) not in speeds]
        n_workers = workers or min(2, os.cpu_count() or 1)
        bar = _progress(len(todo), "features", progress)
        jobs = [(ordered[i][1], bool(config["compat_euler"])) for i in todo]
        if n_workers > 1 and len(todo) > 1:
            lock = scratch.lock
            with ProcessPoolExecutor(
                max_workers=n_workers, initializer=_forget_lock, initargs=(lock.fd, lock.ident)
            ) as pool:
                results: Iterator = pool.map(_take_features, jobs)
                for i, (f, speed, mismatch) in zip(todo, results, strict=True):
                    if mismatch:
                        warn(f"{mismatch}; the database uses {len(f) / FEATURE_FPS:.3f} s of it")
                    _replace_dataset(g, str(i), f)
                    _replace_dataset(speeds, str(i), speed)
                    bar.update()
        else:
            for i, job in zip(todo, jobs, strict=True):
                f, speed, mismatch = _take_features(job)
                if mismatch:
                    warn(f"{mismatch}; the database uses {len(f) / FEATURE_FPS:.3f} s of it")
                _replace_dataset(g, str(i), f)
                _replace_dataset(speeds, str(i), speed)
                bar.update()
        bar.close()
        short = [ordered[i][1].stem for i in range(len(ordered)) if len(g[str(i)]) < 8 * 5]
        if short:
            raise CorpusError(
                f"takes shorter than 0.7 s after cropping to their audio: {', '.join(short)}",
                hint="remove them or check that BVH and wav belong together",
            )
        mean, std = normalization_stats((g[str(i)][()] for i in train_ids), min_std=0.01)
        gg = h5.require_group("gesture")
        for name, arr in (("norm_mean", mean), ("norm_std", std)):
            _replace_dataset(gg, name, arr.astype(np.float32))
        frames = {s: 0 for s in SPLITS}
        for i, (s, _) in enumerate(ordered):
            frames[s] += len(g[str(i)])
        report.hours = {s: frames[s] / FEATURE_FPS / 3600 for s in SPLITS}
        return ", ".join(f"{s} {report.hours[s] * 60:.1f} min" for s in SPLITS)

    # 2. VQ-VAE ----------------------------------------------------------------------------
    def stage_vqvae() -> str:
        train_seq = [norm(i) for i in train_ids]
        if cfg.mirror:
            mean, std = h5["gesture/norm_mean"][()], h5["gesture/norm_std"][()]
            train_seq += [
                (
                    (mirror_features(feats(i), compat_euler=bool(config["compat_euler"])) - mean)
                    / std
                ).astype(np.float32)
                for i in train_ids
            ]
        val_seq = [norm(i) for i in val_ids]
        train_w = vqvae.make_windows(train_seq, length=240, stride=cfg.vq_stride, lazy=True)
        val_w = vqvae.make_windows(val_seq, length=240, stride=240) if val_seq else None
        if len(train_w) == 0:
            raise CorpusError("no training take is 4 s long or more; the VQ-VAE needs 240 frames")
        del train_seq
        bar = _TrainingBar("vq-vae", cfg.vq_epochs, progress)
        model, history = vqvae.train_vqvae(
            train_w,
            val_w,
            **cfg.vqvae_kwargs(),
            seed=seed,
            device=device,
            progress=bar,
            log=log.debug,
        )
        bar.close()
        model = model.to("cpu").eval()
        vq_group = _store_model(h5, "vqvae", model, history)
        # Encode every take (all splits) in one pass each; searchable tables from training takes.
        all_codes, n_codes = [], []
        for i, (s, _) in enumerate(ordered):
            c = vqvae.encode_sequence(model, norm(i))
            if s == "train":  # whole codes only: code p covers frames 8p..8p+7
                c = c[: len(feats(i)) // FRAMES_PER_CODE]
            all_codes.append(c)
            n_codes.append(len(c))
        tg = h5.require_group("work/codes")
        for i, c in enumerate(all_codes):
            _replace_dataset(tg, str(i), c.astype(np.int16))
        train_codes = np.concatenate([all_codes[i] for i in train_ids])
        k = cfg.codebook_size
        usage = np.bincount(train_codes, minlength=k)
        sig = vqvae.code_signatures(model, codebook_size=k)
        dist = np.linalg.norm(sig[:, None, :] - sig[None, :, :], axis=-1).astype(np.float32)
        gg = h5.require_group("gesture")
        for name, arr in (("signatures", sig.astype(np.float32)), ("code_distance", dist)):
            _replace_dataset(gg, name, arr)
        _replace_dataset(gg, "usage", usage.astype(np.int64))
        quality = _reconstruction_quality(
            model,
            [feats(i) for i in (val_ids or train_ids)],
            h5["gesture/norm_mean"][()],
            h5["gesture/norm_std"][()],
        )
        vq_group.attrs.update(quality)
        vq_group.attrs["error_split"] = "val" if val_ids else "train"
        used = int((usage > 0).sum())
        return (
            f"{len(train_w)} windows, {used}/{k} codes used, reconstruction error "
            f"{quality['val_error_deg']:.2f}° (mean pose {quality['baseline_error_deg']:.2f}°)"
        )

    # 3. phase -----------------------------------------------------------------------------
    def stage_phase() -> str:
        train_seq = [norm(i) for i in train_ids]
        val_seq = [norm(i) for i in val_ids]
        bar = _TrainingBar("phase", cfg.pae_epochs, progress)
        model, history = pae.train_pae(
            train_seq,
            val_seq or None,
            **cfg.pae_kwargs(),
            seed=seed,
            device=device,
            progress=bar,
            log=log.debug,
        )
        bar.close()
        model = model.to("cpu").eval()
        pae_group = _store_model(h5, "pae", model, history)
        rows = []
        bar = _progress(len(train_ids), "phase", progress)
        for i in train_ids:
            n = len(h5[f"work/codes/{i}"]) * FRAMES_PER_CODE
            ph = pae.compute_phase(model, norm(i)[:n])
            rows.append(np.concatenate([ph["phase"], ph["amplitude"]], axis=1).astype(np.float32))
            bar.update()
        bar.close()
        pg = h5.require_group("phase")
        _replace_dataset(pg, "features", np.concatenate(rows))
        losses = [h["val_loss"] if h.get("val_loss") is not None else h["loss"] for h in history]
        final = float(min(losses)) if losses else float("nan")
        pae_group.attrs["final_loss"] = final
        pae_group.attrs["window"] = cfg.pae_window
        return f"window {cfg.pae_window}, loss {final:.4f}"

    # 4. audio -----------------------------------------------------------------------------
    def stage_audio() -> str:
        def n_frames(i: int) -> int:
            return len(h5[f"work/codes/{i}"]) * FRAMES_PER_CODE

        # each take's frame features once, kept in the scratch file: the tokenizer is fitted on
        # them and then tokenizes them (computing them is most of this stage's time)
        if "work/audio_features" in h5:
            del h5["work/audio_features"]
        cache = h5.create_group("work/audio_features")

        def train_features() -> Iterator[np.ndarray]:
            for i in train_ids:
                x = frame_features(_take_audio(ordered[i][1], n_frames(i)))
                cache.create_dataset(str(i), data=x)
                yield x

        untimed: list[str] = []

        def train_takes() -> Iterator[tuple[np.ndarray, np.ndarray]]:
            """(features, stroke labels) of each training take, for the stroke tokenizer."""
            for i, x in zip(train_ids, train_features(), strict=True):
                take = ordered[i][1]
                words = _take_words(take, n_frames(i))
                if words is None:
                    untimed.append(take.stem)
                speed = h5[f"work/hand_speed/{i}"][()]
                yield x, stroke_targets(x, hand_speed=speed, fps=FEATURE_FPS, words=words)

        tokenizer: KMeansAudioTokenizer | StrokeAudioTokenizer
        if cfg.audio_tokens == "stroke":
            bar = _TrainingBar("stroke tokens", cfg.stroke_epochs, progress)
            tokenizer = StrokeAudioTokenizer.fit(
                train_takes(),
                epochs=cfg.stroke_epochs,
                seed=seed,
                max_frames=cfg.stroke_max_frames,
                progress=bar,
                log=log.debug,
            )
            bar.close()
            if untimed:
                warn(
                    f"{len(untimed)} training takes have no word times ({', '.join(untimed[:3])}"
                    f"{', ...' if len(untimed) > 3 else ''}): their speech was taken from the "
                    "audio level to teach the stroke tokenizer"
                )
        else:
            tokenizer = KMeansAudioTokenizer.fit_features(
                train_features(),
                entries=cfg.audio_entries,
                seed=seed,
                max_frames=cfg.audio_max_frames,
            )
        ag = h5.require_group("audio")
        for name in ("tokenizer", "windows"):
            if name in ag:
                del ag[name]
        tk = ag.create_group("tokenizer")
        tk.attrs["name"] = tokenizer.name
        for name, arr in tokenizer.to_arrays().items():
            tk.create_dataset(name, data=arr)
        windows, counts = [], np.zeros((2, tokenizer.entries), dtype=np.int64)
        bar = _progress(len(train_ids), "audio", progress)
        for i in train_ids:
            tokens = tokenizer.tokenize_features(cache[str(i)][()])
            for g in range(2):
                counts[g] += np.bincount(tokens[:, g], minlength=tokenizer.entries)
            windows.append(
                audio_windows(tokens, n_codes=len(h5[f"work/codes/{i}"]), entries=tokenizer.entries)
            )
            bar.update()
        bar.close()
        ag.create_dataset(
            "windows",
            data=np.concatenate(windows).astype(np.int32),
            compression="gzip",
            shuffle=True,
        )
        del h5["work/audio_features"]
        if cfg.audio_tokens == "stroke":
            speech = counts[0, 1] / max(counts[0].sum(), 1)
            # group 1 counts pauses as level 0: take them out to describe the speech frames
            levels = counts[1].copy()
            levels[0] -= counts[0, 0]
            shares = "/".join(f"{100 * c / max(levels.sum(), 1):.0f}" for c in levels)
            return f"stroke tokens: speech {100 * speech:.0f} % of frames, levels {shares} %"
        used = (counts > 0).sum(axis=1)
        return f"tokens used per group {used[0]}/{cfg.audio_entries}, {used[1]}"

    # 5. text ------------------------------------------------------------------------------
    def stage_text() -> str:
        contexts: list[str] = []
        has_text: list[np.ndarray] = []
        missing = 0
        for i in train_ids:
            take = ordered[i][1]
            n = len(h5[f"work/codes/{i}"])
            words = _take_words(take, n * FRAMES_PER_CODE)
            if words is None:
                missing += 1
                contexts += [""] * n
                has_text.append(np.zeros(n, dtype=bool))
            else:
                contexts += code_contexts(words, n_codes=n)
                has_text.append(np.ones(n, dtype=bool))
        if missing:
            warn(f"{missing} training take(s) without a timed transcript: built with empty text")
            report.warnings.append(f"{missing} takes without text")
        vectors, index = embed_unique(contexts, SentenceEmbedder())
        tg = h5.require_group("text")
        _replace_dataset(tg, "vectors", to_text_grid(vectors))
        _replace_dataset(tg, "index", index.astype(np.int32))
        _replace_dataset(tg, "has_text", np.concatenate(has_text))
        tg.attrs["model"] = MODEL_NAME
        share = float(np.mean([c != "" for c in contexts])) if contexts else 0.0
        return f"{len(vectors)} distinct contexts, {share:.0%} of codes have words"

    for stage, fn in zip(
        STAGES, (stage_features, stage_vqvae, stage_phase, stage_audio, stage_text), strict=True
    ):
        if scratch.done(stage):
            log.info("%-8s reused from the unfinished build", stage)
            continue
        scratch.begin(stage)
        _timed(report, stage, fn)
        scratch.finish()


@dataclass(frozen=True)
class _CodeTables:
    """Per-take code tables and the matching database's rows (training takes only)."""

    codes: list[np.ndarray]  # per take, int16
    n_codes: np.ndarray  # (n,) per take
    n_frames: np.ndarray  # (n,) 60 fps frames per take
    code_start: np.ndarray  # (n,) where each take's codes start in takes/codes
    db_start: np.ndarray  # (n,) first database row of each training take, -1 otherwise
    train_codes: np.ndarray  # (N,) the database rows' codes
    take_of_code: np.ndarray  # (N,) take index of each row
    position: np.ndarray  # (N,) code index within its take
    candidates: np.ndarray  # rows with a whole step (4 codes) of their take from there on


def _code_tables(h5: _Layers, ordered: list[tuple[str, Take]]) -> _CodeTables:
    n = len(ordered)
    codes = [h5[f"work/codes/{i}"][()].astype(np.int16) for i in range(n)]
    n_codes = np.array([len(c) for c in codes], dtype=np.int64)
    n_frames = np.array([len(h5[f"work/features/{i}"]) for i in range(n)], dtype=np.int64)
    code_start = np.concatenate([[0], np.cumsum(n_codes)[:-1]]).astype(np.int64)
    train = [i for i, (s, _) in enumerate(ordered) if s == "train"]
    db_start = np.full(n, -1, dtype=np.int64)
    db_start[train] = np.concatenate([[0], np.cumsum(n_codes[train])[:-1]])
    take_of_code = np.concatenate([np.full(n_codes[i], i, dtype=np.int32) for i in train])
    position = np.concatenate([np.arange(n_codes[i], dtype=np.int32) for i in train])
    candidates = np.flatnonzero(position + CODES_PER_STEP <= n_codes[take_of_code]).astype(np.int64)
    return _CodeTables(
        codes=codes,
        n_codes=n_codes,
        n_frames=n_frames,
        code_start=code_start,
        db_start=db_start,
        train_codes=np.concatenate([codes[i] for i in train]),
        take_of_code=take_of_code,
        position=position,
        candidates=candidates,
    )


def _write_final(
    scratch: _Scratch, out_path: Path, ordered: list[tuple[str, Take]], config: dict
) -> None:
    """Assemble the final database from the scratch files; atomic rename at the end.

    Every object is written anew from its values (:func:`_copy_fresh`), never copied as an HDF5
    object: a copy would carry the layout of its scratch object header, which depends on how the
    build went (a resumed stage, a reopened file), and the same build would give other bytes.
    """
    h5 = scratch.h5
    tables = _code_tables(h5, ordered)
    first_train = next(t for s, t in ordered if s == "train")
    template = read_bvh(first_train.bvh)

    with atomic_path(out_path) as tmp:
        with h5py.File(tmp, "w") as out:
            out.attrs["schema_version"] = SCHEMA_VERSION
            out.attrs["qpg_version"] = __version__
            out.attrs["config"] = json.dumps(config, sort_keys=True)
            _write_takes(out, ordered, tables)
            _write_gesture(out, h5, tables)
            for group in ("phase", "audio", "text"):
                _copy_fresh(h5[group], out, group)
            models = out.create_group("models")
            for name in h5.names("models"):  # the VQ-VAE and the PAE, from their stages' files
                _copy_fresh(h5[f"models/{name}"], models, name)
            _write_audio_index(out, tables)
            _write_skeleton(out, template, source=first_train.stem)
        # Validate before the rename: a database that does not open is never left behind.
        with open_database(tmp):
            pass


#: Bytes read and written at a time when a dataset is copied into the final file.
_COPY_BLOCK = 1 << 24


def _copy_fresh(src: h5py.Group | h5py.Dataset, parent: h5py.Group, name: str) -> None:
    """Write ``src`` as ``parent[name]`` from its values: attributes (by name), then members
    (by name, recursively) or the data (in row blocks, so memory stays bounded).

    Datasets keep their type, chunks and filters. The result depends only on the values, so
    the same values give the same bytes however the scratch files were written.
    """
    if isinstance(src, h5py.Dataset):
        dst: h5py.Group | h5py.Dataset = parent.create_dataset(
            name,
            shape=src.shape,
            dtype=src.dtype,
            chunks=src.chunks,
            compression=src.compression,
            compression_opts=src.compression_opts,
            shuffle=src.shuffle,
            fletcher32=src.fletcher32,
            scaleoffset=src.scaleoffset,
        )
    else:
        dst = parent.create_group(name)
    for key in sorted(src.attrs):
        attr = src.attrs.get_id(key)
        dst.attrs.create(key, src.attrs[key], shape=attr.shape, dtype=attr.dtype)
    if isinstance(src, h5py.Group):
        for key in sorted(src):
            _copy_fresh(src[key], dst, key)
    elif src.ndim == 0:
        dst[()] = src[()]
    elif src.size:
        row = max(src.dtype.itemsize * (src.size // src.shape[0]), 1)
        step = max(_COPY_BLOCK // row, 1)
        if src.chunks is not None:  # whole chunks per block: each chunk is compressed once
            step = max(step // src.chunks[0], 1) * src.chunks[0]
        for start in range(0, src.shape[0], step):
            dst[start : start + step] = src[start : start + step]


def _write_takes(out: h5py.File, ordered: list[tuple[str, Take]], tables: _CodeTables) -> None:
    """``/takes``: every take of the build, its split and its codes (docs/db-format.md)."""
    tg = out.create_group("takes")
    tg.create_dataset(
        "stem", data=np.array([t.stem for _, t in ordered], dtype=h5py.string_dtype())
    )
    tg.create_dataset("split", data=np.array([s for s, _ in ordered], dtype=h5py.string_dtype()))
    speakers = [t.name.speaker if t.name is not None else -1 for _, t in ordered]
    tg.create_dataset("speaker", data=np.array(speakers, dtype=np.int64))
    tg.create_dataset("n_frames", data=tables.n_frames)
    tg.create_dataset("n_codes", data=tables.n_codes)
    tg.create_dataset("code_start", data=tables.code_start)
    tg.create_dataset("db_start", data=tables.db_start)
    tg.create_dataset("codes", data=np.concatenate(tables.codes), compression="gzip", shuffle=True)


def _write_gesture(out: h5py.File, h5: _Layers, tables: _CodeTables) -> None:
    """``/gesture``: the code tables of the search, over the training takes' rows."""
    gg = out.create_group("gesture")
    for name in ("norm_mean", "norm_std", "signatures", "code_distance", "usage"):
        _copy_fresh(h5[f"gesture/{name}"], gg, name)
    for name, data in (
        ("codes", tables.train_codes),
        ("take", tables.take_of_code),
        ("position", tables.position),
        ("candidates", tables.candidates),
    ):
        gg.create_dataset(name, data=data, compression="gzip", shuffle=True)


def _write_audio_index(out: h5py.File, tables: _CodeTables) -> None:
    """``/audio/index``: the symbol index of the search, so ``qpg match`` need not build it
    (one sort of every window cell: about 1 s at full-BEAT scale). Not written for windows of
    a small alphabet (the stroke tokenizer's), which the search never indexes."""
    windows = candidate_windows(tables.train_codes, tables.candidates, out["audio/windows"][()])
    if windows_pack(windows):
        return
    group = out.create_group("audio/index")
    for name, data in SymbolIndex.build(windows).to_arrays().items():
        group.create_dataset(name, data=data)


def _write_skeleton(out: h5py.File, template: BvhMotion, *, source: str) -> None:
    """``/skeleton``: the output skeleton, its rest pose and where it came from."""
    sk = out.create_group("skeleton")
    sk.create_dataset("hierarchy", data="\n".join(format_hierarchy(template.skeleton)))
    sk.create_dataset("rest", data=template.values[0].astype(np.float32))
    sk.attrs["frame_time"] = 1.0 / FEATURE_FPS
    sk.attrs["source"] = source
