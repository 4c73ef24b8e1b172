"""``build_database``: check the settings, find and split the takes, run the stages, write.

The build works in the scratch folder ``<db>.partial`` (:mod:`.scratch`), runs the stages
(:mod:`.stages`) and writes the final file fresh (:mod:`.final`). A build that fails before any
stage finished removes its scratch folder; otherwise the error says what it kept for
``--resume``. A write that fails (full disk, file size limit), of a scratch file, a checkpoint or
the database, is the one error line of any output (:func:`~qpg_cli.atomic.write_error`). A
Ctrl-C stops it at the next safe point (:mod:`.interrupt`). With ``models_from`` the models of
another database are reused (:mod:`.source`). A BEAT2 root
(:func:`~qpg_cli.corpus_beat2.is_beat2_root`) is read with the SMPL-X model file
(:mod:`.takes`) and gives a database of the ``beat2`` layout (:mod:`qpg_cli.layout`).
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import torch

from ..atomic import check_writable, make_folders, write_error
from ..constants import (
    AUDIO_TOKENS,
    DEFAULT_DEVICE,
    DEFAULT_PRESET,
    DEFAULT_SPLIT_RULE,
    DEVICES,
    FEATURE_FPS,
    FRAMES_PER_CODE,
    SPLIT_RULES,
    SPLITS,
)
from ..corpus import Take, corpus_fingerprint, discover_takes, split_takes
from ..corpus_beat2 import SPLIT_FILE, discover_beat2, is_beat2_root
from ..errors import CorpusError, InputError, OutputError, QpgError, check_seed
from ..layout import BEAT, BEAT2, BodyLayout
from ..models.training import deterministic_cuda, torch_threads
from ..outputs import check_outputs
from ..smplx.model import load_smplx_model
from ..text import MODEL_NAME
from .final import write_final
from .interrupt import deferred_interrupt
from .presets import PRESETS, Preset
from .scratch import Scratch
from .source import ModelSource
from .stages import BuildReport, StageContext, run_stages
from .takes import take_skeleton, with_rest_joints

log = logging.getLogger("qpg")


def default_output(corpus: str | os.PathLike[str]) -> Path:
    """``db/<corpus folder name>.h5``."""
    return Path("db") / f"{Path(corpus).resolve().name}.h5"


def build_database(
    corpus: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    speakers: list[int] | None = None,
    types: tuple[int, ...] | None = None,
    split: str | os.PathLike[str] | None = None,
    preset: str | None = None,
    epochs: int | None = None,
    audio_tokens: str | None = None,
    device: str = DEFAULT_DEVICE,
    seed: int = 0,
    resume: bool = False,
    compat_euler: bool = False,
    workers: int | None = None,
    progress: bool = True,
    warn: Callable[[str], None] | None = None,
    models_from: str | os.PathLike[str] | None = None,
    smplx_model: str | os.PathLike[str] | None = None,
    additional: bool = False,
) -> BuildReport:
    """Build a gesture database from a corpus folder.

    Parameters
    ----------
    corpus : path
        A folder of takes in BEAT layout (BVH + wav, TextGrid optional), or a BEAT2 root
        (``smplxflame_30/``, ``wave16k/``, ``textgrid/``, ``train_test_split.csv``).
    out : path, optional
        Database file; default ``db/<corpus folder name>.h5``. Checked for writability first.
    speakers, types : filters on the BEAT names (default: every speaker; type 0 = speech for
        BEAT, every type for BEAT2, whose csv splits speech and conversation takes alike).
    split : {"beat", "qpgesture"} or a split-file path, optional
        Default ``"beat"``; for a BEAT2 root, its ``train_test_split.csv``.
    preset : {"tiny", "cpu", "paper"}, optional
        Default ``"cpu"``; with ``models_from``, the source's (and none may be given).
    epochs : int, optional
        Overrides the preset's VQ-VAE epochs (the PAE gets half as many, at least 1), and its
        training budget: these epochs are trained whatever the corpus size.
    audio_tokens : {"stroke", "kmeans"}, optional
        Overrides the preset's audio tokenizer (default ``"stroke"``): see
        :mod:`qpg_cli.tokens.stroke` and :mod:`qpg_cli.tokens.kmeans`.
    device : {"cpu", "cuda", "auto"}
        Where the models train (``"auto"``: CUDA when torch sees a device, else the CPU). CPU
        builds are byte-identical on any machine (one torch thread); CUDA builds repeat on one
        GPU and software stack (:func:`~qpg_cli.models.training.deterministic_cuda`) but differ
        from CPU builds in the last bits of the weights, and so in some codes.
    seed : int
        Seeds every random choice of the build.
    resume : bool
        Reuse the finished stages of an interrupted build with the same settings.
    compat_euler : bool
        Read rotation channels the way the reference did (file columns as ZXY).
    workers : int, optional
        Feature worker processes (default: up to 2).
    progress : bool
        Show progress bars.
    warn : callable(str), optional
        Receives each warning (default: the ``qpg`` logger).
    models_from : path, optional
        A database whose VQ-VAE, phase autoencoder, normalisation and audio tokenizer this build
        reuses instead of training its own (checked: same schema, feature layout and skeleton);
        only this corpus's takes are encoded and indexed. Recorded in the config as
        ``models_from`` (path, corpus fingerprint, digest of the models).
    smplx_model : path, optional
        The SMPL-X model file (``SMPLX_NEUTRAL_2020.npz``): needed for a BEAT2 root, whose bone
        lengths it gives; the database keeps what matching needs of it.
    additional : bool
        BEAT2: train on the csv's ``additional`` takes too (left out by default).

    Returns
    -------
    BuildReport
    """
    warn = warn or (lambda msg: log.warning(msg))
    check_seed(seed)
    if models_from is not None:
        given = [
            name
            for name, value in (
                ("--preset", preset),
                ("--epochs", epochs),
                ("--audio-tokens", audio_tokens),
            )
            if value is not None
        ]
        if given:
            raise InputError(
                f"{given[0]} cannot be given with --models-from: the models, and the settings "
                "they were trained with, come from that database",
                hint=f"leave out {' and '.join(given)}",
            )
    hyper_parameters = _hyper_parameters(preset, epochs=epochs, audio_tokens=audio_tokens)
    device = _resolve_device(device)
    if not Path(corpus).is_dir():  # before the output's checks: the corpus error comes first
        raise CorpusError("is not a folder", path=corpus, hint="give the corpus root folder")
    out_path = check_writable(out if out is not None else default_output(corpus))
    corpus = Path(corpus)

    layout = BEAT2 if is_beat2_root(corpus) else BEAT
    model_file = None
    if layout == BEAT2:
        model = load_smplx_model(smplx_model)  # one line saying where to get it when missing
        model_file = model.path
        takes, csv_split = discover_beat2(
            corpus, speakers=speakers, types=types, additional=additional, warn=warn
        )
        takes = with_rest_joints(takes, model)
        if types is None:
            types = tuple(sorted({take.name.type for take in takes if take.name is not None}))
        if split is None:
            split = str(corpus / SPLIT_FILE)
            splits = {
                part: [take for take in takes if csv_split[take.stem] == part]
                for part in (*SPLITS, "unused")
            }
        else:
            splits = split_takes(takes, rule=split, warn=warn)
    else:
        for given, option in ((smplx_model, "--smplx-model"), (additional or None, "--additional")):
            if given is not None:
                warn(f"{corpus}: not a BEAT2 folder (no smplxflame_30/), so {option} is not used")
        types = (0,) if types is None else types
        split = DEFAULT_SPLIT_RULE if split is None else split
        takes = discover_takes(corpus, speakers=speakers, types=types, warn=warn)
        splits = split_takes(takes, rule=split, warn=warn)
    # before any training: the database may not be one of the corpus files or the split file
    check_outputs(
        {"database": out_path},
        [
            ("corpus", path)
            for take in takes
            for path in (take.bvh, take.npz, take.wav, take.transcript)
        ]
        + [("split", split if split not in SPLIT_RULES else None)]
        + [("--models-from", models_from), ("--smplx-model", model_file)],
    )
    if not splits.get("train"):
        raise CorpusError(
            f"no training takes after the {str(split)!r} split "
            f"(speakers {speakers or 'all'}, types {list(types)})",
            path=corpus,
            hint="check the names and the --split rule, or give a split file",
        )
    ordered: list[tuple[str, Take]] = [
        (part, take) for part in SPLITS for take in splits.get(part, [])
    ]
    source = None
    if models_from is not None:
        source = ModelSource.open(models_from, compat_euler=compat_euler, layout=layout)
        try:
            first_train = next(take for part, take in ordered if part == "train")
            source.check_skeleton(take_skeleton(first_train), where=first_train.motion_file)
        except BaseException:
            source.close()
            raise
        hyper_parameters = source.preset
        preset = str(source.db.config.get("preset", "?"))
    try:
        return _build(
            corpus,
            out_path,
            ordered,
            source=source,
            preset=preset or DEFAULT_PRESET,
            hyper_parameters=hyper_parameters,
            split=split,
            speakers=speakers,
            types=types,
            compat_euler=compat_euler,
            layout=layout,
            additional=additional and layout == BEAT2,
            device=device,
            seed=seed,
            resume=resume,
            workers=workers,
            progress=progress,
            warn=warn,
        )
    finally:
        if source is not None:
            source.close()


def _hyper_parameters(
    preset: str | None, *, epochs: int | None, audio_tokens: str | None
) -> Preset:
    """The preset's hyper-parameters with the ``--epochs`` and ``--audio-tokens`` overrides."""
    preset = preset or DEFAULT_PRESET
    if preset not in PRESETS:
        raise InputError(f"unknown preset {preset!r}", hint=f"choose one of {', '.join(PRESETS)}")
    hyper_parameters = PRESETS[preset]
    if epochs is not None:
        if epochs < 1:
            raise InputError(f"--epochs must be at least 1, not {epochs}")
        # epochs asked for are trained whatever the corpus size: no budget
        hyper_parameters = replace(
            hyper_parameters,
            vq_epochs=epochs,
            pae_epochs=max(1, epochs // 2),
            vq_max_windows=None,
            pae_max_windows=None,
        )
    if audio_tokens is not None:
        if audio_tokens not in AUDIO_TOKENS:
            raise InputError(
                f"unknown audio tokenizer {audio_tokens!r}", hint=f"use {' or '.join(AUDIO_TOKENS)}"
            )
        hyper_parameters = replace(hyper_parameters, audio_tokens=audio_tokens)
    return hyper_parameters


def _resolve_device(device: str) -> str:
    """``cpu`` or ``cuda``: ``auto`` is CUDA when torch sees a device."""
    if device not in DEVICES:
        raise InputError(f"unknown device {device!r}", hint=f"use {' or '.join(DEVICES)}")
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
        log.info("device   auto: %s", "cuda" if device == "cuda" else "cpu (no CUDA device)")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for but no CUDA device is available")
    return device


def _build(
    corpus: Path,
    out_path: Path,
    ordered: list[tuple[str, Take]],
    *,
    source: ModelSource | None,
    preset: str,
    hyper_parameters: Preset,
    split: str | os.PathLike[str],
    speakers: list[int] | None,
    types: tuple[int, ...],
    compat_euler: bool,
    layout: BodyLayout,
    additional: bool,
    device: str,
    seed: int,
    resume: bool,
    workers: int | None,
    progress: bool,
    warn: Callable[[str], None],
) -> BuildReport:
    """Run the stages in the scratch folder and write the database (after the checks)."""
    config = {
        "preset": preset,
        "hyper_parameters": asdict(hyper_parameters),
        "seed": seed,
        "split": str(split),
        "speakers": speakers,
        "types": list(types),
        "compat_euler": compat_euler,
        "feature_fps": FEATURE_FPS,
        "frames_per_code": FRAMES_PER_CODE,
        "text_model": MODEL_NAME,
        "fingerprint": corpus_fingerprint([take for _, take in ordered]),
        "takes": {part: sum(1 for p, _ in ordered if p == part) for part in SPLITS},
        # the layout's joints (none for BEAT: its databases are as they were before BEAT2)
        **layout.config(),
    }
    if layout == BEAT2:
        # BEAT2's hand poses are relative to a flat hand (measured: docs/beat2.md)
        config["flat_hand_mean"] = True
        if additional:
            config["additional"] = True
    if source is not None:
        config["models_from"] = source.provenance
    report = BuildReport(path=out_path)
    report.takes = dict(config["takes"])
    torch.manual_seed(seed)
    determinism = deterministic_cuda() if device == "cuda" else contextlib.nullcontext()
    with (
        torch_threads(1 if device == "cpu" else None, flush_denormal=True),
        determinism,
        deferred_interrupt() as stop,
    ):
        # the device too: a resumed training must continue on the kind it started on
        make_folders(out_path)  # the scratch files and the lock go beside the database
        try:
            scratch = Scratch(out_path, {**config, "device": device}, resume=resume)  # or refuses
        except Exception as exc:  # it removed what it made
            partial = out_path.with_name(out_path.name + ".partial")
            error = write_error(exc, path=out_path, written=partial)
            if error is None:
                raise
            raise error from None
        stop.checks.append(scratch.check_writes)
        try:
            run_stages(
                StageContext(
                    scratch=scratch,
                    takes=ordered,
                    preset=hyper_parameters,
                    config=config,
                    report=report,
                    device=device,
                    seed=seed,
                    workers=workers,
                    progress=progress,
                    warn=warn,
                    stop=stop,
                    source=source,
                )
            )
            stop.check()
            write_final(scratch, out_path, ordered, config, warn=warn)
        except BaseException as exc:
            error = _abort(scratch, exc, out_path, warn=warn)
            if error is not None:
                raise error from None
            raise
    scratch.remove()
    return report


def _abort(
    scratch: Scratch, exc: BaseException, out_path: Path, *, warn: Callable[[str], None]
) -> OutputError | None:
    """After ``exc``: keep what ``--resume`` can use and add what was kept to the error line.

    Returns the error to raise instead of ``exc`` when ``exc`` comes of a failed write (full
    disk, file size limit), which names the database as any output's failed write does; None
    to raise ``exc``.
    """
    # a failed write to the stage's file is the cause of whatever followed it
    cause = scratch.write_failure() or exc
    error = write_error(cause, path=out_path, written=scratch.writing or scratch.path)
    kept = scratch.abort(
        interrupted=isinstance(exc, KeyboardInterrupt), write_failed=error is not None
    )
    told = exc if error is None else error
    if kept is not None:
        note = f"{scratch.path} keeps {kept}: the same command with --resume continues"
    elif error is not None:
        note = "no stage had finished: --resume has nothing to continue"
    else:
        return None
    if isinstance(told, QpgError):  # its one line says so
        told.hint = f"{told.hint}; {note}" if told.hint else note
    else:
        warn(note)
    return error
