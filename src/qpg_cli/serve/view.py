"""What the page draws: joint positions per frame, and the timed words."""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np


def skeleton_view(bvh: Path, *, fps: float, words: list[tuple[float, float, str]] | None) -> dict:
    """Joint positions per frame of a BVH, for the page to draw lines between.

    Forward kinematics of :mod:`qpg_cli.kinematics` (the renderer's and the metrics'), hip-centric
    as the renderer draws (the root neither moves nor turns: the body faces its rest direction,
    +Z, Y up). Positions are rounded to whole millimetres, int16 little-endian, base64, shape
    (frames, joints, 3): a 24-s take at 60 fps of the 75-joint BEAT skeleton is 0.6 MiB.

    Returns
    -------
    dict
        ``fps``, ``frames``, ``joints`` (names), ``parents``, ``upper_body`` (indices of the
        gesture features' 15 joints), ``positions`` (base64), ``units`` ("mm"), ``words``
        (``[start, end, word]``, seconds).
    """
    from ..bvh import read_bvh
    from ..features import UPPER_BODY_JOINTS, local_rotations
    from ..kinematics import forward_kinematics

    motion = read_bvh(bvh)
    skel = motion.skeleton
    parents = skel.parents
    roots = [j for j, q in enumerate(parents) if q < 0]
    out = np.empty((motion.num_frames, len(parents), 3), dtype="<i2")
    for a in range(0, motion.num_frames, 1024):  # bounded memory at any length
        rot = local_rotations(motion.with_values(motion.values[a : a + 1024]))
        rot[:, roots] = np.eye(3)
        pos = forward_kinematics(
            parents=parents, offsets=skel.offsets, rotations=rot, root_positions=np.zeros(3)
        )
        out[a : a + len(rot)] = np.clip(np.rint(pos * 10.0), -32767, 32767)
    return {
        "fps": fps,  # as asked: the file's Frame Time is rounded to 6 decimals
        "frames": motion.num_frames,
        "joints": skel.names,
        "parents": [int(p) for p in parents],
        "upper_body": [skel.index(n) for n in UPPER_BODY_JOINTS if n in skel.names],
        "positions": base64.b64encode(out.tobytes()).decode("ascii"),
        "units": "mm",
        "words": [[round(a, 4), round(b, 4), w] for a, b, w in words or []],
    }


def _view_words(transcript: Path | None, speech: Path) -> list[tuple[float, float, str]]:
    """The transcript's timed words for the page (plain text is aligned here, for display)."""
    if transcript is None:
        return []
    from ..align import align_transcript
    from ..audio import SAMPLE_RATE, load_audio
    from ..transcript import read_transcript

    words = read_transcript(transcript)
    if not words.timed:
        words, _ = align_transcript(words, load_audio(speech), sr=SAMPLE_RATE)
    return [(w.start, w.end, w.text) for w in words.words]
