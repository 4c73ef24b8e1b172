"""Command line: a thin layer over the Python API.

Every user error is a :class:`qpg_cli.errors.QpgError`, printed as one line ``error: ...`` with
exit code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from . import __version__
from .constants import (
    AUDIO_TOKENS,
    BONES,
    CORPUS_LAYOUTS,
    DEFAULT_AUDIO_TOKENS,
    DEFAULT_DEVICE,
    DEFAULT_EVAL_SPLIT,
    DEFAULT_PRESET,
    DEFAULT_SPLIT_RULE,
    DEVICES,
    PRESET_NAMES,
    SCORE_DEFAULTS,
    SPLIT_RULES,
    SPLITS,
    SYSTEMS,
)
from .errors import InputError, OutputError, QpgError
from .formats import FORMAT_NAMES
from .options import MatchOptions, option_kind

log = logging.getLogger("qpg")


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        msg = record.getMessage()
        if record.levelno >= logging.WARNING:
            return f"warning: {msg}"
        return msg


def _setup_logging(verbose: int) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter())
    log.handlers[:] = [handler]
    log.setLevel(logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING)
    log.propagate = False


class _Group(click.Group):
    """Turns user errors into one line and exit code 2 (tracebacks only with --debug)."""

    def invoke(self, ctx: click.Context):  # type: ignore[override]
        try:
            return super().invoke(ctx)
        except QpgError as exc:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(f"error: {exc}", err=True)
            ctx.exit(exc.exit_code)
        except KeyboardInterrupt:
            click.echo("interrupted", err=True)
            ctx.exit(130)


def _int_list(value: str | None) -> list[int] | None:
    if value is None:
        return None
    try:
        return [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected numbers separated by commas, got {value!r}") from None


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="qpg")
@click.option("-v", "--verbose", count=True, help="Say more (-vv for debug messages).")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@click.pass_context
def main(ctx: click.Context, verbose: int, debug: bool) -> None:
    """qpg: speech-driven gestures by quantized, phase-guided motion matching.

    \b
    Typical use:
      qpg demo-corpus data/demo            # or use a BEAT folder
      qpg build-db data/demo               # -> db/demo.h5
      qpg match speech.wav words.TextGrid -o out.bvh
    """
    ctx.obj = {"debug": debug}
    _setup_logging(verbose)


@main.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path(path_type=Path))
def inspect(paths: tuple[Path, ...]) -> None:
    """Report what is in BVH, audio and transcript files or corpus folders."""
    from .inspection import inspect_paths

    for line in inspect_paths(list(paths), warn=lambda m: log.warning(m)):
        click.echo(line)


@main.command("demo-corpus")
@click.argument("root", type=click.Path(path_type=Path))
@click.option("--speakers", default=2, show_default=True, help="Number of synthetic speakers.")
@click.option("--takes", default=10, show_default=True, help="Takes per speaker.")
@click.option("--seconds", default=60.0, show_default=True, help="Length of each take.")
@click.option("--seed", default=0, show_default=True, help="Random seed (same seed, same files).")
@click.option(
    "--layout",
    type=click.Choice(CORPUS_LAYOUTS),
    default=CORPUS_LAYOUTS[0],
    show_default=True,
    help="beat: BVH per take; beat2: BEAT2's folders, SMPL-X npz motion.",
)
def demo_corpus(
    root: Path, speakers: int, takes: int, seconds: float, seed: int, layout: str
) -> None:
    """Write the synthetic BEAT-layout demo corpus to ROOT."""
    from .demo_corpus import write_demo_corpus

    # write_demo_corpus checks every range (speakers 1-10, takes 1-110, 3-600 s, the seed)
    stems = write_demo_corpus(
        root, speakers=speakers, takes=takes, seconds=seconds, seed=seed, layout=layout
    )
    click.echo(f"wrote {len(stems)} takes ({len(stems) * seconds / 60:.1f} min) to {root}")


@main.command("build-db")
@click.argument("corpus", type=click.Path(path_type=Path))
@click.option(
    "-o", "--out", type=click.Path(path_type=Path), help="Database file [db/<corpus>.h5]."
)
@click.option("--speakers", help="Only these speaker ids, e.g. 2,4.")
@click.option("--types", help="BEAT take types (0 = speech) [0; a BEAT2 folder: all].")
@click.option(
    "--split",
    help=f"{', '.join(SPLIT_RULES)}, or a split file "
    f"[{DEFAULT_SPLIT_RULE}; a BEAT2 folder: its train_test_split.csv].",
)
@click.option(
    "--smplx-model",
    type=click.Path(path_type=Path),
    help="SMPL-X model file SMPLX_NEUTRAL_2020.npz (a BEAT2 folder's bone lengths).",
)
@click.option("--additional", is_flag=True, help="BEAT2: train on the csv's additional takes too.")
@click.option(
    "--preset",
    type=click.Choice(PRESET_NAMES),
    help=f"Model sizes and training length [{DEFAULT_PRESET}].",
)
@click.option("--epochs", type=int, help="Override the preset's VQ-VAE epochs.")
@click.option(
    "--audio-tokens",
    type=click.Choice(AUDIO_TOKENS),
    help="Audio tokenizer: a prosody classifier taught by the corpus's hand strokes, or "
    f"k-means codes shaped like vq-wav2vec's (2 x 320) [{DEFAULT_AUDIO_TOKENS}].",
)
@click.option(
    "--models-from",
    type=click.Path(path_type=Path),
    help="Reuse this database's models (VQ-VAE, phase, normalisation, audio tokenizer) and "
    "only encode and index this corpus's takes (e.g. one speaker's).",
)
@click.option(
    "--device",
    type=click.Choice(DEVICES),
    default=DEFAULT_DEVICE,
    show_default=True,
    help="Where the models train; auto: CUDA if there is one.",
)
@click.option("--seed", default=0, show_default=True)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue an interrupted build (its finished stages, takes and epochs).",
)
@click.option(
    "--qpgesture-compat-euler",
    "compat_euler",
    is_flag=True,
    help="Read rotation columns as the reference did (ZXY on file order).",
)
def build_db(
    corpus: Path,
    out: Path | None,
    speakers: str | None,
    types: str | None,
    split: str | None,
    smplx_model: Path | None,
    additional: bool,
    preset: str,
    epochs: int | None,
    audio_tokens: str | None,
    models_from: Path | None,
    device: str,
    seed: int,
    resume: bool,
    compat_euler: bool,
) -> None:
    """Quantize a corpus into a gesture database (one HDF5 file)."""
    from .build import build_database

    if log.level > logging.INFO:
        log.setLevel(logging.INFO)  # one line per stage is part of the output
    report = build_database(
        corpus,
        out=out,
        speakers=_int_list(speakers),
        types=None if types is None else tuple(_int_list(types) or [0]),
        split=split,
        smplx_model=smplx_model,
        additional=additional,
        preset=preset,
        epochs=epochs,
        audio_tokens=audio_tokens,
        device=device,
        seed=seed,
        resume=resume,
        compat_euler=compat_euler,
        progress=sys.stderr.isatty(),
        models_from=models_from,
    )
    total = sum(report.stage_seconds.values())
    takes = ", ".join(f"{k} {v}" for k, v in report.takes.items())
    click.echo(f"wrote {report.path} ({takes} takes) in {total:.0f} s")


@main.command()
@click.argument("db", type=click.Path(path_type=Path))
def info(db: Path) -> None:
    """Describe a gesture database."""
    from .database import describe_database, open_database

    with open_database(db) as database:
        for line in describe_database(database):
            click.echo(line)


_CLICK_TYPES = {"integer": int, "number": float, "string": str}


def _match_options(command):
    """The flags ``match`` and ``match-many`` share: ``--db`` and one for every field of
    :class:`~qpg_cli.options.MatchOptions`, made from the fields (names, help, defaults,
    choices), so that an option added there is a flag here."""
    options = [
        click.option("--db", type=click.Path(path_type=Path), help="Database [$QPG_DB or db/*.h5].")
    ]
    for f, spec in MatchOptions.fields():
        name = MatchOptions.outside_name(f)
        flag = "--" + name.replace("_", "-")
        if spec.invert or option_kind(f) == "boolean":
            options.append(click.option(flag, name, is_flag=True, help=spec.help))
        elif spec.path:
            options.append(
                click.option(flag, name, type=click.Path(path_type=Path), help=spec.help)
            )
        elif spec.choices:
            options.append(
                click.option(
                    flag,
                    name,
                    type=click.Choice(spec.choices),
                    default=str(f.default),
                    show_default=True,
                    help=spec.help,
                )
            )
        else:
            kind = _CLICK_TYPES[option_kind(f)]
            shown = f.default is not None
            options.append(
                click.option(
                    flag, name, type=kind, default=f.default, show_default=shown, help=spec.help
                )
            )
    for option in reversed(options):  # listed in --help in this order
        command = option(command)
    return command


def _format_option(help: str, *, default: str | None):
    return click.option(
        "--format",
        "format_name",
        type=click.Choice(FORMAT_NAMES),
        default=default,
        show_default=default is not None,
        help=help,
    )


def _character_inputs(options: MatchOptions) -> dict[str, Path | None]:
    """The files a match reads for its character, by flag (inputs no output may overwrite)."""
    return {"--target": options.target, "--joint-map": options.joint_map}


@main.command()
@click.argument("speech", type=click.Path(path_type=Path))
@click.argument("transcript", required=False, type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="Output: .bvh, .npz (BEAT2, from a BEAT2 database) or .vrma (VRM Animation).",
)
@_format_option(
    "The output's format [-o's suffix; any other name: bvh]; with -o -, what goes to "
    "standard output.",
    default=None,
)
@_match_options
@click.option("--trace", type=click.Path(path_type=Path), help="JSON saying why each step won.")
@click.option("--render", "render_to", type=click.Path(path_type=Path), help="Also render a video.")
def match(
    speech: Path,
    transcript: Path | None,
    out: Path,
    format_name: str | None,
    db: Path | None,
    trace: Path | None,
    render_to: Path | None,
    **flags: object,
) -> None:
    """Generate gestures for SPEECH (and its TRANSCRIPT) as a BVH, BEAT2 npz or VRM Animation
    file, by -o's suffix.

    With -o - the output goes to standard output (a BVH, or the bytes --format asks for), the
    summary lines to standard error.
    """
    import tempfile

    from .atomic import check_writable
    from .database import locate_database
    from .formats import format_named, format_of
    from .match import match_speech
    from .outputs import STDOUT, check_outputs

    options = MatchOptions.from_outside(flags)  # refused here, before any file is opened
    to_stdout = str(out) == STDOUT
    fmt = format_of(out)
    if format_name is not None and to_stdout:
        fmt = format_named(format_name)
    elif format_name is not None and format_named(format_name) is not fmt:
        raise InputError(
            f"-o {out} is a {fmt.what} name, but --format asks for {format_name}",
            hint=f"name the output *{format_named(format_name).suffix}, or leave out --format",
        )
    if to_stdout and fmt.binary and _stdout_is_terminal():
        raise OutputError(
            f"a {fmt.what} is binary, and standard output is a terminal",
            path="standard output",
            hint=f"send it to a file or a pipe (> out{fmt.suffix}), or give -o out{fmt.suffix}",
        )
    if render_to is not None and fmt.name != "bvh":
        raise InputError(
            f"--render draws a BVH, but -o asks for a {fmt.what}",
            hint="write a .bvh to render, or leave out --render",
        )
    if options.target is not None and _fps_given():
        log.warning("--fps is not used with --target: the output has the target's frame rate")
    check_outputs(  # -o - is standard output, the only output that may be "-"
        {"-o": out, "--trace": trace, "--render": render_to},
        {
            "SPEECH": speech,
            "TRANSCRIPT": transcript,
            "--db": locate_database(db),
            **_character_inputs(options),
        },
        stdout="-o",  # refused when the shell opened an input there (>> in.wav)
    )
    if render_to is not None:
        check_writable(render_to)
    written = out
    if to_stdout:  # stdout gets the finished file, copied from a private folder: never a partial
        scratch = tempfile.TemporaryDirectory(prefix="qpg-match-")
        written = Path(click.get_current_context().with_resource(scratch)) / f"out{fmt.suffix}"
    result = match_speech(speech, transcript, out=written, db=db, options=options, trace=trace)
    if to_stdout:
        _copy_to_stdout(written, what=f"the {fmt.what}")
    won = [s.winner for s in result.search.steps]
    counts = ", ".join(f"{m} {won.count(m)}" for m in sorted(set(won)))
    click.echo(
        f"wrote {'standard output' if to_stdout else result.out}: {result.n_frames} frames at "
        f"{result.fps:g} fps "
        f"({result.duration:.2f} s; steps won by {counts}) in {result.seconds['total']:.2f} s",
        err=to_stdout,
    )
    if render_to is not None:
        from .render import render_video

        # the words the match read, timed (plain text aligned); None with --no-text
        video = render_video(
            [written], render_to, audio=speech, words=result.words, log=lambda m: log.info(m)
        )
        click.echo(
            f"wrote {video.path}: {video.frames} frames, {video.duration:.2f} s", err=to_stdout
        )


def _stdout_is_terminal() -> bool:
    """Whether standard output is a terminal (where binary bytes would garble the screen)."""
    try:
        return sys.stdout.isatty()
    except (AttributeError, ValueError):  # None, or closed
        return False


def _fps_given() -> bool:
    """Whether the command line gave --fps (not its default)."""
    source = click.get_current_context().get_parameter_source("fps")
    return source is not None and source is not click.core.ParameterSource.DEFAULT


def _copy_to_stdout(path: Path, *, what: str) -> None:
    """Copy a finished file to standard output; a failed write (full disk, closed pipe) is one
    OutputError naming standard output, and nothing is left in Python's buffer to fail again."""
    import contextlib
    import os

    stream = sys.stdout.buffer
    try:
        sys.stdout.flush()  # anything printed before goes first
        with open(path, "rb") as fh:
            while chunk := fh.read(1 << 20):
                stream.write(chunk)
        stream.flush()
    except OSError as exc:
        # what could not be written stays buffered and the interpreter would try again at exit
        # (a second error): point the descriptor at /dev/null, as Python's docs advise for EPIPE
        with contextlib.suppress(OSError, ValueError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, stream.fileno())
            os.close(devnull)
        raise OutputError(
            f"{what} could not be written: {exc.strerror or exc}", path="standard output"
        ) from None


