"""``qpg match`` and ``qpg match-many``: from speech (and its transcript) to gestures, as BVH (or
a BEAT2 npz, or VRM Animation: :mod:`qpg_cli.formats`), on the corpus's skeleton or a character's.

The input's own audio and text drive the search (the reference's "own audio" path ignored the
audio, docs/method.md §6.7): the audio goes through the database's own tokenizer, the transcript
through the same sentence model and context rule as the database. Any length in gives exactly that
length out: the search runs continuously over the whole utterance, the last partial step is padded
and the output trimmed to ``round(duration · fps)`` frames.

After the decode, in this order: the motion is put on the ``target`` character
(:func:`~qpg_cli.retarget.retarget`), kept in place (:func:`~qpg_cli.retarget.in_place`), and
written in the output's format. An output with a frame rate of its own (the target's, an npz's
30 fps) is decoded at that rate, so that it too has exactly ``round(duration · fps)`` frames.

What a match may do differently is one :class:`~qpg_cli.options.MatchOptions` value; what it made
is one :class:`MatchResult` (the motion, the words it read, the search's steps, the trace).
:class:`Matcher` keeps one database and its models loaded for many recordings; :func:`match_many`
adds what a batch needs on top of it: each recording's transcript found beside it, every output
checked before any work, and a recording that fails reported while the others go on.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from .align import align_transcript
from .atomic import atomic_outputs, check_writable
from .audio import load_audio
from .bvh import BvhMotion, read_bvh
from .constants import (
    CODE_SECONDS,
    CODES_PER_STEP,
    FEATURE_FPS,
    FPS_RANGE,
    FRAMES_PER_CODE,
    SAMPLE_RATE,
    frame_count,
)
from .database import GestureDatabase, locate_database, open_database
from .decode import decode_motion, load_vqvae
from .errors import DatabaseError, InputError, QpgError, RetargetError
from .features import motion_fps
from .formats import OutputBody, OutputFormat, check_format, format_named, format_of
from .options import MatchOptions
from .outputs import check_outputs
from .playback import playback_switches
from .retarget import HumanoidMap, humanoid_map, in_place, plan_retarget, retarget
from .retarget.api import paired_map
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

PathLike = str | os.PathLike[str]
Warn = Callable[[str], None]


@dataclass(frozen=True)
class MatchResult:
    """What one match made, and how.

    Attributes
    ----------
    motion : BvhMotion
        The output motion, ``round(duration · fps)`` frames on the output skeleton (the
        target's with ``options.target``; in place with ``options.in_place``).
    options : MatchOptions
        The options it ran with.
    out : Path or None
        Where the output was written (None: it was not).
    duration : float
        Seconds of speech.
    n_codes : int
        Gesture codes searched (8 frames at 60 fps each).
    words : Transcript or None
        The timed words the text branch read: aligned where the transcript had no times, cut to
        the speech's length; None without a transcript or with ``use_text=False``.
    aligner : str or None
        What timed the words (None: they came timed).
    search : SearchResult
        The codes chosen and, per step, which modality won and by how much.
    trace : dict or None
        The trace (what ``--trace`` writes), when one was asked for.
    seconds : dict of str to float
        Where the time went, by stage, and ``total``.
    warnings : tuple of str
        The warnings of the match (also sent to its ``warn``).
    fps : float
        The output frame rate: ``options.fps``, or the rate of an output that has its own (the
        target's, an npz's 30 fps).
    format : str
        The format written (:data:`qpg_cli.formats.FORMATS`; ``"bvh"`` when nothing was).
    """

    motion: BvhMotion
    options: MatchOptions
    out: Path | None
    duration: float
    n_codes: int
    words: Transcript | None
    aligner: str | None
    search: SearchResult
    trace: dict[str, Any] | None
    seconds: dict[str, float]
    warnings: tuple[str, ...]
    fps: float
    format: str

    @property
    def n_frames(self) -> int:
        """Frames of the output motion."""
        return self.motion.num_frames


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
    # the search compares once per distinct window; one speaker's candidates are indexed here
    # (the stored index covers every speaker's)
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
    n_codes = -(-frame_count(len(wav) / SAMPLE_RATE) // FRAMES_PER_CODE)
    tokenizer = tokenizer if tokenizer is not None else load_tokenizer(db)
    windows = audio_windows(tokenizer.tokenize(wav), n_codes=n_codes, entries=tokenizer.entries)
    vectors = None
    if transcript is not None:
        contexts = code_contexts(list(transcript.words), n_codes=n_codes)
        unique, index = embed_unique(contexts, embedder or SentenceEmbedder())
        vectors = to_text_grid(unique)[index]
    return Query(n_codes=n_codes, audio_windows=windows, text_vectors=vectors)


def _trace(
    db: GestureDatabase,
    *,
    options: MatchOptions,
    search: SearchResult,
    duration: float,
    fps: float,
    n_frames: int,
    n_codes: int,
    aligner: str | None,
    text: bool,
) -> dict[str, Any]:
    """The trace of a match: per step, what was chosen and why (``qpg match --trace``)."""
    takes = db.takes
    # frames and hybrid: when the output switched to each step's take (an inertialized
    # transition, moved up to 0.2 s from the step's start); None: it continues the last
    switches = _switch_times(db, search, duration=duration, options=options)
    steps = []
    for st in search.steps:
        take = takes[int(db.code_take[st.position])]
        q = int(db.code_position[st.position])
        steps.append(
            {
                "step": st.index,
                "start": round(st.query_code * CODE_SECONDS, 4),
                "end": round(min((st.query_code + 4) * CODE_SECONDS, duration), 4),
                "winner": st.winner,
                "take": take.stem,
                "speaker": take.speaker,
                "take_time": round(q * CODE_SECONDS, 4),
                **({} if switches is None else {"switch": switches.get(st.index)}),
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
        "audio_duration": round(duration, 6),
        "fps": fps,
        "frames": n_frames,
        "codes": n_codes,
        "seed": options.seed,
        "engine": options.engine,
        "decode": str(options.decode),
        # which of a code's equally near positions the search took (docs/method.md §6.8)
        "ties": "joined" if options.decode.joins_ties else "first",
        "speaker": options.speaker,  # None: every speaker's takes searched, the template skeleton
        "aligner": aligner,
        "use_audio": options.use_audio,
        "use_text": text,
        "use_phase": options.use_phase,
        # the character's options only when asked for: a trace without them is as it was
        **{
            name: value
            for name, value in options.to_outside().items()
            if name in _CHARACTER_OPTIONS and value not in (None, False)
        },
        "steps": steps,
    }


#: The options that put the motion on a character, which a trace names only when given.
_CHARACTER_OPTIONS = ("target", "joint_map", "in_place")


def _switch_times(
    db: GestureDatabase, search: SearchResult, *, duration: float, options: MatchOptions
) -> dict[int, float] | None:
    """Step index → output time (s) of the playback's transition into that step; None for a
    mode that plays no stored frames (it has no switches)."""
    if not options.decode.plays_frames:
        return None
    played = options.decode.played_joints(db.motion_joints, decoded=db.upper_body_joints)
    positions = [step.position for step in search.steps]
    frames = playback_switches(db, positions, n_frames=frame_count(duration), joints=played)
    step_frames = CODES_PER_STEP * FRAMES_PER_CODE  # a switch lies within 0.2 s of its step
    return {int(round(f / step_frames)): round(f / FEATURE_FPS, 4) for f in frames}


def check_match_outputs(
    out: PathLike | None,
    trace: PathLike | bool | None,
    *,
    speech: PathLike,
    transcript: PathLike | None,
    db: PathLike,
    options: MatchOptions | None = None,
) -> None:
    """Refuse, before any work, an output or trace that is the recording, the transcript, the
    database, the target or its joint map, or each other, or that cannot be written."""
    trace_path = None if isinstance(trace, bool) else trace
    options = options if options is not None else MatchOptions()
    check_outputs(
        {format_of(out).what: out, "trace": trace_path},
        {
            "speech": speech,
            "transcript": transcript,
            "database": db,
            "target": options.target,
            "joint map": options.joint_map,
        },
    )
    for path in (out, trace_path):
        if path is not None:
            check_writable(path)


def match_speech(
    speech: PathLike,
    transcript: PathLike | None = None,
    *,
    out: PathLike | None,
    db: PathLike | None = None,
    options: MatchOptions | None = None,
    trace: PathLike | bool | None = None,
    warn: Warn | None = None,
) -> MatchResult:
    """Generate gestures for a speech recording and write them as BVH, a BEAT2 npz or VRM
    Animation.

    Parameters
    ----------
    speech : path
        Audio in any format soundfile decodes (resampled to 16 kHz mono).
    transcript : path, optional
        TextGrid, TSV or gentle JSON with word times, or plain text (aligned to the speech).
        Without it the text branch is off.
    out : path or None
        The file to write (atomically; checked before any work: writable, a regular file or a
        new name, and neither an input nor ``trace``, also through links or ``..``), in the
        format of its suffix (:func:`qpg_cli.formats.format_of`): ``.npz`` a BEAT2 npz (from a
        BEAT2 database), ``.vrma`` VRM Animation, anything else BVH. None: the motion is only
        returned.
    db : path, optional
        The database; else ``$QPG_DB``, else the only ``*.h5`` in ``./db/``.
    options : MatchOptions, optional
        Seed, ablations, speaker, decode mode, engine, frame rate, target character, in place;
        None: the defaults. The same inputs and options give byte-identical output.
    trace : path or bool, optional
        A JSON file to write the trace to (per step, what was chosen and why), written with the
        output or not at all; True: the trace only in the result.
    warn : callable, optional
        Called with each warning (a transcript's odd intervals, words past the audio's end);
        else they are logged.

    Returns
    -------
    MatchResult

    See Also
    --------
    Matcher : the same for many recordings, with the database and models loaded once.
    """
    options = options if options is not None else MatchOptions()
    db = locate_database(db)
    # before the database is opened: an output that is an input is refused without reading it
    check_match_outputs(out, trace, speech=speech, transcript=transcript, db=db, options=options)
    with Matcher(db) as matcher:
        return matcher._match(
            speech,
            transcript,
            out=out,
            options=options.checked(matcher.database),
            trace=trace,
            warn=warn,
        )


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

    def __init__(self, db: PathLike | None = None) -> None:
        self.database = open_database(locate_database(db))
        self._tables: dict[int | None, SearchTables] = {}  # by speaker (None: all of them)
        self._tokenizer: AudioTokenizer | None = None
        self._embedder: SentenceEmbedder | None = None
        self._model = None  # the VQ-VAE decoder (numpy), loaded at the first decode
        # the targets read, by their files (name and state): a batch reads its target once
        self._characters: OrderedDict[tuple, Character] = OrderedDict()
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
        speech: PathLike,
        transcript: PathLike | None = None,
        *,
        out: PathLike | None,
        options: MatchOptions | None = None,
        trace: PathLike | bool | None = None,
        warn: Warn | None = None,
    ) -> MatchResult:
        """Generate gestures for one recording; the arguments are those of :func:`match_speech`.

        Raises
        ------
        DatabaseError
            After :meth:`close` (or the end of the ``with`` block), which closed the database.
        """
        self._check_open()
        options = (options if options is not None else MatchOptions()).checked(self.database)
        check_match_outputs(
            out,
            trace,
            speech=speech,
            transcript=transcript,
            db=self.database.path,
            options=options,
        )
        return self._match(speech, transcript, out=out, options=options, trace=trace, warn=warn)

    def _prepare(
        self, options: MatchOptions, *, fmt: OutputFormat, out: PathLike | None = None
    ) -> Character | None:
        """Refuse, before any work, an output that ``fmt`` cannot hold
        (:func:`~qpg_cli.formats.check_format`), and read and pair ``options.target``.

        Returns
        -------
        Character or None
            The target (read once per file and kept for the next matches), None without one.

        Raises
        ------
        InputError
            For a format the database or the target rules out; a target that cannot be read,
            whose key joints cannot be paired (:class:`~qpg_cli.errors.RetargetError`, one line
            listing them), or whose frame rate is outside 1 to 1000 fps.
        """
        self._check_open()
        database = self.database
        check_format(
            fmt, out=out, layout=database.layout.name, database=database.path, target=options.target
        )
        if options.target is None:
            return None
        key = (_file_state(options.target), _file_state(options.joint_map))
        character = self._characters.get(key)
        if character is None:
            character = load_character(options.target, joint_map=options.joint_map)
            self._characters[key] = character
            while len(self._characters) > _CHARACTERS_KEPT:
                self._characters.popitem(last=False)
        self._characters.move_to_end(key)
        # paired with the skeleton this match writes (the speaker's), before any work
        source = humanoid_map(database.speaker_template(options.speaker).skeleton)
        plan_retarget(source, character.hmap, source_path=database.path, target_path=character.path)
        return character

    def _check_open(self) -> None:
        if self._closed:  # else h5py's KeyError from deep inside, after the audio was read
            raise DatabaseError(
                "this Matcher is closed: close(), or the end of its with block, closed its "
                "database",
                path=self.database.path,
                hint="call match inside the with block, or make a new Matcher",
            )

    def _match(
        self,
        speech: PathLike,
        transcript: PathLike | None,
        *,
        out: PathLike | None,
        options: MatchOptions,
        trace: PathLike | bool | None,
        warn: Warn | None,
    ) -> MatchResult:
        """:meth:`match` once its options and outputs were checked (by it, or by a caller that
        checks them once for many recordings)."""
        self._check_open()
        warn = warn or (lambda msg: log.warning(msg))
        database = self.database
        fmt = format_of(out)
        character = self._prepare(options, fmt=fmt, out=out)
        # an output with a frame rate of its own is decoded at it: round(duration · fps) frames
        fps = character.fps if character is not None else fmt.fps or options.fps
        t0 = time.perf_counter()
        seconds: dict[str, float] = {}
        wav = load_audio(speech, sr=SAMPLE_RATE)
        duration = len(wav) / SAMPLE_RATE
        seconds["load"] = time.perf_counter() - t0
        warnings: list[str] = []
        aligner = None
        words = None
        if transcript is not None and options.use_text:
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
        elif options.use_text:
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
        speaker = options.speaker
        if speaker not in self._tables:
            self._tables[speaker] = load_search_tables(database, speaker)
        seconds["tables"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        search = search_codes(self._tables[speaker], query, options=options)
        seconds["search"] = time.perf_counter() - t1
        t1 = time.perf_counter()
        if self._model is None and options.decode.needs_vqvae:
            self._model = load_vqvae(database)
        motion = decode_motion(
            database,
            search.codes,
            duration=duration,
            fps=fps,
            model=self._model,
            template=database.speaker_template(speaker),
            mode=options.decode,
            positions=np.array([step.position for step in search.steps], dtype=np.int64),
        )
        if character is not None:
            motion = retarget(
                motion, character.motion, target_map=character.hmap, target_path=character.path
            )
        if options.in_place:
            hmap = None if character is None else character.hmap
            motion = in_place(motion, hmap=hmap, path=options.target)
        body = OutputBody(duration=duration)
        if fmt.name == "npz":  # the speaker's body shape (the template's without a speaker)
            body = OutputBody(duration=duration, betas=database.speaker_betas(self._shape(speaker)))
        trace_json = None
        with atomic_outputs() as outputs:  # the output and the trace, or neither (a failed trace)
            if out is not None:
                with outputs.path(out) as tmp:
                    fmt.write(tmp, motion, body)
            seconds["decode"] = time.perf_counter() - t1
            if trace is not None and trace is not False:
                trace_json = _trace(
                    database,
                    options=options,
                    search=search,
                    duration=duration,
                    fps=fps,
                    n_frames=motion.num_frames,
                    n_codes=query.n_codes,
                    aligner=aligner,
                    text=words is not None,
                )
                if not isinstance(trace, bool):
                    with outputs.text(trace) as fh:
                        json.dump(trace_json, fh, indent=1)
                        fh.write("\n")
        seconds["total"] = time.perf_counter() - t0
        log.info("seconds: %s", ", ".join(f"{k} {v:.3f}" for k, v in seconds.items()))
        return MatchResult(
            motion=motion,
            options=options,
            out=None if out is None else Path(out),
            duration=duration,
            n_codes=query.n_codes,
            words=words,
            aligner=aligner,
            search=search,
            trace=trace_json,
            seconds=seconds,
            warnings=tuple(warnings),
            fps=fps,
            format=fmt.name if out is not None else "bvh",
        )

    def _shape(self, speaker: int | None) -> int | None:
        """Whose body shape an npz stores: ``speaker``'s, else the speaker whose skeleton the
        template is (the database's first training take's)."""
        return speaker if speaker is not None else self.database.template_speaker


# ----------------------------------------------------------------------------------------------
# The character (--target)

#: Targets a :class:`Matcher` keeps read (the service gets a new upload with each request).
_CHARACTERS_KEPT = 4


@dataclass(frozen=True)
class Character:
    """A target character read for matching onto (``--target``).

    Attributes
    ----------
    path : Path
        Its BVH.
    motion : BvhMotion
        Its skeleton and frame time, without its motion rows (never used).
    hmap : HumanoidMap
        Which of its joints is which humanoid bone (a built-in table, or the joint map).
    fps : float
        Its frame rate, the output's.
    """

    path: Path
    motion: BvhMotion
    hmap: HumanoidMap
    fps: float


def load_character(target: PathLike, *, joint_map: PathLike | None = None) -> Character:
    """Read a target character's BVH and pair its joints (``joint_map`` or a built-in table).

    Raises
    ------
    InputError
        A BVH or joint map that cannot be read; :class:`~qpg_cli.errors.RetargetError` for key
        joints that cannot be paired, or a frame rate outside 1 to 1000 fps.
    """
    path = Path(target)
    read = read_bvh(path)
    motion = BvhMotion(
        read.skeleton, read.frame_time, read.values[:0], frame_time_text=read.frame_time_text
    )
    fps = motion_fps(motion)
    low, high = FPS_RANGE
    if not low <= fps <= high:
        raise RetargetError(
            f"has a frame rate of {fps:g} fps (Frame Time {motion.frame_time:g}); the output "
            f"takes the target's rate, which must be {low:g} to {high:g} fps",
            path=path,
            hint="give the target a Frame Time in that range",
        )
    hmap = paired_map(motion, joint_map, role="target", path=path)
    return Character(path, motion, hmap, fps)


def _file_state(path: PathLike | None) -> tuple | None:
    """A file's name and state (resolved name, inode, size, change time): a changed file is read
    again."""
    if path is None:
        return None
    try:
        st = os.stat(path)
    except OSError:
        return (os.path.realpath(path),)  # reading it says why it cannot be
    return (os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)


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
    result: MatchResult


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
    speech: PathLike | Iterable[PathLike],
    *,
    out_dir: PathLike,
    db: PathLike | None = None,
    options: MatchOptions | None = None,
    format: str | OutputFormat = "bvh",
    traces: bool = False,
    debug: bool = False,
    on_done: Callable[[RecordingResult | RecordingFailure], None] | None = None,
    warn: Warn | None = None,
) -> MatchManyReport:
    """Generate gestures for many recordings, with the database and models loaded once.

    Each recording's transcript is :func:`transcript_beside` it (none: audio only; with
    ``options.use_text`` False none is looked for). ``out_dir/<stem>.bvh`` (``.npz``, ``.vrma``:
    ``format``) is exactly what :func:`match_speech` writes for the same arguments.

    Parameters
    ----------
    speech : path or paths
        The recordings (one path: that recording alone); no two may have the same stem (they
        would write the same output).
    out_dir : path
        Where ``<stem>.bvh`` (and ``<stem>.trace.json`` with ``traces``) go; made with the first
        of them if missing.
    db, options, warn
        As for :func:`match_speech`.
    format : str or OutputFormat
        The outputs' format (:data:`qpg_cli.formats.FORMATS`): ``"bvh"``, ``"npz"`` (a BEAT2
        database's) or ``"vrma"``; ``out_dir/<stem>`` gets its suffix.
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
        Before any recording is matched: for two recordings with one stem, an output that is an
        input (a recording, a transcript, the database, the target) or cannot be written, a
        database that cannot be opened, a speaker it does not hold, a format it cannot write,
        and a target that cannot be read or paired.
    """
    options = options if options is not None else MatchOptions()
    fmt = format if isinstance(format, OutputFormat) else format_named(format)
    if isinstance(speech, str | os.PathLike):  # one path, not its characters
        speech = [speech]
    recordings = [Path(p) for p in speech]
    out_dir = Path(out_dir)
    stems: dict[str, Path] = {}
    for path in recordings:
        if path.stem in stems:
            raise InputError(
                f"{stems[path.stem]} and {path} would both write {out_dir / path.stem}{fmt.suffix}",
                hint="give recordings with distinct names, or run them in separate folders",
            )
        stems[path.stem] = path
    transcripts = {p: transcript_beside(p) if options.use_text else None for p in recordings}
    # traces are <stem>.trace.json: a <stem>.json beside a recording is its gentle transcript
    suffixes = (fmt.suffix, TRACE_SUFFIX) if traces else (fmt.suffix,)
    outputs = [out_dir / f"{stem}{ext}" for stem in stems for ext in suffixes]
    # before any work, once for the batch: no output may be a recording, a transcript, the
    # database or the target, and each must be writable (out_dir is made by the first)
    inputs = [*recordings, *transcripts.values(), locate_database(db)]
    check_outputs(outputs, [*inputs, options.target, options.joint_map])
    for output in outputs:
        check_writable(output)
    results: list[RecordingResult] = []
    failures: list[RecordingFailure] = []
    with Matcher(db) as matcher:
        options = options.checked(matcher.database)  # an unknown speaker: before any recording
        if recordings:  # the format and the target, once for the batch
            matcher._prepare(options, fmt=fmt, out=out_dir / f"{recordings[0].stem}{fmt.suffix}")
        for path in recordings:
            words = transcripts[path]
            outcome: RecordingResult | RecordingFailure
            try:
                result = matcher._match(
                    path,
                    words,
                    out=out_dir / f"{path.stem}{fmt.suffix}",
                    options=options,
                    trace=out_dir / f"{path.stem}{TRACE_SUFFIX}" if traces else None,
                    warn=warn,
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
                outcome = RecordingResult(path, words, result)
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
