"""Writing the demo corpus: each take's BVH, WAV and TextGrid, atomically, after output checks.

Every output path is checked before the first file is written (a folder, device or FIFO among
them is refused), and each file replaces its old version atomically. ``layout="beat2"`` writes
the same takes in BEAT2's folders, the motion on SMPL-X (:mod:`.beat2`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import soundfile as sf

from ..atomic import atomic_path, atomic_text, check_writable
from ..bvh import BvhMotion, write_bvh
from ..constants import CORPUS_LAYOUTS, SAMPLE_RATE
from ..corpus_beat2 import AUDIO_DIR, MOTION_DIR, SPLIT_FILE, TEXT_DIR
from ..errors import CorpusError
from ..outputs import check_outputs
from ..smplx.beat2_npz import write_beat2_npz
from ..transcript import write_textgrid
from .beat2 import beat2_motion, speaker_betas
from .motion import demo_skeleton, synthesize_motion
from .plan import TakePlan, check_length_and_seed, demo_stem, demo_takes, plan_take
from .speakers import SPEAKERS
from .speech import synthesize_speech

FRAME_TIME_TEXT = "0.008333"
"""The ``Frame Time:`` line of the demo BVH files, as BEAT writes it."""


def _write_wav(path: Path, y: np.ndarray, *, sr: int) -> None:
    pcm = np.round(np.clip(y, -1.0, 1.0) * 32767.0).astype(np.int16)
    with atomic_path(path) as tmp:
        sf.write(tmp, pcm, sr, format="WAV", subtype="PCM_16")


def write_demo_take(plan: TakePlan, folder: str | os.PathLike[str]) -> Path:
    """Write one take's ``.bvh``, ``.wav`` and ``.TextGrid`` into ``folder``; return the stem."""
    folder = Path(folder)
    stem = folder / plan.stem
    motion = BvhMotion(
        demo_skeleton(plan.speaker),
        float(FRAME_TIME_TEXT),
        synthesize_motion(plan).astype(np.float32),
        frame_time_text=FRAME_TIME_TEXT,
    )
    write_bvh(stem.with_suffix(".bvh"), motion)
    _write_wav(stem.with_suffix(".wav"), synthesize_speech(plan), sr=SAMPLE_RATE)
    write_textgrid(stem.with_suffix(".TextGrid"), plan.transcript, xmax=plan.seconds)
    return stem


def write_demo_take_beat2(
    plan: TakePlan, root: str | os.PathLike[str], *, betas: np.ndarray
) -> Path:
    """Write one take's npz, wav and TextGrid into the BEAT2 folders of ``root``; return the
    stem in ``smplxflame_30/`` (without extension)."""
    root = Path(root)
    write_beat2_npz(root / MOTION_DIR / f"{plan.stem}.npz", beat2_motion(plan, betas=betas))
    _write_wav(root / AUDIO_DIR / f"{plan.stem}.wav", synthesize_speech(plan), sr=SAMPLE_RATE)
    write_textgrid(root / TEXT_DIR / f"{plan.stem}.TextGrid", plan.transcript, xmax=plan.seconds)
    return root / MOTION_DIR / plan.stem


def _beat2_files(root: Path, stem: str) -> list[Path]:
    return [
        root / MOTION_DIR / f"{stem}.npz",
        root / AUDIO_DIR / f"{stem}.wav",
        root / TEXT_DIR / f"{stem}.TextGrid",
    ]


def write_demo_corpus(
    root: str | os.PathLike[str],
    *,
    speakers: int = 2,
    takes: int = 10,
    seconds: float = 60.0,
    seed: int = 0,
    progress: Callable[[Path], None] | None = None,
    layout: str = "beat",
) -> list[Path]:
    """Write the synthetic demo corpus in the BEAT v0.2 layout (or BEAT2's).

    Parameters
    ----------
    root : str or PathLike
        Corpus folder (created if missing); takes go to ``root/<speaker id>/``. Existing files of
        the same names are replaced (atomically, file by file).
    speakers : int
        How many of :data:`SPEAKERS` (1 to 10), in table order.
    takes : int
        Takes per speaker (1 to 110), numbered as :func:`demo_takes` says.
    seconds : float
        Length of every take (at least 3 s).
    seed : int
        Corpus seed; the same arguments give byte-identical files.
    progress : callable, optional
        Called with each take's stem after its three files are written.
    layout : {"beat", "beat2"}
        ``"beat2"``: BEAT2's folders (``smplxflame_30/``, ``wave16k/``, ``textgrid/``) and
        ``train_test_split.csv``, the motion as SMPL-X npz (:mod:`.beat2`).

    Returns
    -------
    list of Path
        The stems written (``root/<id>/<id>_<name>_0_<take>_<take>``, for BEAT2
        ``root/smplxflame_30/<stem>``, without extension), by speaker then take number.
    """
    if not 1 <= speakers <= len(SPEAKERS):
        raise CorpusError(
            f"cannot make {speakers} demo speakers", hint=f"give 1 to {len(SPEAKERS)}"
        )
    if layout not in CORPUS_LAYOUTS:
        raise CorpusError(
            f"unknown demo corpus layout {layout!r}", hint=f"use {' or '.join(CORPUS_LAYOUTS)}"
        )
    numbers = demo_takes(takes)
    check_length_and_seed(seconds, seed)
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise CorpusError("exists and is not a folder", path=root, hint="choose another folder")
    if layout == "beat2":
        return _write_beat2_corpus(
            root,
            speakers=SPEAKERS[:speakers],
            numbers=numbers,
            seconds=seconds,
            seed=seed,
            progress=progress,
        )
    # every file, before any is written: none may be a folder, a device, a FIFO or a socket
    check_outputs(
        root / str(spk.id) / f"{demo_stem(spk, take)}{ext}"
        for spk in SPEAKERS[:speakers]
        for take, _split in numbers
        for ext in (".bvh", ".wav", ".TextGrid")
    )
    stems: list[Path] = []
    for spk in SPEAKERS[:speakers]:
        folder = root / str(spk.id)
        check_writable(folder / demo_stem(spk, numbers[0][0]))
        for take, _split in numbers:
            stem = write_demo_take(plan_take(spk, take, seconds=seconds, seed=seed), folder)
            stems.append(stem)
            if progress is not None:
                progress(stem)
    return stems


def _write_beat2_corpus(
    root: Path,
    *,
    speakers: tuple,
    numbers: list[tuple[int, str]],
    seconds: float,
    seed: int,
    progress: Callable[[Path], None] | None,
) -> list[Path]:
    """The demo corpus in BEAT2's layout (see :func:`write_demo_corpus`)."""
    rows = [(demo_stem(spk, take), split) for spk in speakers for take, split in numbers]
    check_outputs(
        [path for stem, _ in rows for path in _beat2_files(root, stem)] + [root / SPLIT_FILE]
    )
    check_writable(root / SPLIT_FILE)
    stems: list[Path] = []
    for spk in speakers:
        betas = speaker_betas(spk, seed=seed)
        for take, _split in numbers:
            plan = plan_take(spk, take, seconds=seconds, seed=seed)
            stem = write_demo_take_beat2(plan, root, betas=betas)
            stems.append(stem)
            if progress is not None:
                progress(stem)
    with atomic_text(root / SPLIT_FILE) as fh:  # last: a folder with its csv is complete
        fh.write("id,type\n")
        fh.writelines(f"{stem},{split}\n" for stem, split in rows)
    return stems