@main.command("match-many")
@click.argument("speech", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-d",
    "--out-dir",
    required=True,
    type=click.Path(path_type=Path),
    help="Folder for the outputs.",
)
@_format_option(
    "OUT_DIR/<stem>.bvh, .npz (BEAT2, from a BEAT2 database) or .vrma (VRM Animation).",
    default=FORMAT_NAMES[0],
)
@_match_options
@click.option("--traces", is_flag=True, help="Also write OUT_DIR/<stem>.trace.json for each.")
def match_many(
    speech: tuple[Path, ...],
    out_dir: Path,
    format_name: str,
    db: Path | None,
    traces: bool,
    **flags: object,
) -> None:
    """Generate gestures for every SPEECH file, loading the database and models once.

    Each recording's transcript is the file beside it with the same stem and the first of the
    suffixes .TextGrid, .tsv, .json, .txt that exists (none: audio only). OUT_DIR/<stem>.bvh
    (.npz, .vrma: --format) is exactly what `qpg match` writes for the same arguments. A
    recording that fails is reported and the others go on; the exit code is then 2.
    """
    from .match import RecordingResult
    from .match import match_many as match_recordings

    options = MatchOptions.from_outside(flags)  # once, before OUT_DIR or the database
    if options.target is not None and _fps_given():
        log.warning("--fps is not used with --target: the output has the target's frame rate")

    def say(outcome) -> None:  # each recording's line as soon as it is done
        if isinstance(outcome, RecordingResult):
            result, words = outcome.result, outcome.transcript
            click.echo(
                f"wrote {result.out}: {result.n_frames} frames ({result.duration:.2f} s), "
                f"transcript {words.name if words is not None else 'none'}, "
                f"{result.seconds['total']:.2f} s"
            )
        else:
            click.echo(f"error: {outcome.message}", err=True)

    report = match_recordings(
        speech,
        out_dir=out_dir,
        db=db,
        options=options,
        format=format_name,
        traces=traces,
        debug=bool(click.get_current_context().obj.get("debug")),  # --debug: tracebacks
        on_done=say,
    )
    if report.failures:
        failed = ", ".join(str(f.speech) for f in report.failures)
        raise InputError(
            f"{len(report.failures)} of {len(speech)} recordings failed: {failed}",
            hint="see the error lines above",
        )


