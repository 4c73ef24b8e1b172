"""``build_database``: check the settings, find and split the takes, run the stages, write.

The build works in the scratch folder ``<db>.partial`` (:mod:`.scratch`), runs the stages
(:mod:`.stages`) and writes the final file fresh (:mod:`.final`). A build that fails before any
stage finished removes its scratch folder; otherwise the error says what it kept for
``--resume``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import torch

from ..atomic import check_writable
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
from ..errors import CorpusError, InputError, QpgError, check_seed
from ..models.training import torch_threads
from ..outputs import check_outputs
from ..text import MODEL_NAME
from .final import write_final
from .presets import PRESETS
from .scratch import Scratch
from .stages import BuildReport, StageContext, run_stages

log = logging.getLogger("qpg")


def default_output(corpus: str | os.PathLike[str]) -> Path:
    """``db/<corpus folder name>.h5``."""
    return Path("db") / f"{Path(corpus).resolve().name}.h5"


def build_database(
    corpus: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    speakers: list[int] | None = None,
    types: tuple[int, ...] = (0,),
    split: str = DEFAULT_SPLIT_RULE,
    preset: str = DEFAULT_PRESET,
    epochs: int | None = None,
    audio_tokens: str | None = None,
    device: str = DEFAULT_DEVICE,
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
        :mod:`qpg_cli.tokens.stroke` and :mod:`qpg_cli.tokens.kmeans`.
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
    hyper_parameters = PRESETS[preset]
    if epochs is not None:
        if epochs < 1:
            raise InputError(f"--epochs must be at least 1, not {epochs}")
        hyper_parameters = replace(
            hyper_parameters, vq_epochs=epochs, pae_epochs=max(1, epochs // 2)
        )
    if audio_tokens is not None:
        if audio_tokens not in AUDIO_TOKENS:
            raise InputError(
                f"unknown audio tokenizer {audio_tokens!r}", hint=f"use {' or '.join(AUDIO_TOKENS)}"
            )
        hyper_parameters = replace(hyper_parameters, audio_tokens=audio_tokens)
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda was asked for but no CUDA device is available")
    if device not in DEVICES:
        raise InputError(f"unknown device {device!r}", hint=f"use {' or '.join(DEVICES)}")
    if not Path(corpus).is_dir():  # before check_writable, which creates the output's folder
        raise CorpusError("is not a folder", path=corpus, hint="give the corpus root folder")
    out_path = check_writable(out if out is not None else default_output(corpus))
    corpus = Path(corpus)

    takes = discover_takes(corpus, speakers=speakers, types=types, warn=warn)
    splits = split_takes(takes, rule=split, warn=warn)
    # before any training: the database may not be one of the corpus files or the split file
    check_outputs(
        {"database": out_path},
        [("corpus", path) for take in takes for path in (take.bvh, take.wav, take.transcript)]
        + [("split", split if split not in SPLIT_RULES else None)],
    )
    if not splits.get("train"):
        raise CorpusError(
            f"no training takes after the {split!r} split "
            f"(speakers {speakers or 'all'}, types {list(types)})",
            path=corpus,
            hint="check the names and the --split rule, or give a split file",
        )
    ordered: list[tuple[str, Take]] = [
        (part, take) for part in SPLITS for take in splits.get(part, [])
    ]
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
        "takes": {part: len(splits.get(part, [])) for part in SPLITS},
    }
    report = BuildReport(path=out_path)
    report.takes = dict(config["takes"])
    torch.manual_seed(seed)
    with torch_threads(1 if device == "cpu" else None, flush_denormal=True):
        scratch = Scratch(out_path, config, resume=resume)  # takes <db>.lock, or refuses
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
                )
            )
            write_final(scratch, out_path, ordered, config, warn=warn)
        except BaseException as exc:
            kept = scratch.abort(interrupted=isinstance(exc, KeyboardInterrupt))
            if kept is not None:
                note = f"{scratch.path} keeps {kept}: the same command with --resume continues"
                if isinstance(exc, QpgError):  # its one line says so
                    exc.hint = f"{exc.hint}; {note}" if exc.hint else note
                else:
                    warn(note)
            raise
    scratch.remove()
    return report
