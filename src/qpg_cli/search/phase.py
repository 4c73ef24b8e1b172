"""Phase guidance: how well a candidate's first frames continue the motion emitted so far
(docs/method.md §5.4)."""

from __future__ import annotations

import numpy as np

PHASE_WINDOW = 8  # N_phase
PHASE_STRIDE = 3  # N_stride


def phase_distance(seed: np.ndarray, head: np.ndarray) -> float:
    """Phase distance between the last frames of the emitted motion and a candidate's first frames.

    Parameters
    ----------
    seed : (8, F) array
        Phase features of the last 8 frames emitted.
    head : (8, F) array
        Phase features of the candidate's first 8 frames.

    Returns
    -------
    float
        Cosine distance between the two 8-frame windows straddling the junction, shifted by
        two frames (N_phase 8, N_stride 3; docs/method.md §5.4).
    """
    a = np.concatenate([seed[-(PHASE_WINDOW - PHASE_STRIDE) :], head[:PHASE_STRIDE]]).ravel()
    b = np.concatenate([seed[-PHASE_STRIDE:], head[: PHASE_WINDOW - PHASE_STRIDE]]).ravel()
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    denom = float(np.linalg.norm(a) * np.linalg.norm(b))
    if denom == 0.0:
        return 1.0
    return 1.0 - float(a @ b) / denom