def _words(path: Path | None):
    if path is None:
        return None
    from .transcript import read_transcript

    transcript = read_transcript(path)
    return transcript if transcript.timed else None


@main.command()
@click.argument("motion", type=click.Path(path_type=Path))
@click.option("-o", "--out", type=click.Path(path_type=Path), help="Video (.mp4) or GIF to write.")
@click.option("--audio", type=click.Path(path_type=Path), help="Speech to mux into the video.")
@click.option(
    "--words", type=click.Path(path_type=Path), help="Timed transcript for the time line."
)
@click.option(
    "--compare", multiple=True, type=click.Path(path_type=Path), help="More BVH panels, in sync."
)
@click.option("--fps", default=30.0, show_default=True, help="Video frame rate.")
@click.option("--size", default="960x540", show_default=True, help="Video size WxH.")
@click.option("--gif", is_flag=True, help="Write an animated GIF (no audio).")
@click.option("--sheet", type=click.Path(path_type=Path), help="Also write a contact sheet PNG.")
def render(
    motion: Path,
    out: Path | None,
    audio: Path | None,
    words: Path | None,
    compare: tuple[Path, ...],
    fps: float,
    size: str,
    gif: bool,
    sheet: Path | None,
) -> None:
    """Render MOTION (a BVH) as a stick-figure video with its speech, or a contact sheet."""
    from .render import parse_size, render_sheet, render_video

    if out is None and sheet is None:
        raise InputError("nothing to write", hint="give -o OUT.mp4 and/or --sheet OUT.png")
    from .outputs import check_outputs

    compared = [("--compare", c) for c in compare]
    inputs = [("MOTION", motion), *compared, ("--audio", audio), ("--words", words)]
    check_outputs({"-o": out, "--sheet": sheet}, inputs)
    dims = parse_size(size)
    timed = _words(words)
    if out is not None:
        report = render_video(
            [motion, *compare],
            out,
            audio=audio,
            words=timed,
            fps=fps,
            size=dims,
            gif=gif,
            log=lambda m: log.info(m),
        )
        click.echo(f"wrote {report.path}: {report.frames} frames, {report.duration:.2f} s")
    if sheet is not None:
        path = render_sheet(motion, sheet, words=timed, log=lambda m: log.info(m))
        click.echo(f"wrote {path}")


