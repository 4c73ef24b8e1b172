"""Objective evaluation: every system on every take of a split, then the paper's table.

Three steps, each one command, so that ``make -j`` can run the takes in parallel and a rerun does
only what is missing or stale:

1. ``qpg eval-plan DB CORPUS`` (:func:`plan_evaluation`, :func:`write_plan`): checks that the
   corpus is the one the database was built from (same fingerprint), lists the takes of the split
   and writes ``OUT/plan.json`` and ``OUT/eval.mk``, a makefile with one target per system and
   take. Both files are rewritten only when their content changes, so their time stamps (and
   make's view of what is up to date) survive a rerun.
2. ``qpg eval-take PLAN SYSTEM STEM`` (:func:`run_take`): one system on one take, written to
   ``OUT/<system>/<stem>.bvh`` (atomically: an interrupted batch leaves no partial file).
3. ``qpg score GT_DIR PRED_DIR...`` (:func:`score_folders`, :func:`write_results`): the metrics
   of each prediction folder against the reference folder, as a table on the terminal,
   ``results.json``, ``results.md`` and PNG plots of the speed histograms.

Systems (:data:`SYSTEMS`):

``gt``
    The take's own motion: its corpus BVH cut to the part the database uses (the split's span,
    cropped to the audio), with the matching cut of its audio (``.wav``) and transcript
    (``.TextGrid``). This folder is the reference set of the scores and the input of every other
    system; scored against itself it gives exactly 0.
``full``, ``no-phase``, ``no-text``, ``no-audio``
    ``qpg match`` on the take's audio and transcript, with the paper's ablations.
``random``
    Random 4-code continuations of the database (the matching step), concatenated to the take's
    length and decoded like a match: the chance level of the search.
``reconstructed``
    The take's own stored codes decoded: the VQ-VAE's error alone (the ceiling of any matching).

Metrics (:mod:`qpg_cli.metrics`, definitions and defaults in docs/metrics.md): joint positions by
forward kinematics of the 15 upper-body joints, hip-centred, in cm, at 60 fps. FGD on feature
space uses a motion autoencoder trained on the database's training motion (the training takes'
BVHs through the same pipeline) and stored, with the z-score statistics and the joints' mean
speeds, as plain arrays in ``OUT/fgd_extractor.h5``; it is reused while the database fingerprint
and the parameters match. FGD on raw data space uses the same z-scored windows. Hellinger distance
of the joint-speed histograms, BeatAlign with its time-shifted null (mean ± std and a z-score),
L1 diversity, average jerk and acceleration.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shlex
import struct
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np

from . import __version__
from .atomic import atomic_path, atomic_text, check_writable
from .audio import SAMPLE_RATE, load_audio
from .bvh import BvhMotion, Skeleton, read_bvh, write_bvh
from .database import FRAMES_PER_CODE, GestureDatabase, open_database
from .errors import CorpusError, DatabaseError, InputError, check_seed
from .features import FEATURE_FPS, UPPER_BODY_JOINTS, joint_positions, motion_fps
from .metrics import (
    audio_onsets,
    beat_align,
    beat_align_null,
    beat_align_z,
    clip_windows,
    frechet_distance,
    hellinger_distance,
    jerk_and_acceleration,
    joint_mean_speed,
    l1_diversity,
    pose_stats,
    speed_histogram,
)
from .outputs import check_outputs

if TYPE_CHECKING:
    from .match import Matcher

log = logging.getLogger("qpg")

__all__ = [
    "MATCH_SYSTEMS",
    "PAPER_RESULTS",
    "SYSTEMS",
    "EvalPlan",
    "FgdExtractor",
    "PlanTake",
    "ScoreParams",
    "ScoreResult",
    "default_out_dir",
    "evaluate",
    "format_makefile",
    "format_markdown",
    "format_table",
    "load_extractor",
    "plan_evaluation",
    "random_codes",
    "read_plan",
    "run_plan",
    "run_take",
    "save_extractor",
    "score_and_write",
    "score_folders",
    "skeleton_difference",
    "stale_outputs",
    "take_prerequisites",
    "train_extractor",
    "write_plan",
    "write_results",
]

#: Every system ``qpg eval-take`` can run, in table order.
SYSTEMS: tuple[str, ...] = (
    "gt",
    "full",
    "no-phase",
    "no-text",
    "no-audio",
    "random",
    "reconstructed",
)
#: The systems that are ``qpg match`` runs, with their ablation switches.
MATCH_SYSTEMS: dict[str, dict[str, bool]] = {
    "full": {},
    "no-phase": {"use_phase": False},
    "no-text": {"use_text": False},
    "no-audio": {"use_audio": False},
}
#: Codes per random segment: one matching step (0.53 s).
RANDOM_SEGMENT_CODES = 4

#: The paper's BEAT table (QPGesture, CVPR 2023): Hellinger distance average, FGD on feature
#: space, FGD on raw data space. Other data, extractor and clip count: compare rankings only.
PAPER_RESULTS: dict[str, tuple[float, float, float]] = {
    "GT": (0.0, 0.0, 0.0),
    "StyleGestures": (0.136, 35.842, 9846.927),
    "KNN": (0.364, 43.030, 12470.061),
    "CaMN": (0.149, 52.496, 10549.455),
    "QPGesture": (0.136, 19.921, 5742.281),
}

PLAN_FORMAT = "qpg-eval-plan"
EXTRACTOR_FORMAT = "qpg-fgd-extractor"
_FORMAT_VERSION = 1


# --------------------------------------------------------------------------------------------
# the plan


@dataclass(frozen=True)
class PlanTake:
    """One take of a plan: where its files are and which part of it the database uses.

    Attributes
    ----------
    stem : str
        File stem, the output name (``<system>/<stem>.bvh``).
    index : int
        Index of the take in the database's ``/takes``.
    bvh, wav : str
        The corpus files.
    transcript : str or None
        The corpus transcript, if any.
    start_frame : int
        First 60 fps frame of the part used (non-zero for the halves of a split take).
    n_frames : int
        60 fps frames used (cropped to the audio, as in the database).
    """

    stem: str
    index: int
    bvh: str
    wav: str
    transcript: str | None
    start_frame: int
    n_frames: int

    @property
    def seconds(self) -> float:
        return self.n_frames / FEATURE_FPS


@dataclass(frozen=True)
class EvalPlan:
    """What an evaluation runs: the takes of one split, the systems and where outputs go.

    Paths are kept as given (relative ones relative to the folder the plan is used from, as make
    runs every command from the same folder).
    """

    database: str
    corpus: str
    split: str
    systems: tuple[str, ...]
    seed: int
    out_dir: str
    fingerprint: str
    takes: tuple[PlanTake, ...]
    train: tuple[PlanTake, ...]

    @property
    def path(self) -> Path:
        """``OUT/plan.json``."""
        return Path(self.out_dir) / "plan.json"

    @property
    def makefile(self) -> Path:
        """``OUT/eval.mk``."""
        return Path(self.out_dir) / "eval.mk"

    def output(self, system: str, stem: str) -> Path:
        """``OUT/<system>/<stem>.bvh``."""
        return Path(self.out_dir) / system / f"{stem}.bvh"

    def take(self, stem: str) -> PlanTake:
        for t in self.takes:
            if t.stem == stem:
                return t
        shown = ", ".join(t.stem for t in self.takes[:5])
        more = f" and {len(self.takes) - 5} more" if len(self.takes) > 5 else ""
        raise InputError(
            f"take {stem!r} is not in the plan's {self.split} split ({shown}{more})",
            path=self.path,
        )

    def to_json(self) -> dict:
        return {
            "format": PLAN_FORMAT,
            "version": _FORMAT_VERSION,
            "database": self.database,
            "corpus": self.corpus,
            "split": self.split,
            "systems": list(self.systems),
            "seed": self.seed,
            "out_dir": self.out_dir,
            "fingerprint": self.fingerprint,
            "takes": [asdict(t) for t in self.takes],
            "train": [asdict(t) for t in self.train],
        }


def _check_systems(systems: Iterable[str]) -> tuple[str, ...]:
    systems = tuple(systems)
    unknown = [s for s in systems if s not in SYSTEMS]
    if unknown:
        raise InputError(
            f"unknown system(s) {', '.join(unknown)}", hint=f"choose from {', '.join(SYSTEMS)}"
        )
    if not systems:
        raise InputError("no system to evaluate", hint=f"choose from {', '.join(SYSTEMS)}")
    # 'gt' is the reference and the input of every other system: always part of a plan.
    return tuple(s for s in SYSTEMS if s in systems or s == "gt")


def default_out_dir(db: str | os.PathLike[str]) -> Path:
    """``out/<database file stem>``, e.g. ``out/demo`` for ``db/demo.h5``."""
    return Path("out") / Path(db).stem


def plan_evaluation(
    db: str | os.PathLike[str],
    corpus: str | os.PathLike[str],
    *,
    split: str = "test",
    systems: Sequence[str] = SYSTEMS,
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    warn: Callable[[str], None] | None = None,
) -> EvalPlan:
    """Plan the evaluation of a database on one split of its corpus.

    The corpus is discovered and split with the database's own settings (split rule, speakers,
    types) and must give the database's fingerprint, so that the reference motion is the motion
    the database was built from.

    Parameters
    ----------
    db : path
        The database file.
    corpus : path
        The corpus folder it was built from.
    split : {"test", "val", "train"}
        The takes to evaluate on.
    systems : sequence of str
        Systems to run (:data:`SYSTEMS`); ``gt`` is always included.
    seed : int
        Seed of ``qpg match`` and of the random baseline.
    out_dir : path, optional
        Default ``out/<database stem>``.

    Returns
    -------
    EvalPlan

    Raises
    ------
    CorpusError
        If the corpus does not match the database, or the split has no takes.
    """
    from .build import SPLITS, corpus_fingerprint
    from .corpus import discover_takes, split_takes

    systems = _check_systems(systems)
    check_seed(seed)
    if split not in ("train", "val", "test"):
        raise InputError(f"unknown split {split!r}", hint="use test, val or train")
    db_path = Path(db)
    with open_database(db_path) as database:
        config = database.config
        records = database.takes
        fingerprint = database.fingerprint
    if not any(r.split == split for r in records):
        counts = ", ".join(f"{s} {sum(r.split == s for r in records)}" for s in SPLITS)
        raise CorpusError(
            f"the {split} split of the database has no takes ({counts})",
            path=db_path,
            hint="choose another --split, or rebuild with a split rule that holds takes out",
        )
    rule = str(config.get("split", "beat"))
    speakers = config.get("speakers")
    types = config.get("types", [0])
    takes = discover_takes(corpus, speakers=speakers, types=types, warn=warn)
    splits = split_takes(takes, rule=rule, warn=warn)
    ordered = [(s, t) for s in SPLITS for t in splits.get(s, [])]
    found = corpus_fingerprint([t for _, t in ordered])
    if found != fingerprint or len(ordered) != len(records):
        raise CorpusError(
            f"is not the corpus {db_path} was built from (fingerprint {found}, the database "
            f"has {fingerprint})",
            path=corpus,
            hint="give the corpus folder the database was built from, or rebuild the database",
        )
    chosen: list[PlanTake] = []
    train: list[PlanTake] = []
    for i, ((s, take), rec) in enumerate(zip(ordered, records, strict=True)):
        if (rec.stem, rec.split) != (take.stem, s):
            raise CorpusError(
                f"take {i} is {take.stem} ({s}) here but {rec.stem} ({rec.split}) in {db_path}",
                path=corpus,
                hint="rebuild the database",
            )
        start = 0 if take.span is None else int(round(take.span[0] * FEATURE_FPS))
        item = PlanTake(
            stem=take.stem,
            index=i,
            bvh=str(take.bvh),
            wav=str(take.wav),
            transcript=None if take.transcript is None else str(take.transcript),
            start_frame=start,
            n_frames=rec.n_frames,
        )
        if s == split:
            chosen.append(item)
        if s == "train":
            train.append(item)
    stems = [t.stem for t in chosen]
    if len(set(stems)) != len(stems):
        raise CorpusError(f"the {split} split lists a take twice", path=corpus)
    return EvalPlan(
        database=str(db),
        corpus=str(corpus),
        split=split,
        systems=systems,
        seed=int(seed),
        out_dir=str(out_dir if out_dir is not None else default_out_dir(db)),
        fingerprint=fingerprint,
        takes=tuple(chosen),
        train=tuple(train),
    )


def read_plan(path: str | os.PathLike[str]) -> EvalPlan:
    """Read a ``plan.json`` written by :func:`write_plan`.

    Raises
    ------
    InputError
        If the file is missing or not a plan.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("plan not found", path=path, hint="run qpg eval-plan first") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot be read as a plan: {exc}", path=path) from None
    if not isinstance(data, dict) or data.get("format") != PLAN_FORMAT:
        raise InputError("is not an evaluation plan", path=path, hint="run qpg eval-plan")
    if data.get("version") != _FORMAT_VERSION:
        raise InputError(
            f"is a plan of format version {data.get('version')}, this qpg reads {_FORMAT_VERSION}",
            path=path,
            hint="run qpg eval-plan again",
        )
    try:
        return EvalPlan(
            database=str(data["database"]),
            corpus=str(data["corpus"]),
            split=str(data["split"]),
            systems=_check_systems(data["systems"]),
            seed=int(data["seed"]),
            out_dir=str(data["out_dir"]),
            fingerprint=str(data["fingerprint"]),
            takes=tuple(PlanTake(**t) for t in data["takes"]),
            train=tuple(PlanTake(**t) for t in data["train"]),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise InputError(
            f"is a damaged plan ({exc})", path=path, hint="run qpg eval-plan"
        ) from None


def _write_if_changed(path: Path, text: str) -> bool:
    """Write ``text`` atomically unless the file already holds it (keeps its time stamp)."""
    try:
        if path.read_text(encoding="utf-8") == text:
            return False
    except (OSError, UnicodeDecodeError):
        pass
    with atomic_text(path) as fh:
        fh.write(text)
    return True


def take_prerequisites(plan: EvalPlan, system: str, take: PlanTake) -> list[str]:
    """The files an output is made from: it is stale when one of them is newer.

    ``gt`` outputs come from the take's corpus files and the database (which says what part of
    the take it used); every other system from the take's ``gt`` files (its audio and
    transcript) and the database. The plan itself is not one: adding a system to it redoes
    nothing else.
    """
    if system == "gt":
        files = [take.bvh, take.wav]
        if take.transcript is not None:
            files.append(take.transcript)
        return [*files, plan.database]
    return [str(plan.output("gt", take.stem)), plan.database]


def _plan_inputs(plan: EvalPlan) -> list[tuple[str, str | None]]:
    """The database and the corpus files of every take a plan reads."""
    files = [("database", plan.database)]
    for take in (*plan.takes, *plan.train):
        files += [("corpus", take.bvh), ("corpus", take.wav), ("corpus", take.transcript)]
    return files


def _take_files(plan: EvalPlan, system: str, take: PlanTake) -> tuple[list[Path], list]:
    """What ``run_take`` writes (or removes) for one output, and what it reads."""
    out = plan.output(system, take.stem)
    if system == "gt":  # the BVH, the cut audio and one transcript; the other one is removed
        outputs = [out, *(out.parent / f"{take.stem}{e}" for e in (".wav", ".TextGrid", ".txt"))]
        inputs = [("corpus", take.bvh), ("corpus", take.wav), ("corpus", take.transcript)]
    else:
        outputs = [out, out.with_suffix(".json")]
        gt = plan.output("gt", take.stem)
        inputs = [("gt", gt.parent / f"{take.stem}{e}") for e in (".bvh", ".wav", ".TextGrid")]
        inputs.append(("gt", gt.parent / f"{take.stem}.txt"))
    return outputs, [("plan", plan.path), ("database", plan.database), *inputs]


_MAKE_UNSAFE = set(":%;\n\r\t=")


def _make_path(path: str) -> str:
    """A path as a make target or prerequisite (spaces, ``#`` and ``$`` escaped)."""
    bad = sorted(set(path) & _MAKE_UNSAFE)
    if bad:
        raise InputError(
            f"path {path!r} holds {' '.join(repr(c) for c in bad)}, which make cannot name",
            hint="move the corpus or the database to a path without these characters",
        )
    return path.replace("\\", "\\\\").replace("$", "$$").replace("#", "\\#").replace(" ", "\\ ")


def _make_arg(text: str) -> str:
    """A shell argument in a make recipe."""
    return shlex.quote(text).replace("$", "$$")


def format_makefile(plan: EvalPlan) -> str:
    """The ``eval.mk`` of a plan: one target per system and take, then the scores.

    Run it as ``make -f OUT/eval.mk QPG=path/to/qpg -j N``. Its default target is
    ``OUT/results.json`` (``qpg score`` of every system against ``OUT/gt``); ``SCORE_OPTS``
    passes options to ``qpg score``; ``eval-outputs`` makes the outputs without scoring.
    """
    out = Path(plan.out_dir)
    plan_arg = _make_arg(str(plan.path))
    outputs: list[str] = []
    rules: list[str] = []
    for system in plan.systems:
        for take in plan.takes:
            target = _make_path(str(plan.output(system, take.stem)))
            prereqs = " ".join(_make_path(p) for p in take_prerequisites(plan, system, take))
            outputs.append(target)
            rules += [
                f"{target}: {prereqs}",
                f"\t$(QPG) eval-take {plan_arg} {system} {_make_arg(take.stem)}",
                "",
            ]
    dirs = " ".join(_make_arg(str(out / s)) for s in plan.systems)
    lines = [
        f"# Written by qpg {__version__} eval-plan: {len(plan.takes)} {plan.split} takes of "
        f"{plan.database}, systems {' '.join(plan.systems)}.",
        "# Do not edit: qpg eval-plan rewrites it whenever the plan changes.",
        "QPG ?= qpg",
        "SCORE_OPTS ?=",
        "",
        ".DELETE_ON_ERROR:",
        ".PHONY: eval-outputs",
        "",
        "EVAL_OUTPUTS := \\",
        *(f"\t{o} \\" for o in outputs),
        "",
        f"{_make_path(str(out / 'results.json'))}: $(EVAL_OUTPUTS) {_make_path(str(plan.path))}",
        f"\t$(QPG) score {_make_arg(str(out / 'gt'))} {dirs} --plan {plan_arg} "
        f"-o {_make_arg(str(out))} $(SCORE_OPTS)",
        "",
        "eval-outputs: $(EVAL_OUTPUTS)",
        "",
        *rules,
    ]
    return "\n".join(lines)


def write_plan(plan: EvalPlan) -> tuple[Path, Path]:
    """Write ``OUT/plan.json`` and ``OUT/eval.mk``, each only if its content changed.

    Returns
    -------
    plan_path, makefile_path : Path
    """
    check_outputs({"plan": plan.path, "makefile": plan.makefile}, _plan_inputs(plan))
    check_writable(plan.path)
    text = json.dumps(plan.to_json(), indent=1, sort_keys=True) + "\n"
    makefile = format_makefile(plan)
    _write_if_changed(plan.path, text)
    _write_if_changed(plan.makefile, makefile)
    return plan.path, plan.makefile


# --------------------------------------------------------------------------------------------
# running the systems


def _check_fingerprint(plan: EvalPlan, database: GestureDatabase) -> None:
    if database.fingerprint != plan.fingerprint:
        raise DatabaseError(
            f"has fingerprint {database.fingerprint}, the plan was made for {plan.fingerprint}",
            path=plan.database,
            hint=f"run qpg eval-plan again (it rewrites {plan.path})",
        )


def _open_plan_database(plan: EvalPlan) -> GestureDatabase:
    database = open_database(plan.database)
    try:
        _check_fingerprint(plan, database)
    except DatabaseError:
        database.close()
        raise
    return database


def _crop_rows(motion: BvhMotion, take: PlanTake, *, path: str) -> BvhMotion:
    """The rows of a corpus BVH that make the take's 60 fps frames ``start .. start + n``."""
    src = motion_fps(motion)
    ratio = src / FEATURE_FPS
    step = round(ratio)
    if step >= 1 and abs(ratio - step) < 1e-6:
        # Integer ratio: the features keep rows 0, r, 2r, ...; keep the same rows here.
        first, stop = take.start_frame * step, (take.start_frame + take.n_frames) * step
    else:
        first = int(round(take.start_frame * ratio))
        stop = first + int(math.ceil(take.n_frames * ratio - 1e-9))
    if stop > motion.num_frames:
        raise InputError(
            f"has {motion.num_frames} frames at {src:g} fps, the database used {stop}",
            path=path,
            hint="the corpus changed since the database was built: rebuild it",
        )
    return motion.with_values(motion.values[first:stop])


def _take_words(take: PlanTake, duration: float):
    """The take's transcript moved to the take's time frame and clipped, or None."""
    from .transcript import read_transcript, words_within

    if take.transcript is None:
        return None
    transcript = read_transcript(take.transcript)
    if not transcript.timed:
        return transcript if take.start_frame == 0 else None
    words = words_within(transcript.words, start=take.start_frame / FEATURE_FPS, duration=duration)
    return replace(transcript, words=tuple(words)) if words else None


def _write_float_wav(path: Path, samples: np.ndarray, *, sr: int) -> None:
    """A mono 32-bit float WAV, written atomically.

    Float samples make :func:`~qpg_cli.audio.load_audio` give back exactly these values whatever
    the source format was. Written by hand because libsndfile adds a PEAK chunk with the time of
    writing, and the same take must give the same bytes.
    """
    data = np.ascontiguousarray(samples, dtype="<f4").tobytes()
    n = len(samples)
    # fmt: IEEE float (3), 1 channel, rate, byte rate, block align 4, 32 bits, cbSize 0
    fmt = struct.pack("<HHIIHHH", 3, 1, sr, 4 * sr, 4, 32, 0)
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt
    body += b"fact" + struct.pack("<II", 4, n) + b"data" + struct.pack("<I", len(data)) + data
    with atomic_path(path) as tmp:
        tmp.write_bytes(b"RIFF" + struct.pack("<I", len(body)) + body)


def _run_gt(plan: EvalPlan, take: PlanTake, out: Path) -> None:
    """The reference: the corpus motion, audio and words of the part the database used."""
    from .transcript import write_textgrid

    motion = _crop_rows(read_bvh(take.bvh), take, path=take.bvh)
    wav = load_audio(take.wav, sr=SAMPLE_RATE)
    first = int(round(take.start_frame * SAMPLE_RATE / FEATURE_FPS))
    n = int(round(take.n_frames * SAMPLE_RATE / FEATURE_FPS))
    seg = wav[first : first + n]
    if len(seg) < n:  # the motion is a few frames longer than the audio: pad, as the build does
        seg = np.pad(seg, (0, n - len(seg)))
    duration = n / SAMPLE_RATE
    words = _take_words(take, duration)
    folder = out.parent
    # The BVH goes first and comes back last: until then the take's files count as not made.
    out.unlink(missing_ok=True)
    _write_float_wav(folder / f"{take.stem}.wav", seg, sr=SAMPLE_RATE)
    written = None
    if words is not None and words.timed:
        try:
            written = folder / f"{take.stem}.TextGrid"
            write_textgrid(written, words, xmax=duration)
        except ValueError as exc:  # overlapping words: keep them as a start/end/word table
            log.debug("TextGrid not written (%s), writing a table", exc)
            written = folder / f"{take.stem}.txt"
            with atomic_text(written) as fh:
                for w in words.words:
                    fh.write(f"{w.start!r}\t{w.end!r}\t{w.text}\n")
    elif words is not None:
        written = folder / f"{take.stem}.txt"
        with atomic_text(written) as fh:
            fh.write(words.text + "\n")
    for ext in (".TextGrid", ".txt"):  # a transcript left from an earlier corpus version
        if folder / f"{take.stem}{ext}" != written:
            (folder / f"{take.stem}{ext}").unlink(missing_ok=True)
    write_bvh(out, motion)


def _gt_inputs(plan: EvalPlan, take: PlanTake) -> tuple[Path, Path | None]:
    folder = plan.output("gt", take.stem).parent
    wav = folder / f"{take.stem}.wav"
    if not plan.output("gt", take.stem).is_file() or not wav.is_file():
        raise InputError(
            f"the reference files of take {take.stem} are missing",
            path=folder,
            hint=f"run qpg eval-take {plan.path} gt {take.stem} first",
        )
    for ext in (".TextGrid", ".txt"):
        if (folder / f"{take.stem}{ext}").is_file():
            return wav, folder / f"{take.stem}{ext}"
    return wav, None


def random_codes(
    db: GestureDatabase, *, n_codes: int, rng: np.random.Generator
) -> tuple[np.ndarray, list[int]]:
    """Random database continuations of one matching step each, ``n_codes`` codes in all.

    Parameters
    ----------
    db : GestureDatabase
    n_codes : int
        Codes wanted.
    rng : np.random.Generator

    Returns
    -------
    codes : ndarray, shape (n_codes,), int64
    starts : list of int
        Global code index of each segment's start (:attr:`GestureDatabase.candidates`).
    """
    candidates = db.candidates
    codes = db.codes
    picks = rng.integers(0, len(candidates), size=-(-int(n_codes) // RANDOM_SEGMENT_CODES))
    starts = [int(candidates[i]) for i in picks]
    out = np.concatenate([codes[p : p + RANDOM_SEGMENT_CODES] for p in starts])[:n_codes]
    return out.astype(np.int64), starts


def _run_decoded(plan: EvalPlan, system: str, take: PlanTake, out: Path) -> None:
    from .decode import decode_motion

    wav_path, _ = _gt_inputs(plan, take)
    duration = len(load_audio(wav_path, sr=SAMPLE_RATE)) / SAMPLE_RATE
    with _open_plan_database(plan) as db:
        record = db.takes[take.index]
        if record.stem != take.stem:
            raise DatabaseError(
                f"take {take.index} is {record.stem}, the plan says {take.stem}",
                path=plan.database,
                hint="run qpg eval-plan again",
            )
        trace: dict = {"system": system, "take": take.stem, "database": plan.database}
        if system == "random":
            n_codes = -(-max(1, int(round(duration * FEATURE_FPS))) // FRAMES_PER_CODE)
            # one stream per take, so a take's output does not depend on which others ran
            rng = np.random.default_rng([plan.seed, take.index])
            codes, starts = random_codes(db, n_codes=n_codes, rng=rng)
            takes = db.takes
            trace["seed"] = plan.seed
            trace["segments"] = [
                {
                    "take": takes[int(db.code_take[p])].stem,
                    "take_time": round(int(db.code_position[p]) * FRAMES_PER_CODE / FEATURE_FPS, 4),
                }
                for p in starts
            ]
        else:
            codes = db.take_codes(take.index)
        motion = decode_motion(db, codes, duration=duration)
    write_bvh(out, motion)
    with atomic_text(out.with_suffix(".json")) as fh:
        json.dump(trace, fh, indent=1)
        fh.write("\n")


def run_take(
    plan: EvalPlan | str | os.PathLike[str],
    system: str,
    stem: str,
    *,
    warn: Callable[[str], None] | None = None,
    matcher: Matcher | None = None,
) -> Path:
    """Run one system on one take of a plan (``qpg eval-take``).

    Parameters
    ----------
    plan : EvalPlan or path of its ``plan.json``
    system : str
        One of the plan's systems.
    stem : str
        One of the plan's takes.
    matcher : Matcher, optional
        Open on the plan's database, for the matched systems: its tables and models are then
        loaded once for many takes (:func:`run_plan` does this). The outputs are the same.

    Returns
    -------
    Path
        ``OUT/<system>/<stem>.bvh`` (with ``.json`` trace beside it for the matched and random
        systems, and the take's ``.wav`` and ``.TextGrid`` for ``gt``).
    """
    if not isinstance(plan, EvalPlan):
        plan = read_plan(plan)
    if system not in plan.systems:
        raise InputError(
            f"system {system!r} is not part of the plan",
            path=plan.path,
            hint=f"the plan runs {', '.join(plan.systems)}",
        )
    take = plan.take(stem)
    # an -d folder that holds the corpus (or a plan whose paths meet) must not overwrite inputs
    check_outputs(*_take_files(plan, system, take))
    out = check_writable(plan.output(system, stem))
    if system == "gt":
        _run_gt(plan, take, out)
    elif system in MATCH_SYSTEMS:
        from .match import Matcher

        wav, transcript = _gt_inputs(plan, take)
        own = matcher is None
        if own:
            matcher = Matcher(plan.database)
        try:
            _check_fingerprint(plan, matcher.database)
            matcher.match(
                wav,
                transcript,
                out=out,
                seed=plan.seed,
                trace=out.with_suffix(".json"),
                warn=warn,
                **MATCH_SYSTEMS[system],
            )
        finally:
            if own:
                matcher.close()
    else:
        _run_decoded(plan, system, take, out)
    return out


def _is_stale(target: Path, prerequisites: Sequence[str]) -> bool:
    if not target.is_file():
        return True
    stamp = target.stat().st_mtime_ns
    for p in prerequisites:
        try:
            if Path(p).stat().st_mtime_ns > stamp:
                return True
        except FileNotFoundError:
            return True
    return False


def stale_outputs(plan: EvalPlan) -> list[tuple[str, str]]:
    """The ``(system, stem)`` outputs that are missing or out of date, in run order.

    An output is stale when it is missing, older than one of :func:`take_prerequisites`, or
    made from a take's ``gt`` files that are themselves stale (make's rule).
    """
    out = []
    for system in plan.systems:  # 'gt' first: the others read its files
        for take in plan.takes:
            target = plan.output(system, take.stem)
            upstream = system != "gt" and ("gt", take.stem) in out
            if upstream or _is_stale(target, take_prerequisites(plan, system, take)):
                out.append((system, take.stem))
    return out


def run_plan(
    plan: EvalPlan,
    *,
    progress: Callable[[str, str], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> list[Path]:
    """Run every missing or stale output of a plan, one after the other.

    ``eval.mk`` does the same with ``make -j``; this is the in-process equivalent. Outputs are
    written atomically, so an interrupted run resumes where it stopped.

    Parameters
    ----------
    plan : EvalPlan
        Written to its ``plan.json`` and ``eval.mk`` first (only if they changed).
    progress : callable, optional
        Called as ``progress(system, stem)`` before each run.

    Returns
    -------
    list of Path
        The outputs that were (re)made, in run order (:func:`stale_outputs`).
    """
    write_plan(plan)
    done = []
    matcher = None  # opened at the first matched system: tables and models loaded once
    try:
        for system, stem in stale_outputs(plan):
            if progress is not None:
                progress(system, stem)
            if system in MATCH_SYSTEMS and matcher is None:
                from .match import Matcher  # imports torch: only when a system needs it

                matcher = Matcher(plan.database)
            done.append(run_take(plan, system, stem, warn=warn, matcher=matcher))
    finally:
        if matcher is not None:
            matcher.close()
    return done


# --------------------------------------------------------------------------------------------
# scoring parameters and the FGD feature extractor


@dataclass(frozen=True)
class ScoreParams:
    """Every parameter of the scores (defaults: docs/metrics.md §8), written into the results.

    Attributes
    ----------
    fps : float
        Frame rate every motion is resampled to before any metric (BEAT / QPGesture: 60).
    bones : {"reference", "own"}
        Skeleton of the forward kinematics. ``"reference"`` (default): a prediction's rotations
        are put on the bone lengths of its reference take, so that the positions compare motion,
        not anatomy (qpg writes every take on the database's one template skeleton, whose bones
        are another speaker's). ``"own"``: each file's own skeleton.
    clip_length, clip_stride : int
        FGD windows ``range(0, T − L, stride)`` in frames (GENEA: L = 60 at 60 fps, stride L/2).
    min_std : float
        Floor of the per-dimension standard deviation (cm) of the FGD z-score. Joints fixed
        relative to the hips (Spine) have none; QPGesture floors its own data at 0.01.
    bin_width, max_speed : float
        Speed histogram bins in cm/s (GENEA 2022: width 1, edges 0…49).
    clip_overflow, per_joint : bool
        Fold speeds above ``max_speed`` into the last bin; per-joint-mean Hellinger.
    sigma, min_speed, trim : float
        BeatAlign tolerance (s), minimum normalised speed of a motion beat, seconds ignored at
        both ends.
    order : int or None
        Half-width of the speed-minimum test in frames (default ``round(7·fps/30)``).
    shifts, min_shift : int, float
        BeatAlign null: number of random circular time shifts per take, and their minimum (s).
    seed : int
        Seed of the null's shifts (take k uses ``seed + k``, the same for every system) and of
        the extractor's training.
    fgd_epochs, fgd_batch, fgd_lr, fgd_latent : int, int, float, int
        Training of the FGD autoencoder (GENEA 2022: 50 epochs, batch 64, lr 5e-4, 32-d).
    fgd_train_stride : int or None
        Window stride of the extractor's training clips (default ``clip_stride``).
    """

    fps: float = float(FEATURE_FPS)
    bones: str = "reference"
    clip_length: int = 60
    clip_stride: int = 30
    min_std: float = 0.01
    bin_width: float = 1.0
    max_speed: float = 49.0
    clip_overflow: bool = False
    per_joint: bool = False
    sigma: float = 0.3
    order: int | None = None
    min_speed: float = 0.1
    trim: float = 2.0
    shifts: int = 20
    min_shift: float = 3.0
    seed: int = 0
    fgd_epochs: int = 50
    fgd_batch: int = 64
    fgd_lr: float = 5e-4
    fgd_latent: int = 32
    fgd_train_stride: int | None = None

    def __post_init__(self) -> None:
        if self.bones not in ("reference", "own"):
            raise InputError(f"unknown bones {self.bones!r}", hint="use reference or own")
        check_seed(self.seed)
        checks = {
            "fps": 1 <= self.fps <= 1000,  # every take is resampled to it: 1e9 would exhaust memory
            "clip_length": self.clip_length >= 12,
            "clip_stride": self.clip_stride >= 1,
            "min_std": self.min_std > 0,
            "bin_width": self.bin_width > 0,
            "max_speed": self.max_speed > 0,
            "sigma": self.sigma > 0,
            "trim": self.trim >= 0,
            "shifts": self.shifts >= 2,
            "min_shift": self.min_shift > 0,
            "fgd_epochs": self.fgd_epochs >= 1,
            "fgd_batch": self.fgd_batch >= 2,
            "fgd_lr": self.fgd_lr > 0,
            "fgd_latent": self.fgd_latent >= 1,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if self.order is not None and self.order < 1:
            bad.append("order")
        if self.fgd_train_stride is not None and self.fgd_train_stride < 1:
            bad.append("fgd_train_stride")
        if bad:
            values = ", ".join(f"{k} = {getattr(self, k)}" for k in bad)
            raise InputError(
                f"invalid score parameter(s): {values}",
                hint="fps 1 to 1000, clip length ≥ 12 frames, at least 2 shifts, positive sizes",
            )

    def extractor_params(self) -> dict:
        """What the FGD extractor depends on: a stored extractor is reused only if equal."""
        return {
            "joints": list(UPPER_BODY_JOINTS),
            "fps": self.fps,
            "clip_length": self.clip_length,
            "train_stride": self.fgd_train_stride or self.clip_stride,
            "min_std": self.min_std,
            "epochs": self.fgd_epochs,
            "batch_size": self.fgd_batch,
            "lr": self.fgd_lr,
            "latent": self.fgd_latent,
            "seed": self.seed,
        }


@dataclass
class FgdExtractor:
    """The FGD feature space: a trained motion autoencoder and its z-score statistics.

    Attributes
    ----------
    model : MotionAE
    mean, std : ndarray, shape (3·J,)
        z-score of the clips (training motion, ``std`` floored at ``min_std``).
    mean_speed : ndarray, shape (J,)
        Per-joint mean speed of the training motion (cm/s), BeatAlign's normaliser.
    params : dict
        :meth:`ScoreParams.extractor_params` it was trained with.
    fingerprint : str
        Of its training data (the database fingerprint, or a hash of the reference motion).
    source : str
        Its training data in words.
    n_clips : int
        Training clips.
    loss : float
        Final training loss.
    """

    model: object
    mean: np.ndarray
    std: np.ndarray
    mean_speed: np.ndarray
    params: dict
    fingerprint: str
    source: str
    n_clips: int
    loss: float

    def embed(self, clips: np.ndarray) -> np.ndarray:
        """Features ``(N, latent)`` of z-scored flattened clips ``(N, L·D)``."""
        from .models.motion_ae import embed_windows

        length = int(self.params["clip_length"])
        return embed_windows(self.model, clips.reshape(len(clips), length, -1))


def train_extractor(
    positions: Sequence[np.ndarray],
    *,
    params: ScoreParams,
    fingerprint: str,
    source: str,
) -> FgdExtractor:
    """Train the FGD autoencoder on ground-truth motion (GENEA 2022 recipe, fixed seed).

    Parameters
    ----------
    positions : sequence of ndarray, each (T_i, J, 3)
        Training motion in cm at ``params.fps``.
    params : ScoreParams
    fingerprint, source : str
        Recorded with the extractor (see :class:`FgdExtractor`).

    Returns
    -------
    FgdExtractor
    """
    import torch

    from .models.motion_ae import train_motion_ae

    p = params.extractor_params()
    mean, std = pose_stats(positions, min_std=params.min_std)
    clips = clip_windows(
        positions, length=params.clip_length, stride=p["train_stride"], mean=mean, std=std
    )
    if len(clips) < 2:
        raise InputError(
            f"the FGD extractor's training motion gives {len(clips)} clip(s) of "
            f"{params.clip_length} frames; it needs at least 2",
            hint="use more training motion or a shorter --clip-length",
        )
    threads = torch.get_num_threads()
    # One thread: the result must not depend on the machine's core count, and this small
    # network trains about as fast on one (flush-to-zero avoids slow denormal arithmetic).
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    try:
        model, history = train_motion_ae(
            clips.reshape(len(clips), params.clip_length, -1).astype(np.float32),
            epochs=params.fgd_epochs,
            batch_size=params.fgd_batch,
            lr=params.fgd_lr,
            seed=params.seed,
            latent=params.fgd_latent,
        )
    finally:
        torch.set_num_threads(threads)
    return FgdExtractor(
        model=model,
        mean=mean,
        std=std,
        mean_speed=joint_mean_speed(positions, fps=params.fps),
        params=p,
        fingerprint=fingerprint,
        source=source,
        n_clips=len(clips),
        loss=float(history["loss"][-1]),
    )


def save_extractor(path: str | os.PathLike[str], extractor: FgdExtractor) -> Path:
    """Write an extractor as plain HDF5 arrays (weights included; nothing pickled), atomically."""
    from .models.weights import save_module

    path = check_writable(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w", track_order=True) as h5:
        h5.attrs["format"] = EXTRACTOR_FORMAT
        h5.attrs["format_version"] = _FORMAT_VERSION
        h5.attrs["qpg_version"] = __version__
        h5.attrs["params"] = json.dumps(extractor.params, sort_keys=True)
        h5.attrs["fingerprint"] = extractor.fingerprint
        h5.attrs["source"] = extractor.source
        h5.attrs["n_clips"] = int(extractor.n_clips)
        h5.attrs["loss"] = float(extractor.loss)
        for name in ("mean", "std", "mean_speed"):
            h5.create_dataset(name, data=np.asarray(getattr(extractor, name)), track_times=False)
        save_module(h5.create_group("model"), extractor.model, config=extractor.model.config)
    return path


def load_extractor(path: str | os.PathLike[str]) -> FgdExtractor:
    """Read an extractor written by :func:`save_extractor`.

    Raises
    ------
    InputError
        If the file is not an extractor (or is damaged).
    """
    from .models.motion_ae import MotionAE
    from .models.weights import load_module

    path = Path(path)
    try:
        h5 = h5py.File(path, "r")
    except OSError:
        raise InputError(
            "cannot be opened as an FGD extractor (HDF5)", path=path, hint="delete it to retrain"
        ) from None
    with h5:
        if h5.attrs.get("format") != EXTRACTOR_FORMAT:
            raise InputError("is not an FGD extractor", path=path, hint="delete it to retrain")
        try:
            model = load_module(h5["model"], MotionAE)
            return FgdExtractor(
                model=model,
                mean=h5["mean"][()].astype(np.float64),
                std=h5["std"][()].astype(np.float64),
                mean_speed=h5["mean_speed"][()].astype(np.float64),
                params=json.loads(h5.attrs["params"]),
                fingerprint=str(h5.attrs["fingerprint"]),
                source=str(h5.attrs["source"]),
                n_clips=int(h5.attrs["n_clips"]),
                loss=float(h5.attrs["loss"]),
            )
        except (KeyError, ValueError, DatabaseError) as exc:
            raise InputError(
                f"is a damaged FGD extractor ({exc})", path=path, hint="delete it to retrain"
            ) from None


# --------------------------------------------------------------------------------------------
# reading motion


def _chain(skeleton: Skeleton, name: str) -> list[str]:
    names = skeleton.names
    j = names.index(name)
    out = []
    while j >= 0:
        out.append(names[j])
        j = skeleton.joints[j].parent
    return out


def skeleton_difference(reference: Skeleton, other: Skeleton) -> str | None:
    """How ``other`` differs from ``reference`` on the scored joints, or None if it does not.

    Joint names and the chain of parents from each of the 15 upper-body joints up to the root
    must agree; offsets (bone lengths) and the rest of the hierarchy may differ.
    """
    names = set(other.names)
    missing = [n for n in UPPER_BODY_JOINTS if n not in names]
    if missing:
        return f"lacks joint(s) {', '.join(missing)}"
    for name in UPPER_BODY_JOINTS:
        mine, theirs = _chain(other, name), _chain(reference, name)
        if mine != theirs:
            return (
                f"joint {name} hangs below {' > '.join(mine[1:]) or 'nothing'} here, below "
                f"{' > '.join(theirs[1:]) or 'nothing'} in the reference"
            )
    return None


def _with_bones(motion: BvhMotion, reference: Skeleton) -> tuple[BvhMotion, float]:
    """The motion on the reference's bone offsets; also the largest bone direction change (°)."""
    ref = {j.name: j for j in reference.joints}
    chain_joints = {n for name in UPPER_BODY_JOINTS for n in _chain(reference, name)}
    joints = []
    worst = 0.0
    for j in motion.skeleton.joints:
        if j.name in chain_joints and j.name in ref:
            a, b = np.asarray(j.offset), np.asarray(ref[j.name].offset)
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na > 1e-6 and nb > 1e-6:
                cos = float(np.clip(a @ b / (na * nb), -1.0, 1.0))
                worst = max(worst, math.degrees(math.acos(cos)))
            j = replace(j, offset=ref[j.name].offset)
        joints.append(j)
    return replace(motion, skeleton=Skeleton(tuple(joints))), worst


@dataclass
class _Motion:
    positions: np.ndarray  # (T, 15, 3) at params.fps
    skeleton: Skeleton
    bone_turn: float = 0.0  # largest bone direction change when put on the reference bones


def _read_motion(path: Path, *, fps: float) -> tuple[BvhMotion, np.ndarray]:
    motion = read_bvh(path)
    return motion, joint_positions(motion, fps=fps, path=path)


def _bvh_files(folder: Path, *, what: str) -> dict[str, Path]:
    if not folder.is_dir():
        raise InputError(f"{what} is not a folder", path=folder, hint="give a folder of .bvh files")
    files = {p.stem: p for p in sorted(folder.glob("*.bvh")) if p.is_file()}
    if not files:
        raise InputError(f"{what} holds no .bvh file", path=folder)
    return files


def _load_reference(files: dict[str, Path], *, fps: float) -> dict[str, _Motion]:
    out = {}
    for stem, path in files.items():
        motion, pos = _read_motion(path, fps=fps)
        if pos.shape[0] < 4:
            raise InputError(f"has {pos.shape[0]} frames at {fps:g} fps, too short", path=path)
        out[stem] = _Motion(pos, motion.skeleton)
    return out


def _load_system(
    folder: Path, reference: dict[str, _Motion], ref_files: dict[str, Path], params: ScoreParams
) -> dict[str, _Motion]:
    files = _bvh_files(folder, what="prediction folder")
    missing = [s for s in reference if s not in files]
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        )
        raise InputError(
            f"lacks {len(missing)} of the reference's {len(reference)} takes: {shown}",
            path=folder,
            hint="run the system on every take of the reference folder (same file names)",
        )
    extra = [s for s in files if s not in reference]
    if extra:
        log.warning(
            "%s: %d file(s) not in the reference are ignored: %s",
            folder,
            len(extra),
            ", ".join(extra[:5]),
        )
    out = {}
    for stem, ref in reference.items():
        path = files[stem]
        motion = read_bvh(path)
        diff = skeleton_difference(ref.skeleton, motion.skeleton)
        if diff is not None:
            raise InputError(
                f"has another skeleton than the reference {ref_files[stem]}: {diff}",
                path=path,
                hint="score motion of the reference's skeleton (same joint names and hierarchy)",
            )
        turn = 0.0
        if params.bones == "reference":
            motion, turn = _with_bones(motion, ref.skeleton)
        pos = joint_positions(motion, fps=params.fps, path=path)
        if pos.shape[0] < 4:
            raise InputError(
                f"has {pos.shape[0]} frames at {params.fps:g} fps, too short", path=path
            )
        out[stem] = _Motion(pos, motion.skeleton, turn)
    return out


def _train_positions(plan: EvalPlan, *, fps: float) -> list[np.ndarray]:
    """The database's training motion: each training take's BVH, the part the database used."""
    jobs = [(t, fps) for t in plan.train]
    if len(jobs) > 4 and (os.cpu_count() or 1) > 1:
        with ProcessPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
            return list(pool.map(_train_take_positions, jobs))
    return [_train_take_positions(j) for j in jobs]


def _train_take_positions(job: tuple[PlanTake, float]) -> np.ndarray:
    take, fps = job
    motion = _crop_rows(read_bvh(take.bvh), take, path=take.bvh)
    return joint_positions(motion, fps=fps, path=take.bvh)


def _positions_hash(positions: Iterable[np.ndarray]) -> str:
    h = hashlib.sha256()
    for p in positions:
        h.update(np.ascontiguousarray(p, dtype=np.float64).tobytes())
    return "reference:" + h.hexdigest()[:16]


def _get_extractor(
    path: Path | None,
    *,
    params: ScoreParams,
    plan: EvalPlan | None,
    reference: dict[str, _Motion],
) -> FgdExtractor:
    wanted = params.extractor_params()
    if plan is not None:
        fingerprint = plan.fingerprint
        source = f"the {len(plan.train)} training takes of {Path(plan.database).name}"
    else:
        fingerprint = _positions_hash(m.positions for m in reference.values())
        source = "the reference folder itself (no training set given: score with --plan)"
    if path is not None and path.is_file():
        ex = load_extractor(path)
        if ex.params == wanted and ex.fingerprint == fingerprint:
            log.info("FGD extractor %s reused (%s)", path, ex.source)
            return ex
        log.info("FGD extractor %s is for other data or parameters: training a new one", path)
    if plan is not None:
        if not plan.train:
            raise InputError(
                "the database has no training takes to train the FGD extractor on",
                path=plan.path,
            )
        log.info("reading the %d training takes for the FGD extractor", len(plan.train))
        train = _train_positions(plan, fps=params.fps)
    else:
        log.warning("no training set given: the FGD extractor is trained on the reference")
        train = [m.positions for m in reference.values()]
    log.info("training the FGD extractor (%d epochs)", params.fgd_epochs)
    ex = train_extractor(train, params=params, fingerprint=fingerprint, source=source)
    if path is not None:
        save_extractor(path, ex)
    return ex


# --------------------------------------------------------------------------------------------
# scoring


@dataclass
class ScoreResult:
    """The scores of several systems against one reference set.

    Attributes
    ----------
    reference : dict
        ``folder``, ``takes`` (stems), ``frames``, ``seconds``, ``clips`` and BeatAlign audio info.
    systems : dict
        Per system (in the order given) its ``folder`` and metrics; see :func:`score_folders`.
    params : dict
        :class:`ScoreParams` as a dict.
    extractor : dict
        Where the FGD extractor came from and how it was trained.
    histograms : dict
        ``edges`` and, per system and for ``reference``, the speed histogram (for the plots).
    """

    reference: dict
    systems: dict
    params: dict
    extractor: dict
    histograms: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            "qpg_version": __version__,
            "reference": self.reference,
            "parameters": self.params,
            "extractor": self.extractor,
            "systems": self.systems,
            "paper": {
                name: dict(zip(("hellinger", "fgd_feature", "fgd_raw"), v, strict=True))
                for name, v in PAPER_RESULTS.items()
            },
            "warnings": self.warnings,
        }


def _fd(a: np.ndarray, b: np.ndarray) -> float:
    # Identical sets are at distance 0 by definition; the formula would give rounding noise.
    if a.shape == b.shape and np.array_equal(a, b):
        return 0.0
    return frechet_distance(a, b)


def _weighted_mean(values: np.ndarray, weights: np.ndarray) -> float:
    return float(np.sum(values * weights) / np.sum(weights))


class _Reference:
    """Reference-side quantities for one set of per-take lengths (cached across systems)."""

    def __init__(self, positions: list[np.ndarray], ex: FgdExtractor, params: ScoreParams):
        self.clips = clip_windows(
            positions,
            length=params.clip_length,
            stride=params.clip_stride,
            mean=ex.mean,
            std=ex.std,
        )
        self.features = ex.embed(self.clips) if len(self.clips) else np.zeros((0, 1))
        self.hist, self.overflow = speed_histogram(
            positions,
            fps=params.fps,
            bin_width=params.bin_width,
            max_speed=params.max_speed,
            clip_overflow=params.clip_overflow,
            per_joint=params.per_joint,
        )


def _beat_scores(
    onsets: dict[str, np.ndarray],
    positions: dict[str, np.ndarray],
    stems: list[str],
    ex: FgdExtractor,
    params: ScoreParams,
) -> dict:
    """BeatAlign over the takes with audio, its shifted null and the z-score."""
    kw = {
        "sigma": params.sigma,
        "order": params.order,
        "min_speed": params.min_speed,
        "mean_speed": ex.mean_speed,
        "trim": params.trim,
    }
    raw, null, weights, used = [], [], [], []
    for k, stem in enumerate(stems):
        if stem not in onsets:
            continue
        pos = positions[stem]
        if pos.shape[0] / params.fps < 2 * params.min_shift + 1.0 / params.fps:
            continue  # no admissible shift: left out of both the value and its null
        value = beat_align(onsets[stem], pos, fps=params.fps, **kw)
        if not math.isfinite(value):
            continue  # no audio onset inside the trimmed window
        _, _, shifted = beat_align_null(
            onsets[stem],
            pos,
            fps=params.fps,
            shifts=params.shifts,
            min_shift=params.min_shift,
            seed=params.seed + k,
            **kw,
        )
        raw.append(value)
        null.append(shifted)
        weights.append(pos.shape[0])
        used.append(stem)
    if not raw:
        return {"value": None, "null_mean": None, "null_std": None, "z": None, "takes": 0}
    w = np.asarray(weights, dtype=np.float64)
    value = _weighted_mean(np.asarray(raw), w)
    # The null of the duration-weighted mean: shift s of every take averaged alike.
    shifted = np.stack(null)  # (takes, shifts); nan where a shift left no onset
    per_shift = np.array(
        [
            _weighted_mean(shifted[ok, s], w[ok])
            for s in range(shifted.shape[1])
            if (ok := np.isfinite(shifted[:, s])).any()
        ]
    )
    mean = float(per_shift.mean())
    std = float(per_shift.std(ddof=1)) if len(per_shift) > 1 else float("nan")
    z = beat_align_z(value, mean, std)
    return {
        "value": value,
        "null_mean": mean,
        "null_std": std if math.isfinite(std) else None,
        "z": z if math.isfinite(z) else None,
        "takes": len(used),
    }


def _audio_onsets(
    stems: list[str], audio_dir: Path | None, warnings: list[str]
) -> dict[str, np.ndarray]:
    if audio_dir is None:
        return {}
    if not audio_dir.is_dir():
        raise InputError("audio folder not found", path=audio_dir)
    out = {}
    missing = []
    for stem in stems:
        path = audio_dir / f"{stem}.wav"
        if not path.is_file():
            missing.append(stem)
            continue
        out[stem] = audio_onsets(load_audio(path, sr=SAMPLE_RATE), sr=SAMPLE_RATE)
    if missing:
        msg = (
            f"{audio_dir}: no .wav for {len(missing)} of {len(stems)} takes "
            f"({', '.join(missing[:3])}{', …' if len(missing) > 3 else ''}): "
            "BeatAlign leaves them out"
        )
        log.warning(msg)
        warnings.append(msg)
    return out


def _system_names(pred_dirs: Sequence[Path], names: Sequence[str] | None = None) -> list[str]:
    """The systems' names: given, else the folder names (a repeated one is the whole path)."""
    names = list(names) if names is not None else [p.name or str(p) for p in pred_dirs]
    if len(names) != len(pred_dirs):
        raise ValueError("one name per prediction folder")
    seen: dict[str, int] = {}
    for i, n in enumerate(names):
        if n in seen:
            names[i] = str(pred_dirs[i])
        seen[n] = i
    return names


def score_folders(
    gt_dir: str | os.PathLike[str],
    pred_dirs: Sequence[str | os.PathLike[str]],
    *,
    audio_dir: str | os.PathLike[str] | None = None,
    plan: EvalPlan | None = None,
    extractor: str | os.PathLike[str] | None = None,
    params: ScoreParams | None = None,
    names: Sequence[str] | None = None,
) -> ScoreResult:
    """Score folders of BVH against a reference folder (``qpg score``).

    Every ``<stem>.bvh`` of ``gt_dir`` is a reference take; each prediction folder must hold a
    BVH of the same name and skeleton (joint names and hierarchy of the 15 upper-body joints) for
    each. Positions come from forward kinematics at ``params.fps`` (other frame rates are
    resampled); each prediction is trimmed to its reference's length (and the reference to the
    prediction's, if that is shorter, which is reported), so both sides use the same windows.

    Parameters
    ----------
    gt_dir : path
        The reference (ground-truth) folder.
    pred_dirs : sequence of path
        One folder per system; the folder name is the system's name.
    audio_dir : path, optional
        ``<stem>.wav`` speech of each take, for BeatAlign; default ``gt_dir`` when it holds any
        ``.wav``. Without audio the BeatAlign columns are empty.
    plan : EvalPlan, optional
        The evaluation plan: the FGD extractor is then trained on the database's training takes.
        Without it, it is trained on the reference motion itself (and says so).
    extractor : path, optional
        HDF5 file of the extractor: reused when its training data and parameters match, else
        (re)trained and written there.
    params : ScoreParams, optional
    names : sequence of str, optional
        System names instead of the folder names.

    Returns
    -------
    ScoreResult
        Per system: ``hellinger``, ``fgd_feature``, ``fgd_raw`` (with ``clips``, the N of both
        sets), ``speed_overflow`` (fraction of speeds above the top bin), ``beat_align``
        (``value``, ``null_mean``, ``null_std``, ``z``, ``takes``), ``l1_diversity`` (cm),
        ``jerk`` and ``acceleration`` (mean and std over takes, cm/s³ and cm/s²), and the
        trimmed frames.

    Raises
    ------
    InputError
        For a missing or empty folder, a prediction folder missing takes (named), a file of
        another skeleton (saying how it differs), or motion too short for one FGD clip.
    """
    params = params or ScoreParams()
    gt_dir = Path(gt_dir)
    pred_dirs = [Path(p) for p in pred_dirs]
    if not pred_dirs:
        raise InputError("no prediction folder to score", hint="give GT_DIR PRED_DIR...")
    names = _system_names(pred_dirs, names)
    warnings: list[str] = []

    ref_files = _bvh_files(gt_dir, what="reference folder")
    reference = _load_reference(ref_files, fps=params.fps)
    stems = list(reference)
    systems = {
        name: _load_system(d, reference, ref_files, params)
        for name, d in zip(names, pred_dirs, strict=True)
    }
    if audio_dir is None and any(gt_dir.glob("*.wav")):
        audio_dir = gt_dir
    onsets = _audio_onsets(stems, Path(audio_dir) if audio_dir is not None else None, warnings)

    ex = _get_extractor(
        Path(extractor) if extractor is not None else None,
        params=params,
        plan=plan,
        reference=reference,
    )
    cache: dict[tuple[int, ...], _Reference] = {}
    results: dict[str, dict] = {}
    histograms: dict[str, list] = {}
    for name, folder in zip(names, pred_dirs, strict=True):
        motion = systems[name]
        lengths = tuple(
            min(reference[s].positions.shape[0], motion[s].positions.shape[0]) for s in stems
        )
        short = [
            s for s, n in zip(stems, lengths, strict=True) if n < reference[s].positions.shape[0]
        ]
        if short:
            worst = max(
                reference[s].positions.shape[0] - motion[s].positions.shape[0] for s in short
            )
            msg = (
                f"{name}: {len(short)} take(s) shorter than the reference (by up to {worst} "
                "frames): the reference is cut to match on those"
            )
            log.warning(msg)
            warnings.append(msg)
        turned = max(m.bone_turn for m in motion.values())
        if turned > 30.0:
            msg = (
                f"{name}: a bone points {turned:.0f}° away from the reference's; with --bones "
                "reference its rotations are read on the reference's rest pose"
            )
            log.warning(msg)
            warnings.append(msg)
        if lengths not in cache:
            cache[lengths] = _Reference(
                [reference[s].positions[:n] for s, n in zip(stems, lengths, strict=True)],
                ex,
                params,
            )
        ref = cache[lengths]
        if len(ref.clips) < 2:
            raise InputError(
                f"the reference gives {len(ref.clips)} clip(s) of {params.clip_length} frames; "
                "FGD needs at least 2",
                path=gt_dir,
                hint="score more or longer takes, or lower --clip-length",
            )
        pos = [motion[s].positions[:n] for s, n in zip(stems, lengths, strict=True)]
        clips = clip_windows(
            pos, length=params.clip_length, stride=params.clip_stride, mean=ex.mean, std=ex.std
        )
        hist, overflow = speed_histogram(
            pos,
            fps=params.fps,
            bin_width=params.bin_width,
            max_speed=params.max_speed,
            clip_overflow=params.clip_overflow,
            per_joint=params.per_joint,
        )
        same_hist = np.array_equal(hist, ref.hist)
        jerks = np.array([jerk_and_acceleration(p, fps=params.fps) for p in pos])
        results[name] = {
            "folder": str(folder),
            "takes": len(stems),
            "frames": int(sum(lengths)),
            "clips": len(clips),
            "hellinger": 0.0 if same_hist else hellinger_distance(hist, ref.hist),
            "fgd_feature": _fd(ex.embed(clips), ref.features),
            "fgd_raw": _fd(clips, ref.clips),
            "speed_overflow": overflow,
            "beat_align": _beat_scores(
                onsets, dict(zip(stems, pos, strict=True)), stems, ex, params
            ),
            "l1_diversity": l1_diversity(pos),
            "jerk": {"mean": float(jerks[:, 0].mean()), "std": float(jerks[:, 0].std())},
            "acceleration": {"mean": float(jerks[:, 1].mean()), "std": float(jerks[:, 1].std())},
            "frames_dropped": int(
                sum(motion[s].positions.shape[0] - n for s, n in zip(stems, lengths, strict=True))
            ),
            "reference_frames_cut": int(
                sum(
                    reference[s].positions.shape[0] - n for s, n in zip(stems, lengths, strict=True)
                )
            ),
        }
        histograms[name] = np.asarray(hist).tolist()
    full = tuple(reference[s].positions.shape[0] for s in stems)
    if full not in cache:
        cache[full] = _Reference([reference[s].positions for s in stems], ex, params)
    ref_all = cache[full]
    histograms["reference"] = np.asarray(ref_all.hist).tolist()
    n_bins = ref_all.hist.shape[-1]
    histograms["edges"] = (np.arange(n_bins + 1) * params.bin_width).tolist()
    ref_info = {
        "folder": str(gt_dir),
        "takes": stems,
        "frames": int(sum(full)),
        "seconds": round(sum(full) / params.fps, 3),
        "clips": len(ref_all.clips),
        "speed_overflow": ref_all.overflow,
        "audio_folder": None if audio_dir is None else str(audio_dir),
        "takes_with_audio": len(onsets),
        "audio_onsets": int(sum(len(v) for v in onsets.values())),
    }
    ex_info = {
        "file": None if extractor is None else str(extractor),
        "source": ex.source,
        "fingerprint": ex.fingerprint,
        "training_clips": ex.n_clips,
        "final_loss": ex.loss,
        **{k: ex.params[k] for k in sorted(ex.params) if k != "joints"},
    }
    return ScoreResult(
        reference=ref_info,
        systems=results,
        params=asdict(params),
        extractor=ex_info,
        histograms=histograms,
        warnings=warnings,
    )


# --------------------------------------------------------------------------------------------
# output

_COLUMNS = (
    ("system", "<"),
    ("Hellinger↓", ">"),
    ("FGD feature↓", ">"),
    ("FGD raw↓", ">"),
    ("BeatAlign↑", ">"),
    ("null (mean±std)", ">"),
    ("z↑", ">"),
    ("L1div", ">"),
    ("jerk cm/s³", ">"),
    ("acc cm/s²", ">"),
)


def _num(x: float | None, digits: int) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    # rounding noise of the Fréchet formula must not print as -0.000
    return f"{max(x, 0.0) if abs(x) < 10 ** -(digits + 1) else x:.{digits}f}"


def _row(name: str, s: dict) -> list[str]:
    ba = s["beat_align"]
    null = (
        "–" if ba["null_mean"] is None else f"{_num(ba['null_mean'], 3)}±{_num(ba['null_std'], 3)}"
    )
    return [
        name,
        _num(s["hellinger"], 3),
        _num(s["fgd_feature"], 3),
        _num(s["fgd_raw"], 3),
        _num(ba["value"], 3),
        null,
        _num(ba["z"], 1),
        _num(s["l1_diversity"], 1),
        f"{_num(s['jerk']['mean'], 0)}±{_num(s['jerk']['std'], 0)}",
        f"{_num(s['acceleration']['mean'], 1)}±{_num(s['acceleration']['std'], 1)}",
    ]


def _caption(result: ScoreResult) -> str:
    r = result.reference
    p = result.params
    return (
        f"{len(r['takes'])} reference takes ({r['seconds'] / 60:.1f} min, {r['clips']} clips of "
        f"{p['clip_length']} frames at {p['fps']:g} fps, stride {p['clip_stride']}); FGD "
        f"extractor trained on {result.extractor['source']}"
    )


def _layout(rows: list[list[str]], aligns: Sequence[str]) -> list[str]:
    """Rows of cells as aligned text columns, the first row a header underlined with dashes."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(aligns))]
    lines = []
    for k, r in enumerate(rows):
        cells = [f"{v:{align}{w}}" for v, align, w in zip(r, aligns, widths, strict=True)]
        lines.append("  ".join(cells).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return lines


def format_table(result: ScoreResult) -> list[str]:
    """The terminal table, in the paper's layout (Hellinger, FGD feature, FGD raw) and more."""
    rows = [[c for c, _ in _COLUMNS]] + [_row(n, s) for n, s in result.systems.items()]
    return [_caption(result), *_layout(rows, [a for _, a in _COLUMNS])]


def format_markdown(result: ScoreResult) -> list[str]:
    """``results.md``: the table, the parameters and the paper's numbers beside it."""
    head = [c for c, _ in _COLUMNS]
    lines = [
        "# Objective evaluation",
        "",
        _caption(result) + ".",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join(":--" if a == "<" else "--:" for _, a in _COLUMNS) + "|",
    ]
    lines += ["| " + " | ".join(_row(n, s)) + " |" for n, s in result.systems.items()]
    lines += [
        "",
        "Hellinger distance average of the joint-speed histograms and FGD on feature and raw data "
        "space are the paper's three columns (lower is better; the reference scores 0). "
        "BeatAlign is the mean over audio onsets of exp(−d²/2σ²) to the nearest motion beat; "
        "its null is the same motion shifted in time (circularly, by at least "
        f"{result.params['min_shift']:g} s, {result.params['shifts']} shifts), and z says how "
        "many null standard deviations the value lies above it. L1div: mean L1 distance of a "
        "pose to its take's mean pose (cm). Jerk and acceleration: mean ± std over takes.",
        "",
        "## The paper's numbers (BEAT, for comparison)",
        "",
        "Other data, other FGD extractor and another number of clips: compare rankings, not "
        "values.",
        "",
        "| method | Hellinger↓ | FGD feature↓ | FGD raw↓ |",
        "|:--|--:|--:|--:|",
    ]
    lines += [
        f"| {name} | {h:.3f} | {f:.3f} | {r:.3f} |" for name, (h, f, r) in PAPER_RESULTS.items()
    ]
    lines += ["", "## Parameters", "", "```json"]
    lines += json.dumps(result.params, indent=1, sort_keys=True).splitlines()
    lines += ["```", ""]
    if result.warnings:
        lines += ["## Warnings", "", *(f"- {w}" for w in result.warnings), ""]
    return lines


def _plot_histograms(result: ScoreResult, out_dir: Path) -> list[Path]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("matplotlib is not installed: no histogram plots (pip install 'qpg[render]')")
        return []
    edges = np.asarray(result.histograms["edges"])
    ref = np.asarray(result.histograms["reference"])
    if ref.ndim == 2:  # per-joint histograms: plot their mean
        ref = ref.mean(axis=0)
    written = []
    for name, s in result.systems.items():
        hist = np.asarray(result.histograms[name])
        if hist.ndim == 2:
            hist = hist.mean(axis=0)
        fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=100)
        ax.stairs(ref, edges, label="ground truth", color="black", linewidth=1.5)
        ax.stairs(hist, edges, label=name, color="tab:orange", fill=True, alpha=0.5)
        ax.set_yscale("log")  # slow joints fill the first bins; the tail is where systems differ
        ax.set_xlabel("joint speed (cm/s)")
        ax.set_ylabel("fraction of frames × joints")
        ax.set_title(f"{name}: Hellinger distance {_num(s['hellinger'], 3)}")
        ax.legend()
        fig.tight_layout()
        path = out_dir / f"speed_{_safe_name(name)}.png"
        with atomic_path(path) as tmp:
            # no software/date metadata: the same scores give the same bytes
            fig.savefig(tmp, format="png", metadata={"Software": None})
        plt.close(fig)
        written.append(path)
    return written


def _safe_name(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


_RESULT_FILES = ("results.json", "results.md", "results.txt")


def _check_score_files(
    out_dir: Path,
    names: Sequence[str],
    *,
    gt_dir: str | os.PathLike[str],
    pred_dirs: Sequence[str | os.PathLike[str]],
    audio_dir: str | os.PathLike[str] | None,
    plan: str | os.PathLike[str] | None = None,
    extractor: str | os.PathLike[str] | None = None,
) -> None:
    """Refuse results, plots or an extractor that would overwrite a scored file or each other."""
    outputs: list = [("-o", out_dir / n) for n in _RESULT_FILES]
    outputs += [("-o", out_dir / f"speed_{_safe_name(n)}.png") for n in names]
    outputs.append(("--extractor", extractor))  # also read, when it matches: not an input here
    audio = Path(audio_dir if audio_dir is not None else gt_dir)
    inputs: list = [("GT_DIR", p) for p in sorted(Path(gt_dir).glob("*.bvh"))]
    inputs += [("PRED_DIR", p) for d in pred_dirs for p in sorted(Path(d).glob("*.bvh"))]
    inputs += [("--audio-dir", p) for p in sorted(audio.glob("*.wav"))]
    inputs.append(("--plan", plan))
    check_outputs(outputs, inputs)


def _relative(path: str | None, base: Path) -> str | None:
    if path is None:
        return None
    return os.path.relpath(Path(path).resolve(), base.resolve())


def write_results(result: ScoreResult, out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write ``results.json``, ``results.md``, ``results.txt`` (the terminal table) and
    ``speed_<system>.png`` into ``out_dir``. Paths inside ``results.json`` are relative to it.

    Returns
    -------
    list of Path
        The files written.
    """
    out_dir = Path(out_dir)
    systems = result.systems.values()
    _check_score_files(
        out_dir,
        list(result.systems),
        gt_dir=result.reference["folder"],
        pred_dirs=[s["folder"] for s in systems],
        audio_dir=result.reference["audio_folder"],
    )
    check_writable(out_dir / "results.json")
    data = result.to_json()
    data["reference"] = {
        **data["reference"],
        "folder": _relative(data["reference"]["folder"], out_dir),
        "audio_folder": _relative(data["reference"]["audio_folder"], out_dir),
    }
    data["extractor"] = {**data["extractor"], "file": _relative(data["extractor"]["file"], out_dir)}
    data["systems"] = {
        n: {**s, "folder": _relative(s["folder"], out_dir)} for n, s in data["systems"].items()
    }
    written = []
    # plots first, the results last: results.json is make's target, so it marks completion
    written += _plot_histograms(result, out_dir)
    for name, text in (
        ("results.md", "\n".join(format_markdown(result))),
        ("results.txt", "\n".join(format_table(result)) + "\n"),
        ("results.json", json.dumps(data, indent=1, sort_keys=False, allow_nan=False) + "\n"),
    ):
        with atomic_text(out_dir / name) as fh:
            fh.write(text)
        written.append(out_dir / name)
    return written


def evaluate(
    plan: EvalPlan,
    *,
    params: ScoreParams | None = None,
    progress: Callable[[str, str], None] | None = None,
    warn: Callable[[str], None] | None = None,
) -> ScoreResult:
    """Run a whole plan in-process and score it: :func:`run_plan`, then :func:`score_folders`
    of every system against ``OUT/gt``, written by :func:`write_results` into ``OUT``.

    The FGD extractor is ``OUT/fgd_extractor.h5`` (reused when it matches).
    """
    out = Path(plan.out_dir)
    _check_score_files(  # before any run: the results' names are known from the plan
        out,
        list(plan.systems),
        gt_dir=out / "gt",
        pred_dirs=[out / s for s in plan.systems],
        audio_dir=None,
        plan=plan.path,
        extractor=out / "fgd_extractor.h5",
    )
    run_plan(plan, progress=progress, warn=warn)
    result = score_folders(
        out / "gt",
        [out / s for s in plan.systems],
        plan=plan,
        extractor=out / "fgd_extractor.h5",
        params=params,
    )
    write_results(result, out)
    return result


def score_and_write(
    gt_dir: str | os.PathLike[str],
    pred_dirs: Sequence[str | os.PathLike[str]],
    *,
    out_dir: str | os.PathLike[str] | None = None,
    audio_dir: str | os.PathLike[str] | None = None,
    plan: EvalPlan | str | os.PathLike[str] | None = None,
    extractor: str | os.PathLike[str] | None = None,
    params: ScoreParams | None = None,
) -> tuple[ScoreResult, list[Path]]:
    """``qpg score``: :func:`score_folders`, then :func:`write_results`.

    ``out_dir`` defaults to the folder above ``gt_dir`` (``out/demo`` for ``out/demo/gt``), the
    extractor to ``<plan's out_dir or out_dir>/fgd_extractor.h5``.

    Returns
    -------
    result : ScoreResult
    written : list of Path
    """
    plan_file = plan.path if isinstance(plan, EvalPlan) else plan
    if plan is not None and not isinstance(plan, EvalPlan):
        plan = read_plan(plan)
    out = Path(out_dir) if out_dir is not None else Path(gt_dir).resolve().parent
    if extractor is None:
        extractor = (Path(plan.out_dir) if plan is not None else out) / "fgd_extractor.h5"
    _check_score_files(
        out,
        _system_names([Path(p) for p in pred_dirs]),
        gt_dir=gt_dir,
        pred_dirs=pred_dirs,
        audio_dir=audio_dir,
        plan=plan_file,
        extractor=extractor,
    )
    check_writable(out / "results.json")
    result = score_folders(
        gt_dir, pred_dirs, audio_dir=audio_dir, plan=plan, extractor=extractor, params=params
    )
    return result, write_results(result, out)


# ----------------------------------------------------------------------------------------------
# Several runs (e.g. matching seeds) of one evaluation: mean ± std, and who beats whom how often

#: (key, column, direction, digits): direction +1 higher is better, -1 lower, 0 neither.
SUMMARY_METRICS: tuple[tuple[str, str, int, int], ...] = (
    ("hellinger", "Hellinger↓", -1, 3),
    ("fgd_feature", "FGD feature↓", -1, 3),
    ("fgd_raw", "FGD raw↓", -1, 1),
    ("beat_z", "BeatAlign z↑", 1, 1),
    ("l1_diversity", "L1div", 0, 1),
)


def _summary_value(system: dict, key: str) -> float | None:
    value = system["beat_align"]["z"] if key == "beat_z" else system.get(key)
    return None if value is None else float(value)


def summarize_runs(
    results: Sequence[str | os.PathLike[str]], *, system: str = "full", baseline: str = "random"
) -> dict:
    """Mean and standard deviation of every score over several runs of one evaluation.

    A single run's comparison of two systems can flip with the matching seed (the demo corpus'
    test split is two minutes), so ``make demo-eval-seeds`` runs the evaluation with several
    seeds and this says how often ``system`` beats ``baseline`` on each metric.

    Parameters
    ----------
    results : sequence of paths
        ``results.json`` files, or the folders holding them, of runs that differ only in
        their seed: the same reference takes and the same scoring parameters.

    Returns
    -------
    dict
        ``runs`` (the folders), ``systems`` ({name: {metric: {"mean", "std", "values"}}}) and
        ``wins`` ({metric: [runs won, runs compared]} for ``system`` against ``baseline``).

    Raises
    ------
    InputError
        For a missing or unreadable file, or runs of different takes or parameters.
    """
    runs = []
    for item in results:
        path = Path(item)
        path = path / "results.json" if path.is_dir() else path
        try:
            runs.append((path, json.loads(path.read_text())))
        except (OSError, ValueError) as exc:
            raise InputError(
                f"cannot read {path}: {exc}", hint="give results.json files or their folders"
            ) from None
    if not runs:
        raise InputError("no results to summarise", hint="give one results.json per run")

    def scoring(data: dict) -> dict:
        return {"takes": data["reference"]["takes"], "parameters": data["parameters"]}

    first_path, first = runs[0]
    reference = scoring(first)
    for path, data in runs[1:]:
        for part, value in scoring(data).items():
            if value != reference[part]:
                raise InputError(
                    f"{path} and {first_path} were scored with different {part}",
                    hint="summarise runs of one evaluation that differ only in their seed",
                )
    names = [n for n in first["systems"] if all(n in d["systems"] for _, d in runs)]
    systems: dict[str, dict] = {}
    for name in names:
        systems[name] = {}
        for key, *_ in SUMMARY_METRICS:
            values = [_summary_value(d["systems"][name], key) for _, d in runs]
            known = np.array([v for v in values if v is not None], dtype=np.float64)
            systems[name][key] = {
                "mean": float(known.mean()) if len(known) else None,
                "std": float(known.std(ddof=1)) if len(known) > 1 else None,
                "values": values,
            }
    wins: dict[str, list[int]] = {}
    if system in systems and baseline in systems:
        for key, _, direction, _ in SUMMARY_METRICS:
            if direction == 0:
                continue
            pairs = [
                (a, b)
                for a, b in zip(
                    systems[system][key]["values"], systems[baseline][key]["values"], strict=True
                )
                if a is not None and b is not None
            ]
            wins[key] = [sum(direction * (a - b) > 0 for a, b in pairs), len(pairs)]
    return {
        "runs": [str(p.parent) for p, _ in runs],
        "system": system,
        "baseline": baseline,
        "systems": systems,
        "wins": wins,
    }


def format_summary(summary: dict) -> list[str]:
    """The summary as a terminal table: mean ± std per system and metric, then the wins."""
    rows = [["system", *(label for _, label, _, _ in SUMMARY_METRICS)]]
    for name, metrics in summary["systems"].items():
        row = [name]
        for key, _, _, digits in SUMMARY_METRICS:
            m, sd = metrics[key]["mean"], metrics[key]["std"]
            row.append(_num(m, digits) + ("" if sd is None else f"±{_num(sd, digits)}"))
        rows.append(row)
    lines = [f"mean ± std over {len(summary['runs'])} runs ({', '.join(summary['runs'])})"]
    lines += _layout(rows, ["<"] + [">"] * len(SUMMARY_METRICS))
    if summary["wins"]:
        labels = {key: label for key, label, _, _ in SUMMARY_METRICS}
        won = ", ".join(f"{labels[k]} {a}/{b}" for k, (a, b) in summary["wins"].items())
        lines.append(f"{summary['system']} better than {summary['baseline']} in: {won} runs")
    return lines
