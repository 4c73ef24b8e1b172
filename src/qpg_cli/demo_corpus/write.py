"""Writing the demo corpus: each take's BVH, WAV and TextGrid, atomically, after output checks.

Every output path is checked before the first file is written (a folder, device or FIFO among
them is refused), and each file replaces its old version atomically.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import soundfile as sf

from ..atomic import atomic_path, check_writable
from ..bvh import BvhMotion, write_bvh
from ..constants import SAMPLE_RATE
from ..errors import CorpusError
from ..outputs import check_outputs
from ..transcript import write_textgrid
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


def write_demo_corpus(
    root: str | os.PathLike[str],
    *,
    speakers: int = 2,
    takes: int = 10,
    seconds: float = 60.0,
    seed: int = 0,
    progress: Callable[[Path], None] | None = None,
) -> list[Path]:
    """Write the synthetic demo corpus in the BEAT v0.2 layout.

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

    Returns
    -------
    list of Path
        The stems written (``root/<id>/<id>_<name>_0_<take>_<take>``, without extension), by
        speaker then take number.
    """
    if not 1 <= speakers <= len(SPEAKERS):
        raise CorpusError(
            f"cannot make {speakers} demo speakers", hint=f"give 1 to {len(SPEAKERS)}"
        )
    numbers = demo_takes(takes)
    check_length_and_seed(seconds, seed)
    root = Path(root)
    if root.exists() and not root.is_dir():
        raise CorpusError("exists and is not a folder", path=root, hint="choose another folder")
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