@main.command("eval-plan")
@click.argument("db", type=click.Path(path_type=Path))
@click.argument("corpus", type=click.Path(path_type=Path))
@click.option(
    "--split",
    type=click.Choice(SPLITS[::-1]),  # test first: the usual choice
    default=DEFAULT_EVAL_SPLIT,
    show_default=True,
    help="Takes to evaluate on.",
)
@click.option(
    "--systems",
    default=",".join(SYSTEMS),
    show_default=True,
    help="Systems to run, separated by commas (gt is always run: it is the reference).",
)
@click.option("--seed", default=0, show_default=True, help="Seed of matching and of random.")
@click.option(
    "-d", "--out-dir", type=click.Path(path_type=Path), help="Output folder [out/<db stem>]."
)
@click.option(
    "--smplx-model",
    type=click.Path(path_type=Path),
    help="BEAT2: the SMPL-X model file, for takes whose body shape DB does not store.",
)
def eval_plan(
    db: Path,
    corpus: Path,
    split: str,
    systems: str,
    seed: int,
    out_dir: Path | None,
    smplx_model: Path | None,
) -> None:
    """Plan an evaluation: OUT/plan.json and OUT/eval.mk (one make target per system and take).

    CORPUS must be the folder DB was built from (checked by its fingerprint).
    """
    from .evaluate import plan_evaluation, write_plan

    plan = plan_evaluation(
        db,
        corpus,
        split=split,
        systems=[s.strip() for s in systems.split(",") if s.strip()],
        seed=seed,
        out_dir=out_dir,
        smplx_model=smplx_model,
        warn=lambda m: log.warning(m),
    )
    plan_path, makefile = write_plan(plan)
    click.echo(
        f"{plan_path}: {len(plan.takes)} {plan.split} takes x {len(plan.systems)} systems; "
        f"run them with: make -f {makefile} QPG=qpg -j2"
    )


