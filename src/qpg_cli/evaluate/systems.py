"""Running the systems of a plan (``qpg eval-take``): one system on one take, or all that are stale.

``gt`` is the take's own motion, audio and words, cut to the part the database uses: the
reference of the scores and the input of every other system (a BEAT2 take's motion as BVH on
its SMPL-X skeleton, at its 30 fps). ``full``, ``no-phase``,
``no-text`` and ``no-audio`` are ``qpg match`` with the paper's ablations, decoded as ``qpg
match`` decodes by default; ``full-vqvae`` and ``full-hybrid`` are ``full`` with the other
``--decode`` modes. ``random`` is random one-step continuations of the database, decoded as
``full`` (the chance level of the search); ``reconstructed`` is the take's own stored codes
through the VQ-VAE decoder (its error alone: the ceiling of ``full-vqvae``). Every output is
written atomically, so an interrupted batch leaves no partial file and resumes where it stopped.
"""

from __future__ import annotations

import json
import logging
import os
import struct
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..atomic import atomic_path, atomic_text, check_writable
from ..audio import load_audio
from ..bvh import write_bvh
from ..constants import (
    CODE_SECONDS,
    CODES_PER_STEP,
    FEATURE_FPS,
    FRAMES_PER_CODE,
    SAMPLE_RATE,
    frame_count,
)
from ..database import GestureDatabase, open_database
from ..errors import DatabaseError, InputError
from ..options import DEFAULT_DECODE, DecodeMode, MatchOptions
from ..outputs import check_outputs
from ..transcript import Transcript, read_transcript, words_within, write_textgrid
from .motion import read_take
from .plan import EvalPlan, PlanTake, read_plan, take_prerequisites, write_plan

if TYPE_CHECKING:
    from ..match import Matcher

log = logging.getLogger("qpg")

#: The systems that are ``qpg match`` runs, as their options (the plan's seed replaces theirs).
MATCH_SYSTEMS: dict[str, MatchOptions] = {
    "full": MatchOptions(),
    "full-vqvae": MatchOptions(decode=DecodeMode.VQVAE),
    "full-hybrid": MatchOptions(decode=DecodeMode.HYBRID),
    "no-phase": MatchOptions(use_phase=False),
    "no-text": MatchOptions(use_text=False),
    "no-audio": MatchOptions(use_audio=False),
}
#: Codes per random segment: one matching step (0.53 s).
RANDOM_SEGMENT_CODES = CODES_PER_STEP  # its starts are played back as step positions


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


def _new_matcher(plan: EvalPlan) -> Matcher:
    """A :class:`~qpg_cli.match.Matcher` on the plan's database."""
    # Imported here: match imports torch, which a gt take (and the import of this module by
    # `qpg eval-take ... gt`) does not need.
    from ..match import Matcher

    return Matcher(plan.database)


def _take_files(plan: EvalPlan, system: str, take: PlanTake) -> tuple[list[Path], list]:
    """What ``run_take`` writes (or removes) for one output, and what it reads."""
    out = plan.output(system, take.stem)
    if system == "gt":  # the BVH, the cut audio and one transcript; the other one is removed
        outputs = [out, *(out.parent / f"{take.stem}{e}" for e in (".wav", ".TextGrid", ".txt"))]
        inputs = [("corpus", take.motion_file), ("corpus", take.wav), ("corpus", take.transcript)]
    else:
        outputs = [out, out.with_suffix(".json")]
        gt = plan.output("gt", take.stem)
        inputs = [("gt", gt.parent / f"{take.stem}{e}") for e in (".bvh", ".wav", ".TextGrid")]
        inputs.append(("gt", gt.parent / f"{take.stem}.txt"))
    return outputs, [("plan", plan.path), ("database", plan.database), *inputs]


def _take_words(take: PlanTake, duration: float) -> Transcript | None:
    """The take's transcript moved to the take's time frame and clipped, or None."""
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
    motion = read_take(take, rest_joints=plan.rest_joints(take))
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
    # Imported here: decode imports torch, which a gt take does not need.
    from ..decode import decode_motion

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
            n_codes = -(-frame_count(duration) // FRAMES_PER_CODE)
            # one stream per take, so a take's output does not depend on which others ran
            rng = np.random.default_rng([plan.seed, take.index])
            codes, starts = random_codes(db, n_codes=n_codes, rng=rng)
            takes = db.takes
            trace["seed"] = plan.seed
            trace["decode"] = str(DEFAULT_DECODE)
            trace["segments"] = [
                {
                    "start": round(i * RANDOM_SEGMENT_CODES * CODE_SECONDS, 4),
                    "take": takes[int(db.code_take[p])].stem,
                    "take_time": round(int(db.code_position[p]) * CODE_SECONDS, 4),
                }
                for i, p in enumerate(starts)
            ]
            # played as full is, so that random differs from full by the search alone
            motion = decode_motion(
                db,
                codes,
                duration=duration,
                mode=DEFAULT_DECODE,
                positions=np.asarray(starts, dtype=np.int64),
            )
        else:
            trace["decode"] = str(DecodeMode.VQVAE)
            motion = decode_motion(
                db, db.take_codes(take.index), duration=duration, mode=DecodeMode.VQVAE
            )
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
        wav, transcript = _gt_inputs(plan, take)
        own = matcher is None
        if own:
            matcher = _new_matcher(plan)
        try:
            _check_fingerprint(plan, matcher.database)
            matcher.match(
                wav,
                transcript,
                out=out,
                options=MATCH_SYSTEMS[system].replace(seed=plan.seed),
                trace=out.with_suffix(".json"),
                warn=warn,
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

    An output is stale when it is missing, older than one of
    :func:`~qpg_cli.evaluate.plan.take_prerequisites`, or made from a take's ``gt`` files that
    are themselves stale (make's rule).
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
                matcher = _new_matcher(plan)
            done.append(run_take(plan, system, stem, warn=warn, matcher=matcher))
    finally:
        if matcher is not None:
            matcher.close()
    return done
