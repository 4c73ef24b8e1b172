"""``qpg inspect`` on BEAT2: a motion npz, or a BEAT2 root folder (:mod:`qpg_cli.corpus_beat2`).

A folder scan stays fast: each motion file is checked from its headers
(:func:`~qpg_cli.smplx.beat2_npz.beat2_frames`: keys, shapes, dtypes, 30 fps), each audio file
from its header; a single npz is read and checked fully (finite values too).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from pathlib import Path

from ..audio import audio_info
from ..constants import SPLITS
from ..corpus import LENGTH_TOLERANCE_S
from ..corpus_beat2 import SPLIT_FILE, scan_beat2, split_counts
from ..errors import QpgError
from ..smplx.beat2_npz import BEAT2_FPS, beat2_frames, read_beat2_npz
from ..smplx.joints import NUM_JOINTS
from .paths import _listed, _plural

Report = Callable[[str], None]


def inspect_beat2_file(path: Path, *, add: Report) -> None:
    """Report on one BEAT2 motion npz (read and validated fully)."""
    take = read_beat2_npz(path)
    add(f"{path}: BEAT2 motion (SMPL-X npz)")
    add(
        f"  frames: {take.num_frames} at {BEAT2_FPS} fps ({take.duration:.3f} s), "
        f"{NUM_JOINTS} joints"
    )
    faces = "none" if take.expressions is None else f"{take.expressions.shape[1]} per frame"
    add(
        f"  betas: {take.betas.size}, expressions: {faces}, model: {take.model}, "
        f"gender: {take.gender}"
    )


def inspect_beat2_folder(root: Path, *, add: Report, warning: Report) -> None:
    """Report on a BEAT2 root: takes per speaker and type, the csv's split, missing files,
    motion frames and lengths against the audio."""
    pending: list[str] = []  # the scan's warnings, said after the folder's first line
    takes = scan_beat2(root, warn=pending.append)
    complete = [t for t in takes if t.complete]
    with_text = sum(t.transcript is not None for t in takes)
    add(
        f"{root}: BEAT2 corpus folder (SMPL-X motion), {_plural(len(takes), 'take')} "
        f"({len(complete)} with motion and audio, {with_text} with a transcript)"
    )
    for message in pending:
        warning(message)
    if not takes:
        warning(f"{root}: no .npz or .wav file found in smplxflame_30/ or wave16k/")
        return
    per_speaker: dict[int, Counter] = {}
    names: dict[int, str] = {}
    for t in takes:
        if t.name is not None:
            per_speaker.setdefault(t.name.speaker, Counter())[t.name.type] += 1
            names.setdefault(t.name.speaker, t.name.name)
    for spk in sorted(per_speaker):
        types = ", ".join(
            f"type {k}: {_plural(n, 'take')}" for k, n in sorted(per_speaker[spk].items())
        )
        add(f"  speaker {spk} {names[spk]}: {types}")
    unparsed = [t.stem for t in takes if t.name is None]
    if unparsed:
        add(f"  other names: {_plural(len(unparsed), 'take')} ({_listed(unparsed)})")
    counts = split_counts(takes)
    additional = sum(t.complete and t.listed == "unused" for t in takes)
    shown = ", ".join(f"{k} {counts[k]}" for k in (*SPLITS, "unused"))
    add(f"  split ({SPLIT_FILE}, complete takes): {shown} ({additional} additional, left out)")
    for what, missing in (
        ("motion", [t.stem for t in takes if t.npz is None]),
        ("audio", [t.stem for t in takes if t.wav is None]),
        ("transcript", [t.stem for t in takes if t.transcript is None]),
    ):
        if missing:
            add(f"  missing {what}: {_plural(len(missing), 'take')} ({_listed(missing)})")
    frames = agree = checked = 0
    for t in complete:
        assert t.npz is not None and t.wav is not None
        try:
            n = beat2_frames(t.npz)
            sound = audio_info(t.wav)
        except QpgError as exc:
            warning(f"take {t.stem}: {exc}")
            continue
        checked += 1
        frames += n
        seconds = n / BEAT2_FPS
        if abs(sound.duration - seconds) > LENGTH_TOLERANCE_S:
            warning(
                f"take {t.stem}: audio {sound.duration:.3f} s vs motion {seconds:.3f} s "
                f"({n} frames at {BEAT2_FPS} fps), {abs(sound.duration - seconds):.3f} s apart"
            )
        else:
            agree += 1
    if complete:
        add(
            f"  motion: {frames} frames at {BEAT2_FPS} fps ({frames / BEAT2_FPS:.3f} s) in "
            f"{_plural(checked, 'take')}"
        )
        add(
            f"  lengths: {agree} of {_plural(len(complete), 'take')} have audio and motion "
            f"within {LENGTH_TOLERANCE_S:g} s"
        )
