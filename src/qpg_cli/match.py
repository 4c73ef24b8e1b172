"""``qpg match`` and ``qpg match-many``: from speech (and its transcript) to gestures, as BVH.

The input's own audio and text drive the search (the reference's "own audio" path ignored the
audio, docs/method.md §6.7): the audio goes through the database's own tokenizer, the transcript
through the same sentence model and context rule as the database. Any length in gives exactly that
length out: the search runs continuously over the whole utterance, the last partial step is padded
and the output trimmed to ``round(duration · fps)`` frames.

:class:`Matcher` keeps one database and its models loaded for many recordings; :func:`match_many`
adds what a batch needs on top of it: each recording's transcript found beside it, every output
checked before any work, and a recording that fails reported while the others go on.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import __version__
from .align import align_transcript
from .atomic import atomic_outputs, check_writable
from .audio import load_audio
from .bvh import write_bvh
from .constants import (
    CODE_SECONDS,
    CODES_PER_STEP,
    DECODE_MODES,
    DEFAULT_DECODE,
    ENGINES,
    FEATURE_FPS,
    FPS_RANGE,
    FRAMES_PER_CODE,
    JOINED_DECODES,
    SAMPLE_RATE,
)
from .database import GestureDatabase, locate_database, open_database
from .decode import decode_motion, load_vqvae
from .errors import DatabaseError, InputError, QpgError, check_range, check_seed
from .outputs import check_outputs
from .playback import playback_switches, played_joints
from .search import (
    Query,
    SearchResult,
    SearchTables,
    SymbolIndex,
    search_codes,
    to_text_grid,
)
from .text import SentenceEmbedder, code_contexts, embed_unique
from .tokens import AudioTokenizer, tokenizer_from_arrays
from .tokens.windows import audio_windows
from .transcript import Transcript, read_transcript

log = logging.getLogger("qpg")


"""Output frame rates accepted: the decoded motion is allocated at this rate."""


@dataclass
class MatchReport:
    """What ``match_speech`` did: sizes, choices and timings."""

    out: Path
    duration: float
    fps: float
    n_frames: int
    n_codes: int
    aligner: str | None
    result: SearchResult
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)


def load_search_tables(db: GestureDatabase, speaker: int | None = None) -> SearchTables:
    """The path-independent search tables of a database.

    The phase table is read from the file as the search needs it (two 8-row slices per step), so
    keep the database open while searching. With ``speaker``, the candidates are those in that
    speaker's takes only (the other tables stay whole: they are indexed by database position).
    """
    candidates = db.speaker_candidates(speaker)
    if not len(candidates):
        raise InputError(
            f"speaker {speaker} has no take of at least {4 * CODE_SECONDS:.2f} s to search",
            path=db.path,
            hint="choose another --speaker",
        )
    tables = SearchTables(
        codes=db.codes,
        candidates=candidates,
        code_distance=db.code_distance,
        usage=db.usage,
        phase=db.h5["phase/features"],  # read two 8-row slices per step, never loaded whole
        audio_windows=db.audio_windows,
        text_vectors=db.text_vectors,
        text_index=db.text_index,
        keys=db.motion_keys,  # read row by row: the join reads a few rows a step
    )
    # stored by build-db, except for windows of a small alphabet (the stroke tokenizer's), which
    # the search compares once per distinct window; older files are indexed on first use, and
    # so are one speaker's candidates (the stored index covers every speaker's)
    if db.audio_index is not None and speaker is None:
        try:
            tables.use_index(SymbolIndex.from_arrays(db.audio_index))
        except (KeyError, ValueError) as exc:
            raise DatabaseError(
                f"has an audio index that does not fit its tables ({exc})",
                path=db.path,
                hint="rebuild it with qpg build-db",
            ) from None
    return tables


def load_tokenizer(db: GestureDatabase) -> AudioTokenizer:
    """The database's audio tokenizer."""
    g = db.h5["audio/tokenizer"]
    try:
        return tokenizer_from_arrays(str(g.attrs["name"]), {k: g[k][()] for k in g})
    except DatabaseError as exc:  # the tokenizer's own checks do not know which file it is in
        message = f"/audio/tokenizer: {exc.message}"
        raise DatabaseError(message, path=db.path, hint=exc.hint) from None