@main.command("eval-take")
@click.argument("plan", type=click.Path(path_type=Path))
@click.argument("system")
@click.argument("stem")
def eval_take(plan: Path, system: str, stem: str) -> None:
    """Run one SYSTEM of an evaluation PLAN on one take (OUT/SYSTEM/STEM.bvh)."""
    from .evaluate import run_take

    out = run_take(plan, system, stem, warn=lambda m: log.warning(m))
    click.echo(f"wrote {out}")


def _score_option(name: str, **kwargs):
    """An option of ``qpg score`` whose default is the ScoreParams field of its name."""
    default = SCORE_DEFAULTS[name.removeprefix("--").replace("-", "_")]
    if default is not None and not kwargs.get("is_flag"):
        kwargs["show_default"] = True
    return click.option(name, default=default, **kwargs)


@main.command()
@click.argument("gt_dir", type=click.Path(path_type=Path))
@click.argument("pred_dirs", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option(
    "-o", "--out", "out_dir", type=click.Path(path_type=Path), help="Results folder [GT_DIR/..]."
)
@click.option(
    "--audio-dir", type=click.Path(path_type=Path), help="<take>.wav speech [GT_DIR if it has any]."
)
@click.option(
    "--plan",
    type=click.Path(path_type=Path),
    help="Evaluation plan: the FGD extractor is trained on its database's training takes.",
)
@click.option(
    "--extractor",
    type=click.Path(path_type=Path),
    help="FGD extractor file, reused when it matches [<results folder>/fgd_extractor.h5].",
)
@click.option(
    "--smplx-model",
    type=click.Path(path_type=Path),
    help="SMPL-X model file: the skeleton of BEAT2 npz files [the --plan database's shapes].",
)
@_score_option("--fps", help="Frame rate of every metric.")
@_score_option(
    "--bones",
    type=click.Choice(BONES),
    help="Forward kinematics on the reference take's bone lengths, or each file's own.",
)
@_score_option("--clip-length", help="FGD clip length (frames).")
@_score_option("--clip-stride", help="FGD clip stride (frames).")
@_score_option("--min-std", help="FGD z-score std floor (cm).")
@_score_option("--bin-width", help="Speed histogram bin (cm/s).")
@_score_option("--max-speed", help="Top histogram edge (cm/s).")
@_score_option("--clip-overflow", is_flag=True, help="Count faster speeds in the last bin.")
@_score_option("--per-joint", is_flag=True, help="Hellinger per joint, then averaged.")
@_score_option("--sigma", help="BeatAlign tolerance (s).")
@_score_option("--order", type=int, help="BeatAlign minimum half-width in frames [7·fps/30].")
@_score_option("--min-speed", help="BeatAlign beat speed floor.")
@_score_option("--trim", help="BeatAlign: seconds cut at ends.")
@_score_option("--shifts", help="BeatAlign null: time shifts.")
@_score_option("--min-shift", help="BeatAlign null: min shift (s).")
@_score_option("--seed", help="Seed of the shifts and the extractor.")
@_score_option("--fgd-epochs", help="FGD extractor epochs.")
@_score_option("--fgd-batch", help="FGD extractor batch size.")
@_score_option("--fgd-lr", help="FGD extractor learning rate.")
@_score_option("--fgd-latent", help="FGD feature size.")
@_score_option("--fgd-train-stride", type=int, help="FGD training clip stride [--clip-stride].")
def score(
    gt_dir: Path,
    pred_dirs: tuple[Path, ...],
    out_dir: Path | None,
    audio_dir: Path | None,
    plan: Path | None,
    extractor: Path | None,
    smplx_model: Path | None,
    **options,
) -> None:
    """Score folders of BVH or BEAT2 npz (one per system) against GT_DIR: FGD, Hellinger, ...

    Every GT_DIR/<take>.bvh (or .npz) needs a <take>.bvh or .npz of the same skeleton in each
    PRED_DIR. Writes results.json, results.md, results.txt and speed_<system>.png into the
    results folder.
    """
    from .evaluate import ScoreParams, format_table, score_and_write

    if log.level > logging.INFO:
        log.setLevel(logging.INFO)  # say when the FGD extractor is trained or reused
    result, written = score_and_write(
        gt_dir,
        list(pred_dirs),
        out_dir=out_dir,
        audio_dir=audio_dir,
        plan=plan,
        extractor=extractor,
        params=ScoreParams(**options),
        smplx_model=smplx_model,
    )
    for line in format_table(result):
        click.echo(line)
    click.echo(f"wrote {written[-1]} and {len(written) - 1} more files in {written[-1].parent}")


@main.command("eval-summary")
@click.argument("results", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--system", default="full", show_default=True, help="System to compare.")
@click.option("--baseline", default="random", show_default=True, help="System to compare with.")
@click.option("-o", "--out", type=click.Path(path_type=Path), help="Also write this JSON file.")
def eval_summary(results: tuple[Path, ...], system: str, baseline: str, out: Path | None) -> None:
    """Mean ± std of the scores of several runs of one evaluation (e.g. seeds), and how often
    SYSTEM beats BASELINE. RESULTS are results.json files or the folders holding them."""
    import json

    from .atomic import atomic_text, check_writable
    from .evaluate import format_summary, summarize_runs
    from .outputs import check_outputs

    if out is not None:
        read = [("RESULTS", r / "results.json" if r.is_dir() else r) for r in results]
        check_outputs({"-o": out}, read)
        check_writable(out)
    summary = summarize_runs(results, system=system, baseline=baseline)
    for line in format_summary(summary):
        click.echo(line)
    if out is not None:
        with atomic_text(out) as fh:
            fh.write(json.dumps(summary, indent=1) + "\n")
        click.echo(f"wrote {out}")


@main.command()
@click.option("--db", type=click.Path(path_type=Path), help="Database [$QPG_DB or db/*.h5].")
@click.option(
    "--host",
    default="127.0.0.1",
    show_default=True,
    help="Address to listen on (0.0.0.0: every interface).",
)
@click.option("--port", default=8000, show_default=True, help="Port (0: any free one).")
@click.option("--workers", default=1, show_default=True, help="Worker processes.")
@click.option("--max-seconds", default=300.0, show_default=True, help="Longest recording (s).")
@click.option("--max-upload-mb", default=50.0, show_default=True, help="Largest request (MiB).")
@click.option(
    "--queue", default=8, show_default=True, help="Requests waiting per worker (503 beyond)."
)
@click.option(
    "--shutdown-timeout",
    default=30.0,
    show_default=True,
    metavar="SECONDS",
    help="On SIGTERM or Ctrl-C, how long the requests in flight get to finish; those still "
    "open then (a client stalled mid-upload, say) get 503 and are closed.",
)
def serve(
    db: Path | None,
    host: str,
    port: int,
    workers: int,
    max_seconds: float,
    max_upload_mb: float,
    queue: int,
    shutdown_timeout: float,
) -> None:
    """Serve gestures over HTTP, with a page to try and watch them at http://HOST:PORT/.

    POST /v1/match takes the form fields speech, transcript and the options of qpg match
    (seed, fps, no_audio, no_text, no_phase, ...; target as a file) and returns the BVH
    (?format=npz or vrma: that file's bytes); see /docs. SIGTERM or Ctrl-C
    lets the requests in flight finish (for at most --shutdown-timeout seconds), then exits 0.
    """
    from .serve import serve as run_server

    run_server(
        db,
        host=host,
        port=port,
        workers=workers,
        max_seconds=max_seconds,
        max_upload_mb=max_upload_mb,
        queue=queue,
        shutdown_timeout=shutdown_timeout,
        echo=lambda line: click.echo(line, err=True),
        log_level="debug" if log.level <= logging.DEBUG else "info",
    )


@main.command()
@click.argument("source", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="Output: .bvh (from a BEAT2 npz) or .npz (from such a BVH).",
)
@click.option(
    "--smplx-model",
    type=click.Path(path_type=Path),
    help="SMPL-X model file SMPLX_NEUTRAL_2020.npz (the bone lengths; needed from an npz).",
)
@click.option(
    "--betas",
    "betas_from",
    type=click.Path(path_type=Path),
    help="Use the body shape of this BEAT2 npz [npz -> BVH: the take's; BVH -> npz: zeros].",
)
@click.option(
    "--neutral-shape", is_flag=True, help="Use the mean body shape, as the GENEA converter does."
)
def convert(
    source: Path, out: Path, smplx_model: Path | None, betas_from: Path | None, neutral_shape: bool
) -> None:
    """Convert a BEAT2 motion npz (SMPL-X) to BVH, or such a BVH back to a BEAT2 npz.

    The BVH has a zero-rotation root above the pelvis, centimetres and ZXY Euler angles at
    30 fps (the GENEA Leaderboard converter's conventions); see docs/beat2.md.
    """
    from .atomic import check_writable
    from .outputs import check_outputs
    from .smplx.convert import convert_motion, output_kind

    output_kind(out)
    check_outputs(
        {"-o": out}, {"SOURCE": source, "--smplx-model": smplx_model, "--betas": betas_from}
    )
    check_writable(out)
    report = convert_motion(
        source, out, smplx_model=smplx_model, betas_from=betas_from, neutral_shape=neutral_shape
    )
    click.echo(
        f"wrote {report.out}: {report.frames} frames at {report.fps:g} fps "
        f"({report.duration:.3f} s), {report.shape}"
    )


@main.command("retarget")
@click.argument("motion", type=click.Path(path_type=Path))
@click.option(
    "-o",
    "--out",
    required=True,
    type=click.Path(path_type=Path),
    help="BVH to write, or a .vrma (VRM Animation, for any VRM 1.0 avatar).",
)
@click.option(
    "--target",
    type=click.Path(path_type=Path),
    help="The character's BVH: its skeleton, rest pose, joint names, channel orders and frame "
    "rate are written (its motion is not read).",
)
@click.option(
    "--joint-map",
    type=click.Path(path_type=Path),
    help="Which joint is which humanoid bone, one '<joint> <bone>' line each, for a skeleton no "
    "built-in table names (the target's, or MOTION's without --target; docs/retarget.md).",
)
@click.option("--in-place", is_flag=True, help="Keep the hips still and the legs at rest.")
def retarget_command(
    motion: Path, out: Path, target: Path | None, joint_map: Path | None, in_place: bool
) -> None:
    """Put MOTION (a BVH, e.g. what qpg match wrote) on another character, in place, or as VRM
    Animation.

    Joints are paired by built-in name tables (BEAT and ZEGGS, Mixamo, SMPL-X, VRM, Unity,
    Unreal) or --joint-map; the rest poses are aligned bone by bone (T-pose, A-pose, ...).
    """
    from .retarget import retarget_file

    report = retarget_file(motion, out=out, target=target, joint_map=joint_map, in_place=in_place)
    click.echo(
        f"wrote {report.out}: {report.n_frames} frames at {report.fps:g} fps, "
        f"{report.paired} bones paired ({report.names} names, {report.joints} joints)"
        + (", in place" if in_place else "")
    )
