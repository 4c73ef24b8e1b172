"""What the page draws: joint positions per frame, and the timed words."""

from __future__ import annotations

import base64

import numpy as np

from ..bvh import BvhMotion
from ..transcript import Transcript


def skeleton_view(motion: BvhMotion, *, fps: float, words: Transcript | None) -> dict:
    """Joint positions per frame of a match's motion, for the page to draw lines between.

    Forward kinematics of :mod:`qpg_cli.kinematics` (the renderer's and the metrics'), hip-centric
    as the renderer draws (the root neither moves nor turns: the body faces its rest direction,
    +Z, Y up). Positions are rounded to whole millimetres, int16 little-endian, base64, shape
    (frames, joints, 3): a 24-s take at 60 fps of the 75-joint BEAT skeleton is 0.6 MiB.

    Parameters
    ----------
    motion : BvhMotion
        The motion the match made (the BVH's values before they are written as text).
    fps : float
        The frame rate asked for (the BVH's Frame Time is rounded to 6 decimals).
    words : Transcript, optional
        The timed words the match read.

    Returns
    -------
    dict
        ``fps``, ``frames``, ``joints`` (names), ``parents``, ``upper_body`` (indices of the
        gesture features' 15 joints), ``positions`` (base64), ``units`` ("mm"), ``words``
        (``[start, end, word]``, seconds).
    """
    from ..features import UPPER_BODY_JOINTS, local_rotations
    from ..kinematics import forward_kinematics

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
    timed = [] if words is None else [(w.start, w.end, w.text) for w in words.words]
    return {
        "fps": fps,
        "frames": motion.num_frames,
        "joints": skel.names,
        "parents": [int(p) for p in parents],
        "upper_body": [skel.index(n) for n in UPPER_BODY_JOINTS if n in skel.names],
        "positions": base64.b64encode(out.tobytes()).decode("ascii"),
        "units": "mm",
        "words": [[round(a, 4), round(b, 4), w] for a, b, w in timed],
    }