def speech_query(
    db: GestureDatabase,
    wav: np.ndarray,
    transcript: Transcript | None,
    *,
    embedder: SentenceEmbedder | None = None,
    tokenizer: AudioTokenizer | None = None,
) -> Query:
    """Per-code query features of an utterance: audio windows and text context vectors."""
    duration = len(wav) / SAMPLE_RATE
    n_codes = max(1, -(-max(1, int(round(duration * FEATURE_FPS))) // FRAMES_PER_CODE))
    tokenizer = tokenizer if tokenizer is not None else load_tokenizer(db)
    windows = audio_windows(tokenizer.tokenize(wav), n_codes=n_codes, entries=tokenizer.entries)
    vectors = None
    if transcript is not None:
        contexts = code_contexts(list(transcript.words), n_codes=n_codes)
        unique, index = embed_unique(contexts, embedder or SentenceEmbedder())
        vectors = to_text_grid(unique)[index]
    return Query(n_codes=n_codes, audio_windows=windows, text_vectors=vectors)


def _trace(
    report: MatchReport,
    db: GestureDatabase,
    seed: int,
    flags: dict[str, bool],
    engine: str,
    speaker: int | None = None,
    decode: str = DEFAULT_DECODE,
    switches: dict[int, float] | None = None,
) -> dict:
    takes = db.takes
    steps = []
    for st in report.result.steps:
        # frames and hybrid: when the output switched to this step's take (an inertialized
        # transition, moved up to 0.2 s from the step's start); None: it continues the last
        switch = None if switches is None else switches.get(st.index)
        take = takes[int(db.code_take[st.position])]
        q = int(db.code_position[st.position])
        steps.append(
            {
                "step": st.index,
                "start": round(st.query_code * CODE_SECONDS, 4),
                "end": round(min((st.query_code + 4) * CODE_SECONDS, report.duration), 4),
                "winner": st.winner,
                "take": take.stem,
                "speaker": take.speaker,
                "take_time": round(q * CODE_SECONDS, 4),
                **({} if switches is None else {"switch": switch}),
                "codes": st.codes,
                "audio_distance": st.audio_distance,
                "text_distance": None if st.text_distance is None else round(st.text_distance, 6),
                "phase_distance": None
                if st.phase_distances is None
                else {k: round(v, 6) for k, v in st.phase_distances.items()},
            }
        )
    return {
        "qpg_version": __version__,
        "database": str(db.path),
        "database_fingerprint": db.fingerprint,
        "audio_duration": round(report.duration, 6),
        "fps": report.fps,
        "frames": report.n_frames,
        "codes": report.n_codes,
        "seed": seed,
        "engine": engine,
        "decode": decode,
        # which of a code's equally near positions the search took (docs/method.md §6.8)
        "ties": "joined" if decode in JOINED_DECODES else "first",
        "speaker": speaker,  # None: every speaker's takes searched, the template skeleton
        "aligner": report.aligner,
        **{f"use_{k}": v for k, v in flags.items()},
        "steps": steps,
    }


def _switch_times(
    db: GestureDatabase, result: SearchResult, *, duration: float, decode: str
) -> dict[int, float]:
    """Step index → output time (s) of the playback's transition into that step."""
    played = played_joints(db, decode)
    positions = [step.position for step in result.steps]
    n_frames = max(1, int(round(duration * FEATURE_FPS)))
    frames = playback_switches(db, positions, n_frames=n_frames, joints=played)
    step_frames = CODES_PER_STEP * FRAMES_PER_CODE  # a switch lies within 0.2 s of its step
    return {int(round(f / step_frames)): round(f / FEATURE_FPS, 4) for f in frames}


def match_speech(
    speech: str | os.PathLike[str],
    transcript: str | os.PathLike[str] | None = None,
    *,
    out: str | os.PathLike[str],
    db: str | os.PathLike[str] | None = None,
    seed: int = 0,
    use_audio: bool = True,
    use_text: bool = True,
    use_phase: bool = True,
    engine: str = "fast",
    fps: float = FEATURE_FPS,
    trace: str | os.PathLike[str] | None = None,
    warn: Callable[[str], None] | None = None,
    speaker: int | None = None,
    decode: str = DEFAULT_DECODE,
) -> MatchReport:
    """Generate gestures for a speech recording and write them as BVH.

    Parameters
    ----------
    speech : path
        Audio in any format soundfile decodes (resampled to 16 kHz mono).
    transcript : path, optional
        TextGrid, TSV or gentle JSON with word times, or plain text (aligned to the speech).
        Without it the text branch is off.
    out : path
        The BVH to write (atomically; checked before any work: writable, a regular file or a
        new name, and neither an input nor ``trace``, also through links or ``..``).
    db : path, optional
        The database; else ``$QPG_DB``, else the only ``*.h5`` in ``./db/``.
    seed : int
        Fixes the initial database position; same inputs and seed give a byte-identical BVH.
    use_audio, use_text, use_phase : bool
        Ablations (``--no-audio``, ``--no-text``, ``--no-phase``).
    engine : {"fast", "reference"}
    fps : float
        Output frame rate.
    trace : path, optional
        A JSON file saying, per step, what was chosen and why.
    speaker : int, optional
        Search only this speaker's takes and write the output on their skeleton (their bone
        offsets); None: every speaker's takes, on the database's template skeleton.
    decode : {"frames", "vqvae", "hybrid"}
        How the search result becomes motion (:data:`~qpg_cli.constants.DECODE_MODES`):
        ``frames`` plays back the corpus's own frames of every moving joint at the chosen
        positions, joined by inertialized transitions; ``vqvae`` decodes the codes with the
        VQ-VAE (the paper's decode: 15 upper-body joints, the others at rest); ``hybrid`` is
        the VQ-VAE's 15 joints with the other moving joints (fingers) played back.

    Returns
    -------
    MatchReport

    See Also
    --------
    Matcher : the same for many recordings, with the database and models loaded once.
    """
    # checked before the database is opened (Matcher.match checks again, for its own callers)
    _check_options(engine, fps, seed, decode)
    db = locate_database(db)
    _check_match_outputs(out, trace, speech=speech, transcript=transcript, db=db)
    out = check_writable(out)
    if trace is not None:
        trace = check_writable(trace)
    with Matcher(db) as matcher:
        return matcher.match(
            speech,
            transcript,
            out=out,
            seed=seed,
            use_audio=use_audio,
            use_text=use_text,
            use_phase=use_phase,
            engine=engine,
            fps=fps,
            trace=trace,
            warn=warn,
            speaker=speaker,
            decode=decode,
        )


def _check_match_outputs(
    out: str | os.PathLike[str],
    trace: str | os.PathLike[str] | None,
    *,
    speech: str | os.PathLike[str],
    transcript: str | os.PathLike[str] | None,
    db: str | os.PathLike[str],
) -> None:
    """Refuse a BVH or trace that is the recording, the transcript, the database or each other."""
    check_outputs(
        {"BVH": out, "trace": trace},
        {"speech": speech, "transcript": transcript, "database": db},
    )


def _check_options(engine: str, fps: float, seed: int, decode: str = DEFAULT_DECODE) -> None:
    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r}", hint=f"use {' or '.join(ENGINES)}")
    if decode not in DECODE_MODES:
        raise InputError(f"unknown decode mode {decode!r}", hint=f"use {', '.join(DECODE_MODES)}")
    check_range(fps, "fps", *FPS_RANGE, unit=" frames per second")
    check_seed(seed)


class Matcher:
    """A database held open for matching many recordings.

    :func:`match_speech` opens the database, prepares its search tables and loads the models
    for one recording. A ``Matcher`` does that once, on first need, and keeps them for every
    :meth:`match`; each output is byte-identical to what :func:`match_speech` writes for the
    same arguments.

    Parameters
    ----------
    db : path, optional
        The database; else ``$QPG_DB``, else the only ``*.h5`` in ``./db/``.

    Examples
    --------
    >>> with Matcher("db/demo.h5") as matcher:  # doctest: +SKIP
    ...     for wav in sorted(Path("clips").glob("*.wav")):
    ...         matcher.match(wav, wav.with_suffix(".TextGrid"), out=wav.with_suffix(".bvh"))
    """

    def __init__(self, db: str | os.PathLike[str] | None = None) -> None:
        self.database = open_database(locate_database(db))
        self._tables: dict[int | None, SearchTables] = {}  # by speaker (None: all of them)
        self._tokenizer: AudioTokenizer | None = None
        self._embedder: SentenceEmbedder | None = None
        self._model = None  # the VQ-VAE decoder (numpy), loaded at the first decode
        self._closed = False

    def close(self) -> None:
        """Close the database file; :meth:`match` is refused from then on."""
        self.database.close()
        self._closed = True

    def __enter__(self) -> Matcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def match(
        self,
        speech: str | os.PathLike[str],
        transcript: str | os.PathLike[str] | None = None,
        *,
        out: str | os.PathLike[str],
        seed: int = 0,
        use_audio: bool = True,
        use_text: bool = True,
        use_phase: bool = True,
        engine: str = "fast",
        fps: float = FEATURE_FPS,
        trace: str | os.PathLike[str] | None = None,
        warn: Callable[[str], None] | None = None,
        speaker: int | None = None,
        decode: str = DEFAULT_DECODE,
    ) -> MatchReport:
        """Generate gestures for one recording; the arguments are those of :func:`match_speech`.

        Raises
        ------
        DatabaseError
            After :meth:`close` (or the end of the ``with`` block), which closed the database.
        """
        if self._closed:  # else h5py's KeyError from deep inside, after the audio was read
            raise DatabaseError(
                "this Matcher is closed: close(), or the end of its with block, closed its "
                "database",
                path=self.database.path,
                hint="call match inside the with block, or make a new Matcher",
            )
        warn = warn or (lambda msg: log.warning(msg))
        _check_options(engine, fps, seed, decode)
        if speaker is not None:  # before any work: an unknown speaker lists the known ones
            speaker = self.database.check_speaker(speaker)
        _check_match_outputs(
            out, trace, speech=speech, transcript=transcript, db=self.database.path
        )
        out = check_writable(out)
        if trace is not None:
            trace = check_writable(trace)
        database = self.database
        t0 = time.perf_counter()
        seconds: dict[str, float] = {}
        wav = load_audio(speech, sr=SAMPLE_RATE)
        duration = len(wav) / SAMPLE_RATE
        seconds["load"] = time.perf_counter() - t0
        warnings: list[str] = []
        aligner = None
        words = None
        if transcript is not None and use_text:
            t1 = time.perf_counter()
            words = read_transcript(transcript, warn=lambda m: (warn(m), warnings.append(m)))
            words, aligner = align_transcript(words, wav, sr=SAMPLE_RATE)
            words, dropped = words.clip(duration)
            if dropped:
                msg = f"{dropped} transcript word(s) lie past the end of the audio and were clipped"
                warn(msg)
                warnings.append(msg)
            log.info("transcript: %d words, timing by %s", len(words.words), aligner)
            seconds["align"] = time.perf_counter() - t1
        elif use_text:
            log.info("no transcript: text branch off, phase chooses between audio candidates")
        t1 = time.perf_counter()
        if self._tokenizer is None:
            self._tokenizer = load_tokenizer(database)
        if words is not None and self._embedder is None:
            self._embedder = SentenceEmbedder()
        query = speech_query(
            database, wav, words, embedder=self._embedder, tokenizer=self._tokenizer
        )
        seconds["features"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        if speaker not in self._tables:
            self._tables[speaker] = load_search_tables(database, speaker)
        seconds["tables"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        result = search_codes(
            self._tables[speaker],
            query,
            seed=seed,
            use_audio=use_audio,
            use_text=use_text,
            use_phase=use_phase,
            engine=engine,
            join=decode in JOINED_DECODES,
        )
        seconds["search"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        if self._model is None and decode != "frames":  # playback needs no decoder
            self._model = load_vqvae(database)
        motion = decode_motion(
            database,
            result.codes,
            duration=duration,
            fps=fps,
            model=self._model,
            template=database.speaker_template(speaker),
            mode=decode,
            positions=np.array([step.position for step in result.steps], dtype=np.int64),
        )
        report = MatchReport(
            out=Path(out),
            duration=duration,
            fps=fps,
            n_frames=motion.num_frames,
            n_codes=query.n_codes,
            aligner=aligner,
            result=result,
            seconds=seconds,
            warnings=warnings,
        )
        with atomic_outputs() as outputs:  # the BVH and the trace, or neither (a failed trace)
            with outputs.path(out) as tmp:
                write_bvh(tmp, motion)
            seconds["decode"] = time.perf_counter() - t1
            if trace is not None:
                flags = {"audio": use_audio, "text": words is not None, "phase": use_phase}
                switches = None
                if decode != "vqvae":
                    switches = _switch_times(database, result, duration=duration, decode=decode)
                with outputs.text(trace) as fh:
                    trace_json = _trace(
                        report, database, seed, flags, engine, speaker, decode, switches
                    )
                    json.dump(trace_json, fh, indent=1)
                    fh.write("\n")
        seconds["total"] = time.perf_counter() - t0
        log.info("seconds: %s", ", ".join(f"{k} {v:.3f}" for k, v in seconds.items()))
        return report


# ----------------------------------------------------------------------------------------------
# Many recordings

#: Transcript suffixes :func:`match_many` looks for beside each recording, in this order.
TRANSCRIPT_SUFFIXES = (".TextGrid", ".tsv", ".json", ".txt")
#: The name :func:`match_many` gives a recording's trace (never one of TRANSCRIPT_SUFFIXES).
TRACE_SUFFIX = ".trace.json"

#: What a parser can still raise on input nobody foresaw: :func:`match_many` reports it as that
#: recording's failure and goes on (``debug=True`` re-raises it, to show where it came from).
UNFORESEEN_ERRORS = (RecursionError, MemoryError, ValueError)


def transcript_beside(speech: str | os.PathLike[str]) -> Path | None:
    """A recording's transcript: the file with its stem and the first of
    :data:`TRANSCRIPT_SUFFIXES` that exists, else None."""
    path = Path(speech)
    found = (path.with_suffix(s) for s in TRANSCRIPT_SUFFIXES)
    return next((t for t in found if t.is_file()), None)


@dataclass(frozen=True)
class RecordingResult:
    """A recording that :func:`match_many` matched, with the transcript it used (None: none)."""

    speech: Path
    transcript: Path | None
    report: MatchReport


@dataclass(frozen=True)
class RecordingFailure:
    """A recording that :func:`match_many` could not match; the batch went on.

    ``message`` is one line, what ``qpg match-many`` prints after ``error:``.
    """

    speech: Path
    transcript: Path | None
    error: Exception
    message: str


@dataclass(frozen=True)
class MatchManyReport:
    """What :func:`match_many` did, one entry per recording, in the order given."""

    results: tuple[RecordingResult, ...]
    failures: tuple[RecordingFailure, ...]


def match_many(
    speech: str | os.PathLike[str] | Iterable[str | os.PathLike[str]],
    *,
    out_dir: str | os.PathLike[str],
    db: str | os.PathLike[str] | None = None,
    seed: int = 0,
    use_audio: bool = True,
    use_text: bool = True,
    use_phase: bool = True,
    engine: str = "fast",
    fps: float = FEATURE_FPS,
    traces: bool = False,
    debug: bool = False,
    on_done: Callable[[RecordingResult | RecordingFailure], None] | None = None,
    warn: Callable[[str], None] | None = None,
    speaker: int | None = None,
    decode: str = DEFAULT_DECODE,
) -> MatchManyReport:
    """Generate gestures for many recordings, with the database and models loaded once.

    Each recording's transcript is :func:`transcript_beside` it (none: audio only; with
    ``use_text=False`` none is looked for). ``out_dir/<stem>.bvh`` is exactly what
    :func:`match_speech` writes for the same arguments.

    Parameters
    ----------
    speech : path or paths
        The recordings (one path: that recording alone); no two may have the same stem (they
        would write the same output).
    out_dir : path
        Where ``<stem>.bvh`` (and ``<stem>.trace.json`` with ``traces``) go; made with the first
        of them if missing.
    db, seed, use_audio, use_text, use_phase, engine, fps, warn, speaker, decode
        As for :func:`match_speech`.
    traces : bool
        Also write each recording's trace, ``out_dir/<stem>.trace.json``.
    debug : bool
        Re-raise an unforeseen error (:data:`UNFORESEEN_ERRORS`) instead of reporting it.
    on_done : callable, optional
        Called with each recording's result or failure as soon as it is known.

    Returns
    -------
    MatchManyReport
        A recording that fails (a :class:`~qpg_cli.errors.QpgError`, or an unforeseen error) is
        a failure there, and the others go on.

    Raises
    ------
    QpgError
        Before any recording is matched: for options out of range, two recordings with one
        stem, an output that is an input (a recording, a transcript, the database) or cannot
        be written, a database that cannot be opened, and a speaker it does not hold.
    """
    _check_options(engine, fps, seed, decode)
    if isinstance(speech, str | os.PathLike):  # one path, not its characters
        speech = [speech]
    recordings = [Path(p) for p in speech]
    out_dir = Path(out_dir)
    stems: dict[str, Path] = {}
    for path in recordings:
        if path.stem in stems:
            raise InputError(
                f"{stems[path.stem]} and {path} would both write {out_dir / path.stem}.bvh",
                hint="give recordings with distinct names, or run them in separate folders",
            )
        stems[path.stem] = path
    transcripts = {p: transcript_beside(p) if use_text else None for p in recordings}
    # traces are <stem>.trace.json: a <stem>.json beside a recording is its gentle transcript
    suffixes = (".bvh", TRACE_SUFFIX) if traces else (".bvh",)
    outputs = [out_dir / f"{stem}{ext}" for stem in stems for ext in suffixes]
    # before any work: no output may be a recording, a transcript or the database
    check_outputs(outputs, [*recordings, *transcripts.values(), locate_database(db)])
    for output in outputs:  # every output checked before any work (out_dir made by the first)
        check_writable(output)
    results: list[RecordingResult] = []
    failures: list[RecordingFailure] = []
    with Matcher(db) as matcher:
        if speaker is not None:  # refused once, before any recording
            speaker = matcher.database.check_speaker(speaker)
        for path in recordings:
            words = transcripts[path]
            outcome: RecordingResult | RecordingFailure
            try:
                report = matcher.match(
                    path,
                    words,
                    out=out_dir / f"{path.stem}.bvh",
                    seed=seed,
                    use_audio=use_audio,
                    use_text=use_text,
                    use_phase=use_phase,
                    engine=engine,
                    fps=fps,
                    trace=out_dir / f"{path.stem}{TRACE_SUFFIX}" if traces else None,
                    warn=warn,
                    speaker=speaker,
                    decode=decode,
                )
            except QpgError as exc:
                outcome = RecordingFailure(path, words, exc, str(exc))
                failures.append(outcome)
            except UNFORESEEN_ERRORS as exc:
                if debug:
                    raise
                outcome = RecordingFailure(path, words, exc, _unforeseen(exc, path, words))
                failures.append(outcome)
            else:
                outcome = RecordingResult(path, words, report)
                results.append(outcome)
            if on_done is not None:
                on_done(outcome)
    return MatchManyReport(results=tuple(results), failures=tuple(failures))


def _unforeseen(exc: BaseException, speech: Path, transcript: Path | None) -> str:
    """One line for an error no check foresaw: its type, its first line, the files to check."""
    detail = (str(exc).splitlines() or [""])[0][:200]
    source = f"{speech} or {transcript}" if transcript is not None else str(speech)
    return (
        f"{speech}: cannot be used: {type(exc).__name__}"
        f"{': ' + detail if detail else ''} (check {source}; --debug shows where)"
    )
